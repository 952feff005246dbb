//! `harl watch SRC DST`: labels every recording that lands under SRC into DST, once.
//!
//! Every `interval` the watcher lists SRC (recursively; `*.mcap` files, not hidden, not
//! harl's own outputs). A file is taken once its size and modification time are the same
//! on two listings in a row (it has stopped growing). Its output is
//! `DST/<path under SRC without .mcap>.labelled.mcap`, written beside as a temporary file
//! and renamed at the end. SRC and DST may each be a directory or, with the `cloud`
//! feature, an object prefix (`s3://BUCKET/PREFIX/`, ...): a prefix is listed each
//! time, an object is taken once two listings agree on its size and time, and the
//! output is uploaded whole (README "Object storage"). An output that exists and whose `harl` metadata record names
//! the same input, harl version and configuration hash is the record that the work was
//! done: a restarted watcher labels nothing twice. Each recording taken, skipped or
//! failed is one JSON line on stdout; a failed one is tried again only once it changes.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime};

use crate::config::Config;
use crate::error::Error;
use crate::pipeline::{LabelOptions, Quiet};
use crate::segment::Source;
use crate::storage::Location;

/// What `harl watch` runs with.
pub struct WatchOptions {
    /// Where recordings land (a directory or an object prefix).
    pub src: Location,
    /// Where labelled logs go (a directory or an object prefix).
    pub dst: Location,
    /// Time between listings.
    pub interval: Duration,
    /// Label what is there (after two listings) and stop.
    pub once: bool,
    /// The configuration.
    pub config: Config,
    /// Where maps come from (with its inference threads).
    pub source: Source,
}

/// The output of `input` (under `src`) in `dst`: the same path below it, named
/// `NAME.labelled.mcap`.
pub fn output_for(src: &Location, dst: &Location, input: &Location) -> Location {
    let rel = input.relative_to(src).unwrap_or_else(|| input.file_name());
    let name = labelled_name(Path::new(&rel));
    match rel.rsplit_once('/') {
        Some((dir, _)) => dst.join(&format!("{dir}/{name}")),
        None => dst.join(&name),
    }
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

/// Runs the watcher (until killed, or with `once` after one pass). A listing that fails
/// at the start (or with `once`) ends the watcher (SRC unreadable, the store refused);
/// one that fails later is a warning, and the next listing tries again.
pub fn run(options: WatchOptions) -> Result<(), Error> {
    let WatchOptions {
        src,
        dst,
        interval,
        once,
        config,
        source,
    } = options;
    if let Some(dir) = src.as_local()
        && !dir.is_dir()
    {
        return Err(Error::Usage(format!("{}: not a directory", dir.display())));
    }
    if let Some(dir) = dst.as_local() {
        std::fs::create_dir_all(dir).map_err(|e| Error::Write {
            file: dir.display().to_string(),
            message: e.to_string(),
        })?;
    }
    // Size and mtime at the last listing; what was done (or failed) at which state.
    let mut seen: HashMap<Location, (u64, SystemTime)> = HashMap::new();
    let mut settled: HashMap<Location, (u64, SystemTime)> = HashMap::new();
    let mut passes = 0u64;
    loop {
        let files = match src.list_logs_with_state() {
            Ok(files) => files,
            Err(e) if passes == 0 || once => return Err(e),
            Err(e) => {
                tracing::warn!("{src}: listing failed, trying again in {interval:?}: {e}");
                std::thread::sleep(interval);
                continue;
            }
        };
        let mut waiting = 0usize;
        for listed in files {
            let path = listed.location;
            let state = (listed.size, listed.modified);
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
            let name = path.file_name();
            if done_by(output.harl_metadata(), &name, &config) {
                line(serde_json::json!({
                    "input": path.to_string(),
                    "output": output.to_string(),
                    "status": "skipped",
                    "reason": "a finished output with the same input, version and configuration exists",
                }));
                continue;
            }
            if let Some(parent) = output.as_local().and_then(Path::parent) {
                let _ = std::fs::create_dir_all(parent);
            }
            let started = Instant::now();
            let result = crate::files::open_input(&path.to_string()).and_then(|input| {
                let options = LabelOptions::plain(
                    config.clone(),
                    source.clone(),
                    name.clone(),
                    crate::mcap_io::write_options(&config.output),
                );
                crate::files::label_paths(input, &output.to_string(), options, Arc::new(Quiet))
            });
            let seconds = started.elapsed().as_secs_f64();
            match result {
                Ok(report) => line(serde_json::json!({
                    "input": path.to_string(),
                    "output": output.to_string(),
                    "status": "labelled",
                    "frames": report.frames,
                    "labelled": report.labelled,
                    "unsafe_frames": report.unsafe_frames,
                    "seconds": seconds,
                })),
                Err(e) => line(serde_json::json!({
                    "input": path.to_string(),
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
