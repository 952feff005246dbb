//! `harl batch --manifest MANIFEST --out PREFIX [--shard-index I --shard-count N]`: one
//! shard of a batch run, as a Kubernetes Indexed Job or an AWS Batch array job runs it.
//!
//! The manifest holds one input a line (a path or `file://` URL; a directory, or a line
//! ending in `/`, stands for every `*.mcap` under it; blank lines and `#` comments are
//! skipped). The list is sorted and deduplicated, and shard I takes items i % N == I.
//! Input `.../NAME.mcap` goes to `PREFIX/NAME.labelled.mcap`; an output whose `harl`
//! metadata names the same input, version and configuration hash is skipped, so a
//! rerun after a crash does the rest and nothing twice. Each item is one JSON line on
//! stdout. Last, `PREFIX/_reports/shard-I-of-N.json` (written whole or not at all).
//!
//! Exit statuses (README "Batch runs"): 0 every item done or skipped; 2 a configuration
//! or manifest error (nothing is labelled); 3 some items were bad input (each reported,
//! the shard went on); 75 interrupted (SIGTERM, SIGINT) or a failure worth a retry: the
//! item in flight leaves nothing, and the report is not written.
//!
//! Object storage prefixes and inputs (`s3://` and its peers) are not read yet.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use serde::{Deserialize, Serialize};

use crate::config::Config;
use crate::error::{Error, ErrorKind};
use crate::pipeline::{LabelOptions, Quiet};
use crate::segment::Source;

/// Which shard this process is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Shard {
    /// I, from 0.
    pub index: u64,
    /// N.
    pub count: u64,
}

impl Shard {
    /// From the flags, else the job engine's environment: `JOB_COMPLETION_INDEX` with
    /// `HARL_SHARD_COUNT` (Kubernetes Indexed Job), or `AWS_BATCH_JOB_ARRAY_INDEX` with
    /// `AWS_BATCH_JOB_ARRAY_SIZE`; else shard 0 of 1.
    pub fn resolve(
        index: Option<u64>,
        count: Option<u64>,
        env: &dyn Fn(&str) -> Option<String>,
    ) -> Result<Self, Error> {
        let num = |name: &str| -> Result<Option<u64>, Error> {
            env(name)
                .map(|v| {
                    v.trim().parse::<u64>().map_err(|_| {
                        Error::Usage(format!(
                            "{name}: expected a non-negative integer, found `{v}`"
                        ))
                    })
                })
                .transpose()
        };
        let (index, count) = match (index, count) {
            (Some(i), Some(n)) => (i, n),
            (None, None) => {
                if let Some(i) = num("JOB_COMPLETION_INDEX")? {
                    let n = num("HARL_SHARD_COUNT")?.ok_or_else(|| {
                        Error::Usage(
                            "JOB_COMPLETION_INDEX is set but HARL_SHARD_COUNT is not: set it to the job's completions".into(),
                        )
                    })?;
                    (i, n)
                } else if let Some(i) = num("AWS_BATCH_JOB_ARRAY_INDEX")? {
                    (i, num("AWS_BATCH_JOB_ARRAY_SIZE")?.unwrap_or(1))
                } else {
                    (0, 1)
                }
            }
            _ => {
                return Err(Error::Usage(
                    "--shard-index and --shard-count go together".into(),
                ));
            }
        };
        if count == 0 || index >= count {
            return Err(Error::Usage(format!(
                "shard index {index} of {count}: expected 0 <= index < count"
            )));
        }
        Ok(Self { index, count })
    }
}

/// What a shard did: `PREFIX/_reports/shard-I-of-N.json`.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct ShardReport {
    /// I.
    pub shard_index: u64,
    /// N.
    pub shard_count: u64,
    /// Inputs labelled by this run.
    pub done: Vec<String>,
    /// Inputs whose output was already there.
    pub skipped: Vec<String>,
    /// Inputs that failed, with why.
    pub failed: Vec<Failed>,
    /// Camera frames of the inputs labelled by this run.
    pub frames: u64,
    /// Of those, labelled unsafe.
    pub unsafe_frames: u64,
    /// Seconds the shard ran.
    pub wall_s: f64,
}

/// One failed item.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Failed {
    /// The input.
    pub input: String,
    /// The one-line reason.
    pub reason: String,
    /// The exit status `harl label` would have given.
    pub exit: i32,
}

/// What `harl batch` runs with.
pub struct BatchOptions {
    /// The manifest file.
    pub manifest: PathBuf,
    /// The output prefix (a directory).
    pub out: PathBuf,
    /// This process's shard.
    pub shard: Shard,
    /// The configuration.
    pub config: Config,
    /// Where maps come from.
    pub source: Source,
    /// Threads for compression and inference.
    pub threads: usize,
}

fn local(line: &str) -> &str {
    line.strip_prefix("file://").unwrap_or(line)
}

fn list_dir(dir: &Path, out: &mut Vec<PathBuf>) -> std::io::Result<()> {
    for entry in std::fs::read_dir(dir)? {
        let path = entry?.path();
        let hidden = path
            .file_name()
            .is_some_and(|n| n.to_string_lossy().starts_with('.'));
        if path.is_dir() && !hidden {
            list_dir(&path, out)?;
        } else if crate::watch::is_candidate(&path) {
            out.push(path);
        }
    }
    Ok(())
}

/// The manifest's inputs, sorted and deduplicated, with the output name of each
/// checked to be unique.
pub fn items(manifest: &Path) -> Result<Vec<PathBuf>, Error> {
    let file = manifest.display().to_string();
    let text = std::fs::read_to_string(manifest).map_err(|source| Error::Open {
        file: file.clone(),
        source,
    })?;
    let mut out = Vec::new();
    for (n, raw) in text.lines().enumerate() {
        let line = raw.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        if line.contains("://") && !line.starts_with("file://") {
            return Err(Error::Usage(format!(
                "{file}: line {}: expected a path or a file:// URL, found `{line}` (object storage is not supported yet)",
                n + 1
            )));
        }
        let path = PathBuf::from(local(line));
        if line.ends_with('/') || path.is_dir() {
            list_dir(&path, &mut out).map_err(|e| {
                Error::Usage(format!("{file}: line {}: cannot list `{line}`: {e}", n + 1))
            })?;
        } else {
            out.push(path);
        }
    }
    out.sort();
    out.dedup();
    let mut names: BTreeMap<String, &PathBuf> = BTreeMap::new();
    for p in &out {
        let name = crate::watch::labelled_name(p);
        if let Some(first) = names.insert(name.clone(), p) {
            return Err(Error::Usage(format!(
                "{file}: `{}` and `{}` would both be written to {name}: expected inputs with distinct file names",
                first.display(),
                p.display()
            )));
        }
    }
    Ok(out)
}

fn line(value: serde_json::Value) {
    println!("{value}");
}

/// The temporary file of the item in flight, removed if the shard is stopped.
pub static IN_FLIGHT: std::sync::Mutex<Option<PathBuf>> = std::sync::Mutex::new(None);

/// Runs one shard. Errors that end the shard early come back as errors (exit 2 or 75);
/// bad items are in the report, and the caller exits 3 when there are any.
pub fn run(o: &BatchOptions) -> Result<ShardReport, Error> {
    let started = Instant::now();
    let all = items(&o.manifest)?;
    let mine: Vec<&PathBuf> = all
        .iter()
        .enumerate()
        .filter(|(i, _)| *i as u64 % o.shard.count == o.shard.index)
        .map(|(_, p)| p)
        .collect();
    std::fs::create_dir_all(o.out.join("_reports")).map_err(|e| Error::Write {
        file: o.out.display().to_string(),
        message: e.to_string(),
    })?;
    let mut report = ShardReport {
        shard_index: o.shard.index,
        shard_count: o.shard.count,
        ..ShardReport::default()
    };
    for input in mine {
        let shown = input.display().to_string();
        let name = input
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        let output = o.out.join(crate::watch::labelled_name(input));
        if crate::watch::already_done(&output, &name, &o.config) {
            line(
                serde_json::json!({"input": shown, "output": output.display().to_string(), "status": "skipped"}),
            );
            report.skipped.push(shown);
            continue;
        }
        if let Ok(mut f) = IN_FLIGHT.lock() {
            *f = crate::files::AtomicFile::temp_for(&output);
        }
        let item = Instant::now();
        let result = crate::files::open_input(&shown).and_then(|stream| {
            let options = LabelOptions {
                config: o.config.clone(),
                sidecar: false,
                recover: false,
                input_name: name.clone(),
                summary: None,
                source: o.source.clone(),
                write_semantic: false,
                annotate: false,
                metadata: BTreeMap::new(),
                write_options: crate::mcap_io::write_options(&o.config.output, o.threads),
                allow_empty: false,
            };
            crate::files::label_paths(
                stream,
                &output.display().to_string(),
                options,
                Arc::new(Quiet),
            )
        });
        if let Ok(mut f) = IN_FLIGHT.lock() {
            *f = None;
        }
        match result {
            Ok(r) => {
                line(serde_json::json!({
                    "input": shown, "output": output.display().to_string(), "status": "done",
                    "frames": r.frames, "unsafe_frames": r.unsafe_frames, "seconds": item.elapsed().as_secs_f64(),
                }));
                report.frames += r.frames;
                report.unsafe_frames += r.unsafe_frames;
                report.done.push(shown);
            }
            Err(e) if e.kind() == ErrorKind::BadInput => {
                line(
                    serde_json::json!({"input": shown, "status": "failed", "exit": 3, "reason": e.to_string()}),
                );
                report.failed.push(Failed {
                    input: shown,
                    reason: e.to_string(),
                    exit: 3,
                });
            }
            Err(e) => return Err(e),
        }
    }
    report.wall_s = started.elapsed().as_secs_f64();
    let path = o
        .out
        .join("_reports")
        .join(format!("shard-{}-of-{}.json", o.shard.index, o.shard.count));
    let text = serde_json::to_string_pretty(&report).expect("a report serializes");
    crate::files::write_atomic(&path, format!("{text}\n").as_bytes())?;
    Ok(report)
}

/// The shard reports under `PREFIX/_reports`, merged: (reports found, the merged
/// report, shard indexes missing of the largest count seen).
pub fn merge(prefix: &Path) -> Result<(usize, ShardReport, Vec<u64>), Error> {
    let dir = prefix.join("_reports");
    let file = dir.display().to_string();
    let entries = std::fs::read_dir(&dir).map_err(|source| Error::Open {
        file: file.clone(),
        source,
    })?;
    let mut merged = ShardReport::default();
    let mut seen: BTreeMap<u64, u64> = BTreeMap::new();
    let mut found = 0;
    for entry in entries.flatten() {
        let path = entry.path();
        let name = path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        if !(name.starts_with("shard-") && name.ends_with(".json")) {
            continue;
        }
        let text = std::fs::read_to_string(&path).map_err(|source| Error::Open {
            file: path.display().to_string(),
            source,
        })?;
        let r: ShardReport = serde_json::from_str(&text).map_err(|e| Error::Invalid {
            file: path.display().to_string(),
            what: format!("expected a shard report, found {e}"),
        })?;
        found += 1;
        seen.insert(r.shard_index, r.shard_count);
        merged.shard_count = merged.shard_count.max(r.shard_count);
        merged.done.extend(r.done);
        merged.skipped.extend(r.skipped);
        merged.failed.extend(r.failed);
        merged.frames += r.frames;
        merged.unsafe_frames += r.unsafe_frames;
        merged.wall_s = merged.wall_s.max(r.wall_s);
    }
    if found == 0 {
        return Err(Error::Invalid {
            file,
            what: "expected shard-I-of-N.json reports, found none".into(),
        });
    }
    merged.done.sort();
    merged.skipped.sort();
    let missing = (0..merged.shard_count)
        .filter(|i| !seen.contains_key(i))
        .collect();
    Ok((found, merged, missing))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_come_from_flags_or_the_job_engines() {
        let none = |_: &str| None;
        assert_eq!(
            Shard::resolve(None, None, &none).unwrap(),
            Shard { index: 0, count: 1 }
        );
        assert_eq!(
            Shard::resolve(Some(2), Some(4), &none).unwrap(),
            Shard { index: 2, count: 4 }
        );
        let k8s = |k: &str| match k {
            "JOB_COMPLETION_INDEX" => Some("3".to_string()),
            "HARL_SHARD_COUNT" => Some("5".to_string()),
            _ => None,
        };
        assert_eq!(
            Shard::resolve(None, None, &k8s).unwrap(),
            Shard { index: 3, count: 5 }
        );
        let aws = |k: &str| match k {
            "AWS_BATCH_JOB_ARRAY_INDEX" => Some("1".to_string()),
            "AWS_BATCH_JOB_ARRAY_SIZE" => Some("2".to_string()),
            _ => None,
        };
        assert_eq!(
            Shard::resolve(None, None, &aws).unwrap(),
            Shard { index: 1, count: 2 }
        );
        let half = |k: &str| (k == "JOB_COMPLETION_INDEX").then(|| "0".to_string());
        assert!(
            Shard::resolve(None, None, &half)
                .unwrap_err()
                .to_string()
                .contains("HARL_SHARD_COUNT")
        );
        assert!(Shard::resolve(Some(4), Some(4), &none).is_err());
        assert!(Shard::resolve(Some(1), None, &none).is_err());
    }
}
