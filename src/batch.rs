//! `harl batch --manifest MANIFEST --out PREFIX [--shard-index I --shard-count N]`: one
//! shard of a batch run, as a Kubernetes Indexed Job or an AWS Batch array job runs it.
//!
//! The manifest (a file or an object) holds one input a line (a path, a `file://` URL or
//! an object URL; a directory, or a line ending in `/`, stands for every `*.mcap` under
//! it, or under that prefix; blank lines and `#` comments are skipped). The list is sorted and deduplicated, and shard I takes items i % N == I.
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
//! PREFIX, inputs and the manifest may each be local or in a bucket (`s3://`, `gs://`,
//! `az://`, with the `cloud` feature): the skip reads an object's metadata by ranged
//! reads, and the output is written only if the object is still what the skip check saw
//! (absent, or that version: conditional PUTs; a multipart upload checked before it is
//! completed), so two attempts at one index never overwrite each other; an upload is
//! aborted on failure or SIGTERM.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;
use std::time::Instant;

use serde::{Deserialize, Serialize};

use crate::config::Config;
use crate::error::{Error, ErrorKind};
use crate::pipeline::{LabelOptions, Quiet};
use crate::segment::Source;
use crate::storage::Location;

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
    /// The manifest file or object.
    pub manifest: Location,
    /// The output prefix (a directory or an object prefix).
    pub out: Location,
    /// This process's shard.
    pub shard: Shard,
    /// The configuration.
    pub config: Config,
    /// Where maps come from (with its inference threads).
    pub source: Source,
}

/// The manifest's inputs, sorted and deduplicated, with the output name of each
/// checked to be unique.
pub fn items(manifest: &Location) -> Result<Vec<Location>, Error> {
    let file = manifest.to_string();
    let text = manifest.read_to_string()?;
    let mut out = Vec::new();
    for (n, raw) in text.lines().enumerate() {
        let line = raw.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let at = |what: String| Error::Usage(format!("{file}: line {}: {what}", n + 1));
        let item = Location::parse(line).map_err(|e| at(e.to_string()))?;
        let is_dir = line.ends_with('/') || item.as_local().is_some_and(Path::is_dir);
        if is_dir {
            out.extend(
                item.list_logs()
                    .map_err(|e| at(format!("cannot list `{line}`: {e}")))?,
            );
        } else {
            out.push(item);
        }
    }
    out.sort();
    out.dedup();
    let mut names: BTreeMap<String, &Location> = BTreeMap::new();
    for p in &out {
        let name = labelled_name(p);
        if let Some(first) = names.insert(name.clone(), p) {
            return Err(Error::Usage(format!(
                "{file}: `{first}` and `{p}` would both be written to {name}: expected inputs with distinct file names"
            )));
        }
    }
    Ok(out)
}

/// `NAME.labelled.mcap` of `.../NAME.mcap`.
fn labelled_name(input: &Location) -> String {
    crate::watch::labelled_name(Path::new(&input.file_name()))
}

fn line(value: serde_json::Value) {
    println!("{value}");
}

/// The temporary files or uploads of the items in flight (the one being labelled and
/// the one being committed), by item number: removed or aborted if the shard is
/// stopped.
static IN_FLIGHT: std::sync::Mutex<BTreeMap<usize, crate::files::Pending>> =
    std::sync::Mutex::new(BTreeMap::new());

fn hold(item: usize, pending: Option<crate::files::Pending>) {
    if let (Ok(mut f), Some(p)) = (IN_FLIGHT.lock(), pending) {
        f.insert(item, p);
    }
}

fn release(item: usize) {
    if let Ok(mut f) = IN_FLIGHT.lock() {
        f.remove(&item);
    }
}

/// Removes the temporary files and aborts the uploads of the items in flight (a
/// signal handler's work): they leave nothing.
pub fn cancel_in_flight() {
    let pending: Vec<_> = IN_FLIGHT
        .lock()
        .map(|f| f.values().cloned().collect())
        .unwrap_or_default();
    for p in pending {
        p.cancel();
    }
}

/// An item labelled to the end, waiting to be committed.
struct Labelled {
    item: usize,
    shown: String,
    output: Location,
    out: crate::files::Output,
    sink: crate::files::Sink,
    frames: u64,
    unsafe_frames: u64,
    started: Instant,
}

/// Runs one shard. Errors that end the shard early come back as errors (exit 2 or 75);
/// bad items are in the report, and the caller exits 3 when there are any.
///
/// Three threads share the work: one reads ahead (the next item's skip check and
/// opening: for an object, the tail of the output and of the input, the body's first
/// bytes), this
/// one labels, and one commits the item labelled last (a rename, or an object's PUT or
/// last parts and completion) while the next is labelled, so a store's round trips do
/// not add up item after item. At most one item waits at each hand-over.
pub fn run(o: &BatchOptions) -> Result<ShardReport, Error> {
    let started = Instant::now();
    let all = items(&o.manifest)?;
    let mine: Vec<(usize, &Location)> = all
        .iter()
        .enumerate()
        .filter(|(i, _)| *i as u64 % o.shard.count == o.shard.index)
        .collect();
    if let Some(dir) = o.out.as_local() {
        std::fs::create_dir_all(dir.join("_reports")).map_err(|e| Error::Write {
            file: dir.display().to_string(),
            message: e.to_string(),
        })?;
    }
    let report = std::sync::Mutex::new(ShardReport {
        shard_index: o.shard.index,
        shard_count: o.shard.count,
        ..ShardReport::default()
    });
    struct Next {
        item: usize,
        shown: String,
        name: String,
        output: Location,
        /// Replace what the skip check saw, and nothing newer.
        condition: crate::storage::Condition,
        opened: Option<Result<crate::files::Input, Error>>,
    }
    let (tx, rx) = std::sync::mpsc::sync_channel::<Next>(1);
    // Rendezvous: the labeller hands over an item only when the committer is free.
    let (commit_tx, commit_rx) = std::sync::mpsc::sync_channel::<Labelled>(0);
    let (prefix, config) = (&o.out, &o.config);
    let report_ref = &report;
    std::thread::scope(|scope| -> Result<(), Error> {
        scope.spawn(move || {
            for (item, input) in mine {
                let name = input.file_name();
                let output = prefix.join(&labelled_name(input));
                let shown = input.to_string();
                let state = output.state();
                let opened = (!crate::watch::done_by(state.metadata, &name, config))
                    .then(|| crate::files::open_input(&shown));
                let next = Next {
                    item,
                    shown,
                    name,
                    output,
                    condition: state.condition,
                    opened,
                };
                if tx.send(next).is_err() {
                    return;
                }
            }
        });
        let committer = scope.spawn(move || -> Result<(), Error> {
            for l in commit_rx {
                let committed = l.out.commit(l.sink);
                release(l.item);
                if let Err(Error::Conflict { .. }) = committed {
                    // Another attempt at this index wrote the output after the skip
                    // check: its labels are these (labelling is deterministic).
                    line(serde_json::json!({
                        "input": l.shown, "output": l.output.to_string(), "status": "skipped",
                        "reason": "written meanwhile by another attempt",
                    }));
                    report_ref
                        .lock()
                        .expect("the report's lock")
                        .skipped
                        .push(l.shown);
                    continue;
                }
                committed?;
                line(serde_json::json!({
                    "input": l.shown, "output": l.output.to_string(), "status": "done",
                    "frames": l.frames, "unsafe_frames": l.unsafe_frames,
                    "seconds": l.started.elapsed().as_secs_f64(),
                }));
                let mut r = report_ref.lock().expect("the report's lock");
                r.frames += l.frames;
                r.unsafe_frames += l.unsafe_frames;
                r.done.push(l.shown);
            }
            Ok(())
        });
        let labelled = (|| -> Result<(), Error> {
            for next in rx {
                let Next {
                    item,
                    shown,
                    name,
                    output,
                    condition,
                    opened,
                } = next;
                let Some(opened) = opened else {
                    line(
                        serde_json::json!({"input": shown, "output": output.to_string(), "status": "skipped"}),
                    );
                    report_ref
                        .lock()
                        .expect("the report's lock")
                        .skipped
                        .push(shown);
                    continue;
                };
                let started = Instant::now();
                let result = opened.and_then(|stream| {
                    let options = LabelOptions::plain(
                        o.config.clone(),
                        o.source.clone(),
                        name.clone(),
                        crate::mcap_io::write_options(&o.config.output),
                    );
                    let (out, sink) =
                        crate::files::Output::create_if(&output.to_string(), condition)?;
                    hold(item, out.pending());
                    crate::files::label_uncommitted(stream, out, sink, options, Arc::new(Quiet))
                });
                match result {
                    Ok((r, out, sink)) => {
                        let labelled = Labelled {
                            item,
                            shown,
                            output,
                            out,
                            sink,
                            frames: r.frames,
                            unsafe_frames: r.unsafe_frames,
                            started,
                        };
                        if commit_tx.send(labelled).is_err() {
                            // The committer stopped on an error; it is returned below.
                            release(item);
                            return Ok(());
                        }
                    }
                    Err(e) => {
                        release(item);
                        if e.kind() != ErrorKind::BadInput {
                            return Err(e);
                        }
                        line(
                            serde_json::json!({"input": shown, "status": "failed", "exit": 3, "reason": e.to_string()}),
                        );
                        report_ref
                            .lock()
                            .expect("the report's lock")
                            .failed
                            .push(Failed {
                                input: shown,
                                reason: e.to_string(),
                                exit: 3,
                            });
                    }
                }
            }
            Ok(())
        })();
        drop(commit_tx);
        let committed = committer.join().expect("the committer thread");
        labelled.and(committed)
    })?;
    let mut report = report.into_inner().expect("the report's lock");
    report.wall_s = started.elapsed().as_secs_f64();
    let path = o.out.join(&format!(
        "_reports/shard-{}-of-{}.json",
        o.shard.index, o.shard.count
    ));
    let text = serde_json::to_string_pretty(&report).expect("a report serializes");
    path.write_whole(format!("{text}\n").as_bytes())?;
    Ok(report)
}

/// The shard reports under `PREFIX/_reports`, merged: (reports found, the merged
/// report, shard indexes missing of the largest count seen).
pub fn merge(prefix: &Location) -> Result<(usize, ShardReport, Vec<u64>), Error> {
    let dir = prefix.join("_reports");
    let file = dir.to_string();
    let entries = dir.list_names(&|name| name.starts_with("shard-") && name.ends_with(".json"))?;
    let mut merged = ShardReport::default();
    let mut seen: BTreeMap<u64, u64> = BTreeMap::new();
    let mut found = 0;
    for path in entries {
        let text = path.read_to_string()?;
        let r: ShardReport = serde_json::from_str(&text).map_err(|e| Error::Invalid {
            file: path.to_string(),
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
