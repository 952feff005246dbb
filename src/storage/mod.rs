//! Where logs come from and go to: a local path (or `file://` URL), or, with the `cloud`
//! feature, an object in a bucket: `s3://BUCKET/KEY`, `gs://BUCKET/KEY`,
//! `az://CONTAINER/KEY` (README "Object storage"). Everything above this module speaks
//! of a [`Location`] and never of a store.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::SystemTime;

use crate::error::Error;

#[cfg(feature = "cloud")]
pub mod object;
pub mod tree;

/// The schemes an object URL may have.
pub const OBJECT_SCHEMES: [&str; 3] = ["s3", "gs", "az"];

/// A place a log (or a report, or a manifest) lives.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Location {
    /// A local file or directory.
    Local(PathBuf),
    /// An object, or a prefix of objects, in a bucket.
    #[cfg(feature = "cloud")]
    Object(object::ObjectUrl),
}

impl std::fmt::Display for Location {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Local(p) => write!(f, "{}", p.display()),
            #[cfg(feature = "cloud")]
            Self::Object(u) => write!(f, "{u}"),
        }
    }
}

/// Whether `spec` names an object (has a scheme other than `file://`).
pub fn is_url(spec: &str) -> bool {
    spec.split_once("://")
        .is_some_and(|(scheme, _)| scheme != "file" && !scheme.contains('/'))
}

impl Location {
    /// A path, a `file://` URL, or an object URL. An object URL without the `cloud`
    /// feature, or with a scheme harl does not know, is a usage error (exit 2).
    pub fn parse(spec: &str) -> Result<Self, Error> {
        if let Some(path) = spec.strip_prefix("file://") {
            return Ok(Self::Local(PathBuf::from(path)));
        }
        if !is_url(spec) {
            return Ok(Self::Local(PathBuf::from(spec)));
        }
        let (scheme, _) = spec.split_once("://").unwrap_or_default();
        if !OBJECT_SCHEMES.contains(&scheme) {
            return Err(Error::Usage(format!(
                "{spec}: expected a path, file://, s3://, gs:// or az://, found the scheme `{scheme}://`"
            )));
        }
        #[cfg(feature = "cloud")]
        {
            object::ObjectUrl::parse(spec).map(Self::Object)
        }
        #[cfg(not(feature = "cloud"))]
        Err(Error::Usage(format!(
            "{spec}: object storage needs harl built with the `cloud` feature (cargo build --release --features cloud)"
        )))
    }

    /// `self/name` (`name` may hold `/`).
    pub fn join(&self, name: &str) -> Self {
        match self {
            Self::Local(p) => Self::Local(p.join(name)),
            #[cfg(feature = "cloud")]
            Self::Object(u) => Self::Object(u.join(name)),
        }
    }

    /// The last part of the path or key.
    pub fn file_name(&self) -> String {
        let s = self.to_string();
        let trimmed = s.trim_end_matches('/');
        trimmed.rsplit('/').next().unwrap_or(trimmed).to_string()
    }

    /// The local path, when it is one.
    pub fn as_local(&self) -> Option<&Path> {
        match self {
            Self::Local(p) => Some(p),
            #[cfg(feature = "cloud")]
            Self::Object(_) => None,
        }
    }

    /// The whole of a small text file or object (a manifest, a report).
    pub fn read_to_string(&self) -> Result<String, Error> {
        match self {
            Self::Local(p) => std::fs::read_to_string(p).map_err(|source| Error::Open {
                file: p.display().to_string(),
                source,
            }),
            #[cfg(feature = "cloud")]
            Self::Object(u) => u.read_to_string(),
        }
    }

    /// Writes `bytes` whole or not at all (a temporary file renamed; one PUT), making
    /// the parent directories of a local file.
    pub fn write_whole(&self, bytes: &[u8]) -> Result<(), Error> {
        match self {
            Self::Local(p) => {
                if let Some(dir) = p.parent().filter(|d| !d.as_os_str().is_empty()) {
                    std::fs::create_dir_all(dir).map_err(|e| Error::Write {
                        file: dir.display().to_string(),
                        message: e.to_string(),
                    })?;
                }
                crate::files::write_atomic(p, bytes)
            }
            #[cfg(feature = "cloud")]
            Self::Object(u) => u.put(bytes),
        }
    }

    /// The `harl` metadata record of a finished log, read through its summary (bounded:
    /// the footer, the summary section, one record; ranged reads for an object), or
    /// None when there is no such log or record.
    pub fn harl_metadata(&self) -> Option<BTreeMap<String, String>> {
        match self {
            Self::Local(p) => {
                let mut f = std::fs::File::open(p).ok()?;
                harl_metadata_of(&mut f)
            }
            #[cfg(feature = "cloud")]
            Self::Object(u) => u.harl_metadata(),
        }
    }

    /// The target's `harl` metadata and the write condition that replaces what is
    /// there now and nothing newer ([`Condition::Absent`] when nothing is; for a local
    /// file, [`Condition::Any`]).
    pub fn state(&self) -> TargetState {
        match self {
            Self::Local(_) => TargetState {
                metadata: self.harl_metadata(),
                condition: Condition::Any,
            },
            #[cfg(feature = "cloud")]
            Self::Object(u) => u.state(),
        }
    }

    /// Every `*.mcap` log under this directory or prefix that `harl batch` and `harl
    /// watch` take as input (not hidden, not already labelled), sorted.
    pub fn list_logs(&self) -> Result<Vec<Location>, Error> {
        Ok(self
            .list_logs_with_state()?
            .into_iter()
            .map(|l| l.location)
            .collect())
    }

    /// As [`Location::list_logs`], with each log's size and modification time (what
    /// `harl watch` compares between listings).
    pub fn list_logs_with_state(&self) -> Result<Vec<Listed>, Error> {
        let mut out = Vec::new();
        match self {
            Self::Local(p) => walk_dir(p, &mut out).map_err(|source| Error::Open {
                file: p.display().to_string(),
                source,
            })?,
            #[cfg(feature = "cloud")]
            Self::Object(u) => out.extend(
                u.list_with_state()?
                    .into_iter()
                    .filter(|(o, ..)| crate::watch::is_candidate(Path::new(o.key())))
                    .map(|(o, size, modified)| Listed {
                        location: Self::Object(o),
                        size,
                        modified,
                    }),
            ),
        }
        out.sort_by(|a, b| a.location.cmp(&b.location));
        Ok(out)
    }

    /// The path of `self` below `base` (`a/b.mcap` of `DIR/a/b.mcap` under `DIR`), when
    /// it is below it and of the same kind.
    pub fn relative_to(&self, base: &Location) -> Option<String> {
        match (self, base) {
            (Self::Local(p), Self::Local(b)) => p
                .strip_prefix(b)
                .ok()
                .map(|r| r.to_string_lossy().into_owned()),
            #[cfg(feature = "cloud")]
            (Self::Object(u), Self::Object(b)) => u.relative_to(b),
            #[cfg(feature = "cloud")]
            _ => None,
        }
    }

    /// The files or objects directly under this directory or prefix whose names pass
    /// `keep`, sorted.
    pub fn list_names(&self, keep: &dyn Fn(&str) -> bool) -> Result<Vec<Location>, Error> {
        let mut out = Vec::new();
        match self {
            Self::Local(p) => {
                let entries = std::fs::read_dir(p).map_err(|source| Error::Open {
                    file: p.display().to_string(),
                    source,
                })?;
                for e in entries.flatten() {
                    let name = e.file_name().to_string_lossy().into_owned();
                    if keep(&name) && e.path().is_file() {
                        out.push(Self::Local(e.path()));
                    }
                }
            }
            #[cfg(feature = "cloud")]
            Self::Object(u) => out.extend(
                u.list()?
                    .into_iter()
                    .filter(|o| {
                        o.relative_to(u)
                            .is_some_and(|name| !name.contains('/') && keep(&name))
                    })
                    .map(Self::Object),
            ),
        }
        out.sort();
        Ok(out)
    }
}

/// The `harl` metadata record of a seekable log, through its summary.
pub(crate) fn harl_metadata_of<F: std::io::Read + std::io::Seek>(
    f: &mut F,
) -> Option<BTreeMap<String, String>> {
    let summary = crate::mcap_io::summary::read_summary(f).ok()??;
    let (_, offset, length) = summary.metadata_indexes.iter().find(|m| m.0 == "harl")?;
    crate::mcap_io::summary::read_metadata(f, *offset, *length).ok()?
}

/// When a write may replace what is at its target. Stores that take conditions (S3's
/// If-None-Match and If-Match on PUT, as object_store sends them) apply them
/// atomically to a single PUT; a multipart upload is checked by HEAD just before it is
/// completed; local files are renamed over whatever is there.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub enum Condition {
    /// Whatever is there.
    #[default]
    Any,
    /// Only if nothing is there.
    Absent,
    /// Only if the object is still this version (its ETag).
    Version(String),
}

/// What [`Location::state`] found at a target.
#[derive(Debug, Clone, Default)]
pub struct TargetState {
    /// The `harl` metadata record, when the target is a finished log with one.
    pub metadata: Option<BTreeMap<String, String>>,
    /// The condition under which a write replaces exactly what was found.
    pub condition: Condition,
}

/// A log found by [`Location::list_logs_with_state`].
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Listed {
    /// Where it is.
    pub location: Location,
    /// Its size in bytes.
    pub size: u64,
    /// When it was last written.
    pub modified: SystemTime,
}

/// The candidate logs under `dir`, recursively (hidden folders skipped; symbolic links
/// followed; an entry gone between the listing and its look-up, such as a temporary
/// file renamed, left out).
fn walk_dir(dir: &Path, out: &mut Vec<Listed>) -> std::io::Result<()> {
    for entry in std::fs::read_dir(dir)? {
        let path = entry?.path();
        let meta = match std::fs::metadata(&path) {
            Ok(meta) => meta,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => continue,
            Err(e) => return Err(e),
        };
        let hidden = path
            .file_name()
            .is_some_and(|n| n.to_string_lossy().starts_with('.'));
        if meta.is_dir() && !hidden {
            walk_dir(&path, out)?;
        } else if meta.is_file() && crate::watch::is_candidate(&path) {
            out.push(Listed {
                location: Location::Local(path),
                size: meta.len(),
                modified: meta.modified().unwrap_or(SystemTime::UNIX_EPOCH),
            });
        }
    }
    Ok(())
}

/// An error of the store itself behind an I/O error, so that a failed read or write deep
/// in the pipeline still exits as the store's failure does: 75 when it stayed
/// unavailable (refused connections, throttling, timeouts past the retries), 2 when it
/// refused for good (credentials, permissions, no `cloud` feature).
#[derive(Debug)]
pub struct StoreFailure {
    /// What the store said.
    pub message: String,
    /// It refused for good (exit 2), rather than stayed unavailable (exit 75).
    pub refused: bool,
}

impl StoreFailure {
    /// An I/O error carrying a store that stayed unavailable.
    pub fn unavailable(message: String) -> std::io::Error {
        std::io::Error::other(Self {
            message,
            refused: false,
        })
    }

    /// An I/O error carrying a store that refused.
    pub fn refused(message: String) -> std::io::Error {
        std::io::Error::other(Self {
            message,
            refused: true,
        })
    }
}

impl std::fmt::Display for StoreFailure {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.message)
    }
}

impl std::error::Error for StoreFailure {}

fn store_failure(e: &std::io::Error) -> Option<&StoreFailure> {
    e.get_ref()?.downcast_ref::<StoreFailure>()
}

/// Whether `e` carries a store that stayed unavailable.
pub fn is_store_failure(e: &std::io::Error) -> bool {
    store_failure(e).is_some_and(|f| !f.refused)
}

/// Whether `e` carries a store that refused.
pub fn is_store_refusal(e: &std::io::Error) -> bool {
    store_failure(e).is_some_and(|f| f.refused)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn locations_parse_paths_files_and_objects() {
        assert_eq!(
            Location::parse("a/b.mcap").unwrap(),
            Location::Local("a/b.mcap".into())
        );
        assert_eq!(
            Location::parse("file:///x/y.mcap").unwrap(),
            Location::Local("/x/y.mcap".into())
        );
        assert_eq!(Location::parse("a/b.mcap").unwrap().file_name(), "b.mcap");
        let e = Location::parse("ftp://host/x.mcap").unwrap_err();
        assert!(e.to_string().contains("ftp://"), "{e}");
        assert_eq!(e.kind(), crate::error::ErrorKind::Usage);
        assert!(is_url("s3://b/k"));
        assert!(!is_url("dir/with://odd"));
        #[cfg(feature = "cloud")]
        {
            let l = Location::parse("s3://bucket/logs/run 1.mcap").unwrap();
            assert_eq!(l.to_string(), "s3://bucket/logs/run 1.mcap");
            assert_eq!(l.file_name(), "run 1.mcap");
            let p = Location::parse("s3://bucket/out/").unwrap();
            assert_eq!(
                p.join("x.labelled.mcap").to_string(),
                "s3://bucket/out/x.labelled.mcap"
            );
            assert!(Location::parse("s3:///key").is_err());
        }
        #[cfg(not(feature = "cloud"))]
        {
            let e = Location::parse("s3://bucket/k.mcap").unwrap_err();
            assert!(e.to_string().contains("--features cloud"), "{e}");
        }
    }
}
