//! The edges: paths, object URLs and `-` to byte streams. Output goes to a temporary
//! file beside the target, renamed over it only when the run succeeded, or to a
//! multipart upload completed only then, so a failed run leaves nothing.

use std::fs::File;
use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use mcap::write::NoSeek;

use crate::error::Error;
use crate::mcap_io::summary::{Summary, read_summary};
use crate::pipeline::{self, LabelOptions, Progress, Report};
use crate::storage::Location;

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

/// An input opened for reading: the stream and, for a file or an object, its summary.
pub struct Input {
    /// The byte stream, positioned at the start of the log.
    pub reader: Box<dyn std::io::Read + Send>,
    /// The summary section, when the input is a file that has one.
    pub summary: Option<Summary>,
    /// The name used in messages.
    pub name: String,
}

/// Opens `spec`: a path, `file://` or object URL, or standard input for `-`.
pub fn open_input(spec: &str) -> Result<Input, Error> {
    if spec == "-" {
        return Ok(Input {
            reader: Box::new(std::io::stdin()),
            summary: None,
            name: "<stdin>".to_string(),
        });
    }
    // One variant without the `cloud` feature.
    #[allow(clippy::infallible_destructuring_match)]
    let path = match Location::parse(spec)? {
        Location::Local(path) => path,
        #[cfg(feature = "cloud")]
        Location::Object(url) => {
            let (reader, summary) = url.open()?;
            return Ok(Input {
                reader,
                summary,
                name: spec.to_string(),
            });
        }
    };
    let open_err = |source| Error::Open {
        file: spec.to_string(),
        source,
    };
    let mut file = File::open(&path).map_err(open_err)?;
    if file.metadata().map_err(open_err)?.is_dir() {
        return Err(open_err(std::io::Error::other("is a directory")));
    }
    let summary = read_summary(&mut file).map_err(open_err)?;
    Ok(Input {
        reader: Box::new(file),
        summary,
        name: spec.to_string(),
    })
}

fn same_file(a: &str, b: &str) -> bool {
    let (Ok(a), Ok(b)) = (Location::parse(a), Location::parse(b)) else {
        return false;
    };
    match (a.as_local(), b.as_local()) {
        (Some(x), Some(y)) => match (std::fs::canonicalize(x), std::fs::canonicalize(y)) {
            (Ok(x), Ok(y)) => x == y,
            _ => false,
        },
        _ => a == b,
    }
}

/// Where a log is being written: standard output, a temporary file renamed over the
/// target on success, or a multipart upload completed on success. Dropped without
/// [`Output::commit`], it leaves nothing.
pub struct Output {
    target: Target,
    name: String,
}

enum Target {
    Stdout,
    File(AtomicFile),
    #[cfg(feature = "cloud")]
    Object(crate::storage::object::AbortHandle),
}

/// The byte sink of an [`Output`], handed to the writer and back to
/// [`Output::commit`].
pub enum Sink {
    /// A local temporary file.
    File(BufWriter<File>),
    /// Standard output (no seeking).
    Stdout(NoSeek<BufWriter<std::io::Stdout>>),
    /// An object's multipart upload (no seeking).
    #[cfg(feature = "cloud")]
    Object(NoSeek<BufWriter<crate::storage::object::Upload>>),
}

impl Write for Sink {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        match self {
            Self::File(w) => w.write(buf),
            Self::Stdout(w) => w.write(buf),
            #[cfg(feature = "cloud")]
            Self::Object(w) => w.write(buf),
        }
    }

    fn write_all(&mut self, buf: &[u8]) -> std::io::Result<()> {
        match self {
            Self::File(w) => w.write_all(buf),
            Self::Stdout(w) => w.write_all(buf),
            #[cfg(feature = "cloud")]
            Self::Object(w) => w.write_all(buf),
        }
    }

    fn flush(&mut self) -> std::io::Result<()> {
        match self {
            Self::File(w) => w.flush(),
            Self::Stdout(w) => w.flush(),
            #[cfg(feature = "cloud")]
            Self::Object(w) => w.flush(),
        }
    }
}

impl Seek for Sink {
    fn seek(&mut self, to: SeekFrom) -> std::io::Result<u64> {
        match self {
            Self::File(w) => w.seek(to),
            Self::Stdout(w) => w.seek(to),
            #[cfg(feature = "cloud")]
            Self::Object(w) => w.seek(to),
        }
    }
}

/// What a batch's signal handler must undo for an item in flight.
#[derive(Clone)]
pub enum Pending {
    /// Remove this temporary file.
    Temp(PathBuf),
    /// Abort this upload.
    #[cfg(feature = "cloud")]
    Upload(crate::storage::object::AbortHandle),
}

impl Pending {
    /// Removes the temporary file, or aborts the upload (waiting for the store).
    pub fn cancel(&self) {
        match self {
            Self::Temp(p) => {
                let _ = std::fs::remove_file(p);
            }
            #[cfg(feature = "cloud")]
            Self::Upload(h) => h.abort(),
        }
    }
}

impl Output {
    /// Starts writing `spec`: a path, `file://` or object URL, or `-`.
    pub fn create(spec: &str) -> Result<(Self, Sink), Error> {
        Self::create_if(spec, crate::storage::Condition::Any)
    }

    /// As [`Output::create`], the write to an object happening only under `condition`
    /// (a local file is renamed over whatever is there).
    pub fn create_if(
        spec: &str,
        #[cfg_attr(not(feature = "cloud"), allow(unused_variables))]
        condition: crate::storage::Condition,
    ) -> Result<(Self, Sink), Error> {
        if spec == "-" {
            let sink = Sink::Stdout(NoSeek::new(BufWriter::new(std::io::stdout())));
            return Ok((
                Self {
                    target: Target::Stdout,
                    name: "<stdout>".into(),
                },
                sink,
            ));
        }
        match Location::parse(spec)? {
            Location::Local(path) => {
                let (guard, file) = AtomicFile::create(&path)?;
                Ok((
                    Self {
                        target: Target::File(guard),
                        name: spec.to_string(),
                    },
                    Sink::File(BufWriter::new(file)),
                ))
            }
            #[cfg(feature = "cloud")]
            Location::Object(url) => {
                let upload = url.create(condition)?;
                let handle = upload.abort_handle();
                Ok((
                    Self {
                        target: Target::Object(handle),
                        name: spec.to_string(),
                    },
                    Sink::Object(NoSeek::new(BufWriter::with_capacity(1 << 20, upload))),
                ))
            }
        }
    }

    /// Whether the sink seeks (else the mcap writer must be told not to).
    pub fn seekable(&self) -> bool {
        matches!(self.target, Target::File(_))
    }

    /// The name used in messages.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// What a signal handler must undo while this output is unfinished.
    pub fn pending(&self) -> Option<Pending> {
        match &self.target {
            Target::Stdout => None,
            Target::File(guard) => Some(Pending::Temp(guard.temp.clone())),
            #[cfg(feature = "cloud")]
            Target::Object(h) => Some(Pending::Upload(h.clone())),
        }
    }

    /// The store's own failure behind a failed write, when there was one: a write error
    /// becomes exit 75 (unavailable) or 2 (refused) instead of exit 1.
    pub fn explain(&self, e: Error) -> Error {
        #[cfg(feature = "cloud")]
        if let (Target::Object(h), Error::Write { .. }) = (&self.target, &e)
            && let Some(cause) = h.store_failure(&self.name)
        {
            return cause;
        }
        e
    }

    /// Flushes the sink and makes the output appear whole: rename, upload completed.
    pub fn commit(self, sink: Sink) -> Result<(), Error> {
        let fail = |message: String| Error::Write {
            file: self.name.clone(),
            message,
        };
        match (self.target, sink) {
            (Target::File(guard), Sink::File(w)) => {
                let file = w.into_inner().map_err(|e| fail(e.error().to_string()))?;
                guard.commit(file)
            }
            (Target::Stdout, Sink::Stdout(w)) => {
                w.into_inner().flush().map_err(|e| fail(e.to_string()))
            }
            #[cfg(feature = "cloud")]
            (Target::Object(h), Sink::Object(w)) => {
                let upload = w.into_inner().into_inner().map_err(|e| {
                    h.store_failure(&self.name)
                        .unwrap_or_else(|| Error::Unavailable {
                            file: self.name.clone(),
                            message: e.error().to_string(),
                        })
                })?;
                upload.finish()
            }
            _ => Err(fail("internal error: an output and another's sink".into())),
        }
    }
}

/// Labels `input` (opened by [`open_input`]) into `output` (a path, object URL or `-`).
pub fn label_paths(
    input: Input,
    output: &str,
    options: LabelOptions,
    progress: Arc<dyn Progress>,
) -> Result<Report, Error> {
    if output != "-" && same_file(&input.name, output) {
        return Err(Error::Usage(format!(
            "{output}: the output would overwrite the input"
        )));
    }
    let (out, sink) = Output::create(output)?;
    label_to(input, out, sink, options, progress)
}

/// Labels `input` into an output already created (so that a caller can hold its
/// [`Output::pending`] while the run goes on).
pub fn label_to(
    input: Input,
    out: Output,
    sink: Sink,
    options: LabelOptions,
    progress: Arc<dyn Progress>,
) -> Result<Report, Error> {
    let (report, out, sink) = label_uncommitted(input, out, sink, options, progress)?;
    out.commit(sink)?;
    Ok(report)
}

/// As [`label_to`], but hands back the output and its sink, written to the end and not
/// yet committed, so that the caller can commit on another thread while it goes on.
pub fn label_uncommitted(
    input: Input,
    out: Output,
    sink: Sink,
    mut options: LabelOptions,
    progress: Arc<dyn Progress>,
) -> Result<(Report, Output, Sink), Error> {
    options.input_name = Location::parse(&input.name)
        .map(|l| l.file_name())
        .unwrap_or_else(|_| input.name.clone());
    options.summary = input.summary;
    if !out.seekable() {
        options.write_options = options.write_options.disable_seeking(true);
    }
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
    match pipeline::label(input.reader, sink, options, progress) {
        Ok((report, sink)) => Ok((report, out, sink)),
        Err(e) => Err(out.explain(relabel(e))),
    }
}
