//! Objects in buckets, through the object_store crate (feature `cloud`).
//!
//! - Stores come from the usual environment: `AmazonS3Builder::from_env` (`AWS_*`:
//!   credentials, region, `AWS_ENDPOINT_URL` for S3-compatible stores,
//!   `AWS_ALLOW_HTTP`), `GoogleCloudStorageBuilder::from_env` (`GOOGLE_*`),
//!   `MicrosoftAzureBuilder::from_env` (`AZURE_*`); one store a bucket per process.
//! - Retries: the store's own (exponential backoff on throttling, 5xx, refused or reset
//!   connections), at most `HARL_STORE_RETRIES` times (10) within
//!   `HARL_STORE_RETRY_TIMEOUT_S` seconds (180). What still fails is
//!   [`Error::Unavailable`] (exit 75); a missing object is exit 3; refused credentials
//!   or a bad URL exit 2.
//! - Reads stream: a task on this module's runtime pulls the object's body and hands
//!   it over a bounded channel ([`READ_AHEAD`] pieces), so a log is never whole in
//!   memory. The summary section comes by ranged reads ([`Ranged`]): the object's
//!   last 64 KiB in the first request, which also tells its size.
//! - Writes: an object that ends under one part ([`PART_BYTES`]) is one PUT, sent when
//!   the run succeeded; a larger one is a multipart upload, started when its first
//!   part is full, at most [`PARTS_IN_FLIGHT`] parts at once. Nothing is visible until
//!   the PUT or the upload completes, and an upload that is dropped unfinished (a
//!   failed run) or stopped ([`AbortHandle`], on SIGTERM) is aborted, its parts
//!   deleted. A write may be conditional ([`Condition`]): the PUT carries it
//!   (`If-None-Match: *`, `If-Match`), a multipart upload is checked by HEAD before it
//!   is completed; a condition that failed is [`Error::Conflict`], nothing written.
//!
//! The runtime is this module's own (two threads), so the blocking pipeline threads
//! only ever wait on channels, never enter a runtime.

use std::collections::BTreeMap;
use std::io::{Read, Seek, SeekFrom, Write};
use std::sync::{Arc, Condvar, Mutex, OnceLock};
use std::time::Duration;

use ::bytes::Bytes;
use futures_util::StreamExt;
use object_store::path::Path as Key;
use object_store::{
    ObjectStore, ObjectStoreExt, PutMode, PutOptions, PutPayload, RetryConfig, UpdateVersion,
    WriteMultipart,
};

use super::{Condition, StoreFailure};
use crate::error::Error;
use crate::mcap_io::summary::Summary;

/// Bytes of one multipart part (S3's smallest allowed part is 5 MiB).
pub const PART_BYTES: usize = 5 << 20;
/// Parts uploading at once.
pub const PARTS_IN_FLIGHT: usize = 2;
/// Body pieces buffered ahead of the reader (hyper hands over at most about 400 KiB a
/// piece, so a few MiB at most).
pub const READ_AHEAD: usize = 8;
/// Bytes gathered before they are handed to the upload task.
const HANDOFF_BYTES: usize = 1 << 20;
/// How long a drop or a signal waits for an upload's abort to finish.
const ABORT_WAIT: Duration = Duration::from_secs(20);

/// `scheme://bucket/key`.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct ObjectUrl {
    scheme: String,
    bucket: String,
    key: String,
}

impl std::fmt::Display for ObjectUrl {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}://{}/{}", self.scheme, self.bucket, self.key)
    }
}

fn runtime() -> &'static tokio::runtime::Runtime {
    static RT: OnceLock<tokio::runtime::Runtime> = OnceLock::new();
    RT.get_or_init(|| {
        tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .thread_name("harl-store")
            .enable_all()
            .build()
            .expect("the object store's runtime starts")
    })
}

fn env_number<T: std::str::FromStr>(name: &str, default: T) -> Result<T, Error> {
    match std::env::var(name) {
        Ok(v) => v.trim().parse().map_err(|_| {
            Error::Usage(format!(
                "{name}: expected a non-negative number, found `{v}`"
            ))
        }),
        Err(_) => Ok(default),
    }
}

fn retry_config() -> Result<RetryConfig, Error> {
    Ok(RetryConfig {
        max_retries: env_number("HARL_STORE_RETRIES", 10usize)?,
        retry_timeout: Duration::from_secs_f64(env_number("HARL_STORE_RETRY_TIMEOUT_S", 180.0)?),
        ..RetryConfig::default()
    })
}

/// Whether the store said no for good (credentials, permissions, a bad key or request):
/// a configuration error, not worth a retry.
fn refused(e: &object_store::Error) -> bool {
    use object_store::Error as E;
    matches!(
        e,
        E::PermissionDenied { .. }
            | E::Unauthenticated { .. }
            | E::UnknownConfigurationKey { .. }
            | E::InvalidPath { .. }
            | E::NotSupported { .. }
            | E::NotImplemented { .. }
    )
}

fn one_line(s: impl std::fmt::Display) -> String {
    s.to_string()
        .split_whitespace()
        .collect::<Vec<_>>()
        .join(" ")
}

impl ObjectUrl {
    /// Splits `scheme://bucket/key`; the key may be empty (a whole bucket) or end in
    /// `/` (a prefix).
    pub fn parse(spec: &str) -> Result<Self, Error> {
        let (scheme, rest) = spec
            .split_once("://")
            .ok_or_else(|| Error::Usage(format!("{spec}: expected scheme://bucket/key")))?;
        let (bucket, key) = rest.split_once('/').unwrap_or((rest, ""));
        if bucket.is_empty() {
            return Err(Error::Usage(format!(
                "{spec}: expected {scheme}://BUCKET/KEY, found no bucket"
            )));
        }
        Ok(Self {
            scheme: scheme.to_string(),
            bucket: bucket.to_string(),
            key: key.to_string(),
        })
    }

    /// The key (path inside the bucket).
    pub fn key(&self) -> &str {
        &self.key
    }

    /// `self/name`.
    pub fn join(&self, name: &str) -> Self {
        let key = if self.key.is_empty() {
            name.to_string()
        } else {
            format!("{}/{name}", self.key.trim_end_matches('/'))
        };
        Self {
            key,
            ..self.clone()
        }
    }

    fn path(&self) -> Key {
        Key::from(self.key.as_str())
    }

    fn fail(&self, e: object_store::Error) -> Error {
        match e {
            object_store::Error::NotFound { .. } => Error::Open {
                file: self.to_string(),
                source: std::io::Error::new(std::io::ErrorKind::NotFound, "no such object"),
            },
            e if refused(&e) => Error::Usage(format!("{self}: the store refused: {}", one_line(e))),
            other => Error::Unavailable {
                file: self.to_string(),
                message: one_line(other),
            },
        }
    }

    /// This bucket's store, built once a process.
    fn store(&self) -> Result<Arc<dyn ObjectStore>, Error> {
        static STORES: Mutex<BTreeMap<(String, String), Arc<dyn ObjectStore>>> =
            Mutex::new(BTreeMap::new());
        let id = (self.scheme.clone(), self.bucket.clone());
        let mut stores = STORES
            .lock()
            .map_err(|_| Error::Usage("object stores: poisoned".into()))?;
        if let Some(s) = stores.get(&id) {
            return Ok(s.clone());
        }
        let retry = retry_config()?;
        fn shared<S: ObjectStore>(
            built: object_store::Result<S>,
        ) -> object_store::Result<Arc<dyn ObjectStore>> {
            built.map(|s| Arc::new(s) as Arc<dyn ObjectStore>)
        }
        use object_store::{aws, azure, gcp};
        let bucket = self.bucket.as_str();
        let store = match self.scheme.as_str() {
            "s3" => shared(
                aws::AmazonS3Builder::from_env()
                    .with_bucket_name(bucket)
                    .with_retry(retry)
                    .build(),
            ),
            "gs" => shared(
                gcp::GoogleCloudStorageBuilder::from_env()
                    .with_bucket_name(bucket)
                    .with_retry(retry)
                    .build(),
            ),
            "az" => shared(
                azure::MicrosoftAzureBuilder::from_env()
                    .with_container_name(bucket)
                    .with_retry(retry)
                    .build(),
            ),
            other => {
                return Err(Error::Usage(format!(
                    "{self}: expected s3://, gs:// or az://, found {other}://"
                )));
            }
        }
        .map_err(|e| Error::Usage(format!("{self}: cannot set up the store: {}", one_line(e))))?;
        stores.insert(id, store.clone());
        Ok(store)
    }

    /// The object's size in bytes.
    pub fn size(&self) -> Result<u64, Error> {
        let store = self.store()?;
        let path = self.path();
        runtime()
            .block_on(async move { store.head(&path).await })
            .map(|m| m.size)
            .map_err(|e| self.fail(e))
    }

    /// Opens the object for reading: its summary by ranged reads, then a stream of its
    /// body from the start.
    pub fn open(&self) -> Result<(Box<dyn Read + Send>, Option<Summary>), Error> {
        let mut ranged = Ranged::open(self)?;
        let summary =
            crate::mcap_io::summary::read_summary(&mut ranged).map_err(|e| Error::Unavailable {
                file: self.to_string(),
                message: one_line(e),
            })?;
        Ok((Box::new(self.stream()?), summary))
    }

    /// The object's body as a blocking reader.
    pub fn stream(&self) -> Result<ObjectReader, Error> {
        let store = self.store()?;
        let path = self.path();
        let shown = self.to_string();
        let (tx, rx) = tokio::sync::mpsc::channel(READ_AHEAD);
        runtime().spawn(async move {
            let body = match store.get(&path).await {
                Ok(r) => r,
                Err(e) => {
                    let _ = tx.send(Err(one_line(e))).await;
                    return;
                }
            };
            let mut pieces = body.into_stream();
            while let Some(piece) = pieces.next().await {
                let failed = piece.is_err();
                if tx.send(piece.map_err(one_line)).await.is_err() || failed {
                    return;
                }
            }
            tracing::debug!("{shown}: read to the end");
        });
        Ok(ObjectReader {
            rx,
            current: Bytes::new(),
        })
    }

    /// The whole of a small object.
    pub fn read_to_string(&self) -> Result<String, Error> {
        String::from_utf8(self.read_bytes()?).map_err(|_| Error::Invalid {
            file: self.to_string(),
            what: "expected UTF-8 text, found other bytes".into(),
        })
    }

    /// The whole of an object (a frame, a small JSON file).
    pub fn read_bytes(&self) -> Result<Vec<u8>, Error> {
        let store = self.store()?;
        let path = self.path();
        runtime()
            .block_on(async move { store.get(&path).await?.bytes().await })
            .map(|b| b.to_vec())
            .map_err(|e| self.fail(e))
    }

    /// Whether the object exists (HEAD).
    pub fn exists(&self) -> Result<bool, Error> {
        match self.size() {
            Ok(_) => Ok(true),
            Err(Error::Open { .. }) => Ok(false),
            Err(e) => Err(e),
        }
    }

    /// Whether any object lies below this key taken as a folder (one listing page).
    pub fn has_children(&self) -> Result<bool, Error> {
        let store = self.store()?;
        let prefix = self.path();
        let first = runtime().block_on(async move { store.list(Some(&prefix)).next().await });
        match first {
            None => Ok(false),
            Some(Ok(_)) => Ok(true),
            Some(Err(e)) => Err(self.fail(e)),
        }
    }

    /// What lies directly below this key taken as a folder: (object or folder, whether
    /// it is a folder), sorted.
    pub fn entries(&self) -> Result<Vec<(ObjectUrl, bool)>, Error> {
        let store = self.store()?;
        let prefix = self.path();
        let listed = runtime()
            .block_on(async move { store.list_with_delimiter(Some(&prefix)).await })
            .map_err(|e| self.fail(e))?;
        let at = |key: &Key| Self {
            key: key.to_string(),
            ..self.clone()
        };
        let mut out: Vec<(ObjectUrl, bool)> = listed
            .common_prefixes
            .iter()
            .map(|p| (at(p), true))
            .chain(listed.objects.iter().map(|o| (at(&o.location), false)))
            .collect();
        out.sort();
        Ok(out)
    }

    /// One PUT: the object is whole or absent.
    pub fn put(&self, bytes: &[u8]) -> Result<(), Error> {
        let store = self.store()?;
        let path = self.path();
        let payload = PutPayload::from(bytes.to_vec());
        runtime()
            .block_on(async move { store.put(&path, payload).await })
            .map(|_| ())
            .map_err(|e| write_fail(self, e))
    }

    /// Every object under this prefix.
    pub fn list(&self) -> Result<Vec<ObjectUrl>, Error> {
        Ok(self
            .list_with_state()?
            .into_iter()
            .map(|(u, ..)| u)
            .collect())
    }

    /// Every object under this prefix, with its size and last modification.
    pub fn list_with_state(&self) -> Result<Vec<(ObjectUrl, u64, std::time::SystemTime)>, Error> {
        let store = self.store()?;
        let prefix = self.path();
        let found: Vec<_> =
            runtime().block_on(async move { store.list(Some(&prefix)).collect::<Vec<_>>().await });
        let mut out = Vec::with_capacity(found.len());
        for meta in found {
            let meta = meta.map_err(|e| self.fail(e))?;
            let url = Self {
                key: meta.location.to_string(),
                ..self.clone()
            };
            out.push((
                url,
                meta.size,
                std::time::SystemTime::from(meta.last_modified),
            ));
        }
        Ok(out)
    }

    /// The key of `self` below the prefix `base`, in the same bucket.
    pub fn relative_to(&self, base: &ObjectUrl) -> Option<String> {
        if (&self.scheme, &self.bucket) != (&base.scheme, &base.bucket) {
            return None;
        }
        let prefix = base.key.trim_end_matches('/');
        if prefix.is_empty() {
            return Some(self.key.clone());
        }
        self.key
            .strip_prefix(prefix)?
            .strip_prefix('/')
            .map(str::to_string)
    }

    /// The object's `harl` metadata (by ranged reads) and the condition for replacing
    /// this very version of it (or for creating it, when it is missing).
    pub fn state(&self) -> super::TargetState {
        match Ranged::open(self) {
            Ok(mut ranged) => {
                let condition = match ranged.e_tag.clone() {
                    Some(tag) => Condition::Version(tag),
                    None => Condition::Any,
                };
                super::TargetState {
                    metadata: super::harl_metadata_of(&mut ranged),
                    condition,
                }
            }
            Err(Error::Open { .. }) => super::TargetState {
                metadata: None,
                condition: Condition::Absent,
            },
            Err(_) => super::TargetState::default(),
        }
    }

    /// The `harl` metadata of a finished labelled object, by ranged reads.
    pub fn harl_metadata(&self) -> Option<BTreeMap<String, String>> {
        let mut ranged = Ranged::open(self).ok()?;
        super::harl_metadata_of(&mut ranged)
    }

    /// Starts writing this key: a single PUT when the object stays under one part, a
    /// multipart upload (started once the first part is full) when it grows past it.
    ///
    /// Under `condition` the write happens only if the target is still as it was
    /// ([`Condition`]); else it ends in [`Error::Conflict`] and nothing is written.
    pub fn create(&self, condition: Condition) -> Result<Upload, Error> {
        let store = self.store()?;
        let state = Arc::new(UploadState::default());
        let (tx, rx) = tokio::sync::mpsc::channel(PARTS_IN_FLIGHT);
        runtime().spawn(drive(store, self.path(), condition, rx, state.clone()));
        Ok(Upload {
            tx: Some(tx),
            buf: Vec::with_capacity(HANDOFF_BYTES),
            state,
            name: self.to_string(),
        })
    }
}

/// A failed write: exit 2 when the store refused (no such bucket among it), else 75.
fn write_fail(url: &ObjectUrl, e: object_store::Error) -> Error {
    let ended = Ended::of(e);
    let name = url.to_string();
    ended.error(&name).unwrap_or(Error::Write {
        file: name,
        message: ended.message(),
    })
}

/// The body of an object, read through the module's runtime.
pub struct ObjectReader {
    rx: tokio::sync::mpsc::Receiver<Result<Bytes, String>>,
    current: Bytes,
}

impl Read for ObjectReader {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        while self.current.is_empty() {
            match self.rx.blocking_recv() {
                Some(Ok(piece)) => self.current = piece,
                Some(Err(message)) => {
                    return Err(StoreFailure::unavailable(message));
                }
                None => return Ok(0),
            }
        }
        let n = buf.len().min(self.current.len());
        buf[..n].copy_from_slice(&self.current[..n]);
        self.current = self.current.slice(n..);
        Ok(n)
    }
}

/// Ranged reads of an object as `Read + Seek`: the footer, the summary section, a
/// metadata record. The object's last [`TAIL_BYTES`] come with the first request (a
/// suffix range, which also gives the size: no HEAD); a read inside them costs no
/// request, any other one request.
pub struct Ranged {
    store: Arc<dyn ObjectStore>,
    path: Key,
    size: u64,
    pos: u64,
    /// Where the tail starts, and its bytes.
    tail: (u64, Bytes),
    /// The version read, when the store tells it.
    e_tag: Option<String>,
}

/// Bytes fetched from an object's end when it is opened: the footer and, for most logs,
/// the summary section.
const TAIL_BYTES: u64 = 64 << 10;

impl Ranged {
    /// One suffix-range GET (a missing object: [`Error::Open`], exit 3). A store that
    /// refuses suffix ranges on an empty object is asked by HEAD.
    fn open(url: &ObjectUrl) -> Result<Self, Error> {
        let store = url.store()?;
        let path = url.path();
        let options = object_store::GetOptions {
            range: Some(object_store::GetRange::Suffix(TAIL_BYTES)),
            ..Default::default()
        };
        let (s, p) = (store.clone(), path.clone());
        let got = runtime().block_on(async move {
            let r = s.get_opts(&p, options).await?;
            let (size, start, e_tag) = (r.meta.size, r.range.start, r.meta.e_tag.clone());
            Ok::<_, object_store::Error>((size, start, e_tag, r.bytes().await?))
        });
        let (size, tail, e_tag) = match got {
            Ok((size, start, e_tag, bytes)) => (size, (start, bytes), e_tag),
            Err(e @ object_store::Error::NotFound { .. }) => return Err(url.fail(e)),
            Err(e) => match url.size() {
                Ok(0) => (0, (0, Bytes::new()), None),
                Ok(_) => return Err(url.fail(e)),
                Err(head) => return Err(head),
            },
        };
        Ok(Self {
            store,
            path,
            size,
            pos: 0,
            tail,
            e_tag,
        })
    }
}

impl Read for Ranged {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        if self.pos >= self.size || buf.is_empty() {
            return Ok(0);
        }
        let end = self.size.min(self.pos + buf.len() as u64);
        let (start, tail) = &self.tail;
        if self.pos >= *start && end <= start + tail.len() as u64 {
            let from = (self.pos - start) as usize;
            let n = (end - self.pos) as usize;
            buf[..n].copy_from_slice(&tail[from..from + n]);
            self.pos = end;
            return Ok(n);
        }
        let store = self.store.clone();
        let path = self.path.clone();
        let range = self.pos..end;
        let bytes = runtime()
            .block_on(async move { store.get_range(&path, range).await })
            .map_err(|e| StoreFailure::unavailable(one_line(e)))?;
        let n = bytes.len().min(buf.len());
        buf[..n].copy_from_slice(&bytes[..n]);
        self.pos += n as u64;
        Ok(n)
    }
}

impl Seek for Ranged {
    fn seek(&mut self, to: SeekFrom) -> std::io::Result<u64> {
        let pos = match to {
            SeekFrom::Start(p) => Some(p),
            SeekFrom::End(d) => self.size.checked_add_signed(d),
            SeekFrom::Current(d) => self.pos.checked_add_signed(d),
        };
        self.pos = pos.ok_or_else(|| {
            std::io::Error::new(std::io::ErrorKind::InvalidInput, "seek before the start")
        })?;
        Ok(self.pos)
    }
}

enum Msg {
    Data(Bytes),
    Finish,
}

/// How an upload ended.
#[derive(Clone, Debug)]
enum Ended {
    Done,
    Aborted,
    /// The store refused (credentials, permissions, no such bucket): exit 2.
    Refused(String),
    /// The store failed past its retries: exit 75.
    Failed(String),
    /// The write's condition no longer held: exit 75, nothing written.
    Conflict,
}

impl Ended {
    fn of(e: object_store::Error) -> Self {
        match e {
            // A write finds no object missing, only a bucket.
            object_store::Error::NotFound { .. } => Self::Refused("no such bucket".into()),
            object_store::Error::AlreadyExists { .. }
            | object_store::Error::Precondition { .. } => Self::Conflict,
            e if refused(&e) => Self::Refused(one_line(e)),
            other => Self::Failed(one_line(other)),
        }
    }

    fn message(&self) -> String {
        match self {
            Self::Done => "the upload finished".into(),
            Self::Aborted => "the upload was aborted".into(),
            Self::Conflict => "written meanwhile by another run".into(),
            Self::Refused(m) | Self::Failed(m) => m.clone(),
        }
    }

    /// The error a run ends with when the store ended the upload.
    fn error(&self, name: &str) -> Option<Error> {
        match self {
            Self::Refused(m) => Some(Error::Usage(format!("{name}: the store refused: {m}"))),
            Self::Failed(m) => Some(Error::Unavailable {
                file: name.to_string(),
                message: m.clone(),
            }),
            Self::Conflict => Some(Error::Conflict {
                file: name.to_string(),
            }),
            Self::Done | Self::Aborted => None,
        }
    }
}

/// What an upload's task came to: `None` while it runs.
#[derive(Default)]
struct UploadState {
    outcome: Mutex<Option<Ended>>,
    done: Condvar,
    stop: tokio::sync::Notify,
}

impl UploadState {
    fn set(&self, outcome: Ended) {
        if let Ok(mut o) = self.outcome.lock() {
            *o = Some(outcome);
        }
        self.done.notify_all();
    }

    fn wait(&self, limit: Duration) -> Option<Ended> {
        let guard = self.outcome.lock().ok()?;
        let (guard, _) = self
            .done
            .wait_timeout_while(guard, limit, |o| o.is_none())
            .ok()?;
        guard.clone()
    }
}

/// The upload's task: gathers the first part's bytes; finished before they fill a
/// part, they go as one PUT (one request, and the object is whole or absent); past
/// that, a multipart upload takes them, at most [`PARTS_IN_FLIGHT`] parts at once, and
/// is completed on [`Msg::Finish`] or aborted on a stop or a dropped sender.
async fn drive(
    store: Arc<dyn ObjectStore>,
    path: Key,
    condition: Condition,
    mut rx: tokio::sync::mpsc::Receiver<Msg>,
    state: Arc<UploadState>,
) {
    let mut first: Vec<Bytes> = Vec::new();
    let mut gathered = 0usize;
    let mut writer: Option<WriteMultipart> = None;
    async fn abort(writer: Option<WriteMultipart>) {
        if let Some(w) = writer {
            let _ = w.abort().await;
        }
    }
    let outcome = loop {
        tokio::select! {
            _ = state.stop.notified() => {
                abort(writer).await;
                break Ended::Aborted;
            }
            msg = rx.recv() => match msg {
                Some(Msg::Data(bytes)) => {
                    if let Some(w) = writer.as_mut() {
                        if let Err(e) = w.wait_for_capacity(PARTS_IN_FLIGHT).await {
                            abort(writer).await;
                            break Ended::of(e);
                        }
                        w.put(bytes);
                        continue;
                    }
                    gathered += bytes.len();
                    first.push(bytes);
                    if gathered >= PART_BYTES {
                        match store.put_multipart(&path).await {
                            Ok(upload) => {
                                let mut w = WriteMultipart::new_with_chunk_size(upload, PART_BYTES);
                                for b in first.drain(..) {
                                    w.put(b);
                                }
                                writer = Some(w);
                            }
                            Err(e) => break Ended::of(e),
                        }
                    }
                }
                Some(Msg::Finish) => {
                    let result = match writer {
                        Some(w) => match still_holds(&*store, &path, &condition).await {
                            Ok(true) => w.finish().await.map(|_| ()),
                            Ok(false) => {
                                abort(Some(w)).await;
                                break Ended::Conflict;
                            }
                            Err(e) => {
                                abort(Some(w)).await;
                                Err(e)
                            }
                        },
                        None => {
                            let mode = match &condition {
                                Condition::Any => PutMode::Overwrite,
                                Condition::Absent => PutMode::Create,
                                Condition::Version(tag) => PutMode::Update(UpdateVersion {
                                    e_tag: Some(tag.clone()),
                                    version: None,
                                }),
                            };
                            let payload = first.drain(..).collect::<PutPayload>();
                            match store.put_opts(&path, payload.clone(), PutOptions::from(mode)).await {
                                // Conditions switched off for a store without them
                                // (AWS_CONDITIONAL_PUT=disabled): write as told.
                                Err(object_store::Error::NotImplemented { .. }) => {
                                    store.put(&path, payload).await.map(|_| ())
                                }
                                r => r.map(|_| ()),
                            }
                        }
                    };
                    break result.map_or_else(Ended::of, |()| Ended::Done);
                }
                None => {
                    abort(writer).await;
                    break Ended::Aborted;
                }
            }
        }
    };
    state.set(outcome);
}

/// Whether `condition` still holds for the object at `path` (a HEAD): the check before
/// a multipart upload is completed, which takes no condition itself.
async fn still_holds(
    store: &dyn ObjectStore,
    path: &Key,
    condition: &Condition,
) -> Result<bool, object_store::Error> {
    if *condition == Condition::Any {
        return Ok(true);
    }
    let found = match store.head(path).await {
        Ok(meta) => Some(meta.e_tag),
        Err(object_store::Error::NotFound { .. }) => None,
        Err(e) => return Err(e),
    };
    Ok(match (condition, found) {
        (Condition::Absent, found) => found.is_none(),
        (Condition::Version(tag), Some(Some(now))) => *tag == now,
        _ => false,
    })
}

/// A multipart upload as a blocking writer. [`Upload::finish`] completes it; dropping
/// it unfinished aborts it (and waits for the abort).
pub struct Upload {
    tx: Option<tokio::sync::mpsc::Sender<Msg>>,
    buf: Vec<u8>,
    state: Arc<UploadState>,
    name: String,
}

/// Stops an upload from another thread (a signal handler) and waits for its abort.
#[derive(Clone)]
pub struct AbortHandle(Arc<UploadState>);

impl AbortHandle {
    /// Aborts the upload unless it already ended; waits up to 20 s for the store.
    pub fn abort(&self) {
        self.0.stop.notify_one();
        let _ = self.0.wait(ABORT_WAIT);
    }

    /// The error the store ended the upload with (not an abort): exit 2 when it
    /// refused, 75 when it stayed unavailable.
    pub fn store_failure(&self, name: &str) -> Option<Error> {
        self.0.outcome.lock().ok()?.as_ref()?.error(name)
    }
}

impl Upload {
    /// A handle to stop this upload from elsewhere.
    pub fn abort_handle(&self) -> AbortHandle {
        AbortHandle(self.state.clone())
    }

    fn hand_off(&mut self) -> std::io::Result<()> {
        if self.buf.is_empty() {
            return Ok(());
        }
        let bytes = Bytes::from(std::mem::replace(
            &mut self.buf,
            Vec::with_capacity(HANDOFF_BYTES),
        ));
        let sent = self
            .tx
            .as_ref()
            .is_some_and(|tx| tx.blocking_send(Msg::Data(bytes)).is_ok());
        if sent {
            Ok(())
        } else {
            let why = self
                .state
                .wait(ABORT_WAIT)
                .map_or_else(|| "the upload stopped".into(), |e| e.message());
            Err(StoreFailure::unavailable(why))
        }
    }

    /// Sends what is left and completes the upload: the object appears whole.
    pub fn finish(mut self) -> Result<(), Error> {
        let name = self.name.clone();
        let fail = |message: String| Error::Unavailable {
            file: name.clone(),
            message,
        };
        // A hand-off or a send that fails finds the task ended; its outcome says why
        // (refused, unavailable, a failed condition).
        if self.hand_off().is_ok()
            && let Some(tx) = self.tx.take()
        {
            let _ = tx.blocking_send(Msg::Finish);
        }
        match self.state.wait(Duration::from_secs(24 * 3600)) {
            Some(Ended::Done) => Ok(()),
            Some(e) => Err(e.error(&name).unwrap_or_else(|| fail(e.message()))),
            None => Err(fail("the upload did not finish".into())),
        }
    }
}

impl Write for Upload {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.buf.extend_from_slice(buf);
        if self.buf.len() >= HANDOFF_BYTES {
            self.hand_off()?;
        }
        Ok(buf.len())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

impl Drop for Upload {
    fn drop(&mut self) {
        if let Some(tx) = self.tx.take() {
            drop(tx);
            let _ = self.state.wait(ABORT_WAIT);
        }
    }
}
