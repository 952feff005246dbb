//! `harl watch SRC DST`: labels every recording that lands under SRC into DST, once.
//!
//! Every `interval` the watcher lists SRC (recursively; `*.mcap` files, not hidden, not
//! harl's own outputs). A file is taken once its size and modification time are the same
//! on two listings in a row (it has stopped growing). Its output is
//! `DST/<path under SRC without .mcap>.labelled.mcap`, written beside as a temporary file
//! and renamed at the end. An output that exists and whose `harl` metadata record names
//! the same input, harl version and configuration hash is the record that the work was
//! done: a restarted watcher labels nothing twice. Each recording taken, skipped or
//! failed is one JSON line on stdout; a failed one is tried again only once it changes.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime};

use crate::config::Config;
use crate::error::Error;
use crate::pipeline::{LabelOptions, Quiet};
use crate::segment::Source;

/// What `harl watch` runs with.
pub struct WatchOptions {
    /// Where recordings land.
    pub src: PathBuf,
    /// Where labelled logs go.
    pub dst: PathBuf,
    /// Time between listings.
    pub interval: Duration,
    /// Label what is there (after two listings) and stop.
    pub once: bool,
    /// The configuration.
    pub config: Config,
    /// Where maps come from.
    pub source: Source,
    /// Threads for compression and inference.
    pub threads: usize,
}

/// The output path of `input` (under `src`) in `dst`.
pub fn output_for(src: &Path, dst: &Path, input: &Path) -> PathBuf {
    let rel = input.strip_prefix(src).unwrap_or(input);
    let mut out = dst.join(rel);
    out.set_file_name(labelled_name(&out));
    out
}

/// `NAME.labelled.mcap` of `.../NAME.mcap`.
pub fn labelled_name(input: &Path) -> String {
    let stem = input
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    format!("{stem}.labelled.mcap")
}

/// A recording to label: `*.mcap`, not hidden, not one of harl's outputs.
pub fn is_candidate(path: &Path) -> bool {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy())
        .unwrap_or_default();
    path.extension().is_some_and(|e| e == "mcap")
        && !name.starts_with('.')
        && !name.ends_with(".labelled.mcap")
}

/// Every candidate file under `dir` with its size and modification time.
fn list(dir: &Path, out: &mut Vec<(PathBuf, u64, SystemTime)>) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    let mut entries: Vec<_> = entries.flatten().collect();
    entries.sort_by_key(|e| e.path());
    for e in entries {
        let path = e.path();
        let Ok(meta) = e.metadata() else { continue };
        if meta.is_dir() {
            if !path
                .file_name()
                .is_some_and(|n| n.to_string_lossy().starts_with('.'))
            {
                list(&path, out);
            }
        } else if meta.is_file() && is_candidate(&path) {
            let mtime = meta.modified().unwrap_or(SystemTime::UNIX_EPOCH);
            out.push((path, meta.len(), mtime));
        }
    }
}

/// The `harl` metadata record of a finished log, read through its summary (bounded:
/// the footer, the summary section, one record), or None.
pub fn harl_metadata(path: &Path) -> Option<BTreeMap<String, String>> {
    crate::storage::Location::Local(path.to_path_buf()).harl_metadata()
}

/// Whether `output` is a finished labelling of the file named `input` with `config`.
pub fn already_done(output: &Path, input: &str, config: &Config) -> bool {
    done_by(harl_metadata(output), input, config)
}

/// Whether a log's `harl` metadata says it is a finished labelling of the file named
/// `input` with `config` by this version.
pub fn done_by(metadata: Option<BTreeMap<String, String>>, input: &str, config: &Config) -> bool {
    metadata.is_some_and(|m| {
        m.get("input").map(String::as_str) == Some(input)
            && m.get("version").map(String::as_str) == Some(env!("CARGO_PKG_VERSION"))
            && m.get("config_sha256") == Some(&config.sha256())
    })
}

fn line(value: serde_json::Value) {
    println!("{value}");
}

/// Runs the watcher (until killed, or with `once` after one pass).
pub fn run(options: WatchOptions) -> Result<(), Error> {
    let WatchOptions {
        src,
        dst,
        interval,
        once,
        config,
        source,
        threads,
    } = options;
    if !src.is_dir() {
        return Err(Error::Usage(format!("{}: not a directory", src.display())));
    }
    std::fs::create_dir_all(&dst).map_err(|e| Error::Write {
        file: dst.display().to_string(),
        message: e.to_string(),
    })?;
    // Size and mtime at the last listing; what was done (or failed) at which state.
    let mut seen: HashMap<PathBuf, (u64, SystemTime)> = HashMap::new();
    let mut settled: HashMap<PathBuf, (u64, SystemTime)> = HashMap::new();
    let mut passes = 0u64;
    loop {
        let mut files = Vec::new();
        list(&src, &mut files);
        let mut waiting = 0usize;
        for (path, size, mtime) in files {
            let state = (size, mtime);
            let stable = seen.get(&path) == Some(&state);
            seen.insert(path.clone(), state);
            if settled.get(&path) == Some(&state) {
                continue;
            }
            if !stable {
                waiting += 1;
                continue;
            }
            settled.insert(path.clone(), state);
            let output = output_for(&src, &dst, &path);
            let name = path
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default();
            if already_done(&output, &name, &config) {
                line(serde_json::json!({
                    "input": path.display().to_string(),
                    "output": output.display().to_string(),
                    "status": "skipped",
                    "reason": "a finished output with the same input, version and configuration exists",
                }));
                continue;
            }
            if let Some(parent) = output.parent() {
                let _ = std::fs::create_dir_all(parent);
            }
            let started = Instant::now();
            let result = crate::files::open_input(&path.display().to_string()).and_then(|input| {
                let options = LabelOptions {
                    config: config.clone(),
                    sidecar: false,
                    recover: false,
                    input_name: name.clone(),
                    summary: None,
                    source: source.clone(),
                    write_semantic: false,
                    annotate: false,
                    metadata: BTreeMap::new(),
                    write_options: crate::mcap_io::write_options(&config.output, threads),
                    allow_empty: false,
                };
                crate::files::label_paths(
                    input,
                    &output.display().to_string(),
                    options,
                    Arc::new(Quiet),
                )
            });
            let seconds = started.elapsed().as_secs_f64();
            match result {
                Ok(report) => line(serde_json::json!({
                    "input": path.display().to_string(),
                    "output": output.display().to_string(),
                    "status": "labelled",
                    "frames": report.frames,
                    "labelled": report.labelled,
                    "unsafe_frames": report.unsafe_frames,
                    "seconds": seconds,
                })),
                Err(e) => line(serde_json::json!({
                    "input": path.display().to_string(),
                    "status": "failed",
                    "exit": e.kind().exit_code(),
                    "reason": e.to_string(),
                    "seconds": seconds,
                })),
            }
        }
        passes += 1;
        if once && passes >= 2 && waiting == 0 {
            return Ok(());
        }
        std::thread::sleep(interval);
    }
}
