//! The edges: paths and `-` to byte streams. Output goes to a temporary file beside the
//! target, renamed over it only when the run succeeded, so a failed run leaves nothing.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use crate::error::Error;
use crate::mcap_io::summary::{Summary, read_summary};
use crate::pipeline::{self, LabelOptions, Progress, Report};

/// A file being written under a temporary name; removed unless committed.
#[derive(Debug)]
pub struct AtomicFile {
    target: PathBuf,
    temp: PathBuf,
    committed: bool,
}

impl AtomicFile {
    /// Creates the temporary file beside `target`.
    pub fn create(target: &Path) -> Result<(Self, File), Error> {
        let temp = Self::temp_for(target)
            .ok_or_else(|| Error::Usage(format!("{}: not a file name", target.display())))?;
        let file = File::create(&temp).map_err(|e| Error::Write {
            file: target.display().to_string(),
            message: e.to_string(),
        })?;
        Ok((
            Self {
                target: target.to_path_buf(),
                temp,
                committed: false,
            },
            file,
        ))
    }

    /// The temporary file this process writes for `target`: `.NAME.harl-PID.tmp` beside
    /// it; none when `target` has no file name.
    pub fn temp_for(target: &Path) -> Option<PathBuf> {
        let name = target.file_name()?;
        Some(target.with_file_name(format!(
            ".{}.harl-{}.tmp",
            name.to_string_lossy(),
            std::process::id()
        )))
    }

    /// Flushes `file` to disk and renames it to the target.
    pub fn commit(mut self, file: File) -> Result<(), Error> {
        let fail = |e: std::io::Error| Error::Write {
            file: self.target.display().to_string(),
            message: e.to_string(),
        };
        file.sync_all().map_err(fail)?;
        drop(file);
        std::fs::rename(&self.temp, &self.target).map_err(fail)?;
        self.committed = true;
        Ok(())
    }
}

impl Drop for AtomicFile {
    fn drop(&mut self) {
        if !self.committed {
            let _ = std::fs::remove_file(&self.temp);
        }
    }
}

/// Writes `bytes` to `target` through an [`AtomicFile`]: whole, or not at all.
pub fn write_atomic(target: &Path, bytes: &[u8]) -> Result<(), Error> {
    let (atomic, mut file) = AtomicFile::create(target)?;
    file.write_all(bytes).map_err(|e| Error::Write {
        file: target.display().to_string(),
        message: e.to_string(),
    })?;
    atomic.commit(file)
}

/// An input opened for reading: the stream and, for a file, its summary.
pub struct Input {
    /// The byte stream, positioned at the start of the log.
    pub reader: Box<dyn std::io::Read + Send>,
    /// The summary section, when the input is a file that has one.
    pub summary: Option<Summary>,
    /// The name used in messages.
    pub name: String,
}

/// Opens `path`, or standard input for `-`.
pub fn open_input(path: &str) -> Result<Input, Error> {
    if path == "-" {
        return Ok(Input {
            reader: Box::new(std::io::stdin()),
            summary: None,
            name: "<stdin>".to_string(),
        });
    }
    let open_err = |source| Error::Open {
        file: path.to_string(),
        source,
    };
    let mut file = File::open(path).map_err(open_err)?;
    if file.metadata().map_err(open_err)?.is_dir() {
        return Err(open_err(std::io::Error::other("is a directory")));
    }
    let summary = read_summary(&mut file).map_err(open_err)?;
    Ok(Input {
        reader: Box::new(file),
        summary,
        name: path.to_string(),
    })
}

fn same_file(a: &str, b: &str) -> bool {
    match (std::fs::canonicalize(a), std::fs::canonicalize(b)) {
        (Ok(a), Ok(b)) => a == b,
        _ => false,
    }
}

/// Labels `input` (a path or `-`) into `output` (a path or `-`).
pub fn label_paths(
    input: Input,
    output: &str,
    mut options: LabelOptions,
    progress: Arc<dyn Progress>,
) -> Result<Report, Error> {
    if output != "-" && same_file(&input.name, output) {
        return Err(Error::Usage(format!(
            "{output}: the output would overwrite the input"
        )));
    }
    options.input_name = Path::new(&input.name)
        .file_name()
        .map_or(input.name.clone(), |n| n.to_string_lossy().into_owned());
    options.summary = input.summary;
    let name = input.name.clone();
    let relabel = |e: Error| match e {
        Error::Read { source, .. } => Error::Read {
            file: name.clone(),
            source,
        },
        Error::Decode { source, .. } => Error::Decode {
            file: name.clone(),
            source,
        },
        Error::MissingChannel {
            topic, what, hint, ..
        } => Error::MissingChannel {
            file: name.clone(),
            topic,
            what,
            hint,
        },
        Error::NothingLabelled {
            frames, reasons, ..
        } => Error::NothingLabelled {
            file: name.clone(),
            frames,
            reasons,
        },
        other => other,
    };
    if output == "-" {
        let sink = mcap::write::NoSeek::new(BufWriter::new(std::io::stdout()));
        options.write_options = options.write_options.disable_seeking(true);
        let (report, sink) =
            pipeline::label(input.reader, sink, options, progress).map_err(relabel)?;
        let mut inner = sink.into_inner();
        inner.flush().map_err(|e| Error::Write {
            file: "<stdout>".to_string(),
            message: e.to_string(),
        })?;
        return Ok(report);
    }
    let (guard, file) = AtomicFile::create(Path::new(output))?;
    let (report, sink) =
        pipeline::label(input.reader, BufWriter::new(file), options, progress).map_err(relabel)?;
    let file = sink.into_inner().map_err(|e| Error::Write {
        file: output.to_string(),
        message: e.error().to_string(),
    })?;
    guard.commit(file)?;
    Ok(report)
}
