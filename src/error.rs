//! The crate's error: one enum whose variants carry the file, the record or topic, what
//! was expected and what was found; [`Error::kind`] maps it to a documented exit status.

use crate::config::ConfigError;
use crate::decode::DecodeError;
use crate::mcap_io::ReadError;
use crate::segment::engine::ModelError;

/// What kind of failure, for the exit status (INTERFACE.md).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ErrorKind {
    /// Bad flags or configuration: exit 2.
    Usage,
    /// Unreadable, corrupt or truncated input, a missing channel, an undecodable message:
    /// exit 3.
    BadInput,
    /// Writing the output failed (disk full, permissions): exit 1.
    Output,
    /// A transient failure, safe to retry: exit 75.
    Transient,
}

impl ErrorKind {
    /// The process exit status.
    pub fn exit_code(self) -> i32 {
        match self {
            Self::Usage => 2,
            Self::BadInput => 3,
            Self::Output => 1,
            Self::Transient => 75,
        }
    }
}

/// A failure of a harl command.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// Invalid configuration.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// Invalid usage.
    #[error("{0}")]
    Usage(String),
    /// The input cannot be opened.
    #[error("{file}: cannot open: {source}")]
    Open {
        /// The input file.
        file: String,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The input log cannot be read further.
    #[error("{file}: {source}")]
    Read {
        /// The input file.
        file: String,
        /// What the reader found.
        source: ReadError,
    },
    /// A channel or message cannot be decoded.
    #[error("{file}: {source}")]
    Decode {
        /// The input file.
        file: String,
        /// The channel, message and what is wrong.
        source: DecodeError,
    },
    /// A required channel is absent.
    #[error("{file}: missing channel {topic} ({what}){hint}")]
    MissingChannel {
        /// The input file.
        file: String,
        /// The topic looked for.
        topic: String,
        /// What it carries.
        what: &'static str,
        /// How to proceed.
        hint: &'static str,
    },
    /// The log has camera frames (or none), but not one could be labelled.
    #[error(
        "{file}: labelled 0 of {frames} camera frames{reasons}: expected at least one label (--allow-empty accepts a run that labels nothing)"
    )]
    NothingLabelled {
        /// The input file.
        file: String,
        /// Camera frames seen.
        frames: u64,
        /// Skip counts by reason, in words.
        reasons: String,
    },
    /// An input holds something other than what was expected (a record, a row).
    #[error("{file}: {what}")]
    Invalid {
        /// The input file.
        file: String,
        /// Where, what was expected and what was found.
        what: String,
    },
    /// The model does not fit the contract, or inference failed.
    #[error(transparent)]
    Model(#[from] ModelError),
    /// The store behind an object URL did not answer, refused the connection or kept
    /// throttling past its retries: worth a retry later (exit 75).
    #[error("{file}: the store is unavailable (retry later): {message}")]
    Unavailable {
        /// The object.
        file: String,
        /// What the store said.
        message: String,
    },
    /// A conditional write found the object changed since it was looked at (another
    /// attempt wrote it): nothing was written; a rerun finds that attempt's output
    /// (exit 75).
    #[error("{file}: written meanwhile by another run; this run wrote nothing")]
    Conflict {
        /// The object.
        file: String,
    },
    /// The output cannot be written.
    #[error("{file}: cannot write: {message}")]
    Write {
        /// The output file.
        file: String,
        /// What went wrong.
        message: String,
    },
}

impl Error {
    /// The kind of failure.
    pub fn kind(&self) -> ErrorKind {
        match self {
            Self::Config(_) | Self::Usage(_) | Self::Model(_) => ErrorKind::Usage,
            Self::Read {
                source: ReadError::Io { source, .. },
                ..
            } if crate::storage::is_store_failure(source) => ErrorKind::Transient,
            Self::Unavailable { .. } | Self::Conflict { .. } => ErrorKind::Transient,
            Self::Open { .. }
            | Self::Read { .. }
            | Self::Decode { .. }
            | Self::MissingChannel { .. }
            | Self::Invalid { .. }
            | Self::NothingLabelled { .. } => ErrorKind::BadInput,
            Self::Write { .. } => ErrorKind::Output,
        }
    }
}
