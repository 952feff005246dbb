//! File-tree access for readers of folder datasets (`harl import a2d2`): the same few
//! operations on a local folder or, with the `cloud` feature, on an object prefix.
//!
//! Paths stay `Path`s (`s3://BUCKET/KEY` joins, takes parents and file names as a path
//! does) and each call decides by its path which side serves it. Errors are I/O errors,
//! so that readers keep one error path: a missing object is `NotFound`; a store that
//! stayed unavailable or refused (credentials, permissions, no cloud feature) carries a
//! [`StoreFailure`] (exit 75 or 2).

use std::io::Read;
use std::path::{Path, PathBuf};

use super::{Location, StoreFailure};
use crate::error::Error;

fn io(e: Error) -> std::io::Error {
    match e {
        Error::Open { source, .. } => source,
        Error::Usage(m) => StoreFailure::refused(m),
        Error::Unavailable { message, .. } => StoreFailure::unavailable(message),
        other => std::io::Error::other(other.to_string()),
    }
}

fn locate(path: &Path) -> std::io::Result<Location> {
    Location::parse(&path.to_string_lossy()).map_err(io)
}

/// The whole file or object.
pub fn read(path: &Path) -> std::io::Result<Vec<u8>> {
    match locate(path)? {
        Location::Local(p) => std::fs::read(p),
        #[cfg(feature = "cloud")]
        Location::Object(u) => u.read_bytes().map_err(io),
    }
}

/// The file or object as a stream (never whole in memory).
pub fn open(path: &Path) -> std::io::Result<Box<dyn Read + Send>> {
    match locate(path)? {
        Location::Local(p) => Ok(Box::new(std::fs::File::open(p)?)),
        #[cfg(feature = "cloud")]
        Location::Object(u) => {
            // HEAD first, so that a missing object is NotFound here and not later.
            if !u.exists().map_err(io)? {
                return Err(std::io::Error::new(
                    std::io::ErrorKind::NotFound,
                    "no such object",
                ));
            }
            Ok(Box::new(u.stream().map_err(io)?))
        }
    }
}

/// What lies directly in the folder: (path, whether it is a folder), sorted; entries
/// that cannot be looked at are left out.
pub fn read_dir(path: &Path) -> std::io::Result<Vec<(PathBuf, bool)>> {
    let mut out: Vec<(PathBuf, bool)> = match locate(path)? {
        Location::Local(p) => std::fs::read_dir(p)?
            .filter_map(Result::ok)
            .filter_map(|e| Some((e.path(), e.path().metadata().ok()?.is_dir())))
            .collect(),
        #[cfg(feature = "cloud")]
        Location::Object(u) => {
            let entries = u.entries().map_err(io)?;
            if entries.is_empty() {
                return Err(std::io::Error::new(
                    std::io::ErrorKind::NotFound,
                    "no objects under this prefix",
                ));
            }
            entries
                .into_iter()
                .map(|(e, dir)| (PathBuf::from(e.to_string().trim_end_matches('/')), dir))
                .collect()
        }
    };
    out.sort();
    Ok(out)
}

/// Whether the path is a folder (for an object prefix: anything lies below it).
pub fn is_dir(path: &Path) -> bool {
    match locate(path) {
        Ok(Location::Local(p)) => p.is_dir(),
        #[cfg(feature = "cloud")]
        Ok(Location::Object(u)) => u.has_children().unwrap_or(false),
        Err(_) => false,
    }
}

/// Whether the path is a file (an object).
pub fn is_file(path: &Path) -> bool {
    match locate(path) {
        Ok(Location::Local(p)) => p.is_file(),
        #[cfg(feature = "cloud")]
        Ok(Location::Object(u)) => u.exists().unwrap_or(false),
        Err(_) => false,
    }
}
