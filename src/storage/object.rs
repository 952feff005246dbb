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
//!   memory. The summary section comes by ranged reads ([`Ranged`]).
//! - Writes are multipart uploads of [`PART_BYTES`] parts, at most [`PARTS_IN_FLIGHT`]
//!   at once; nothing is visible until the upload completes, and an upload that is
//!   dropped unfinished (a failed run) or stopped ([`AbortHandle`], on SIGTERM) is
//!   aborted, its parts deleted.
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
use object_store::{ObjectStore, ObjectStoreExt, PutPayload, RetryConfig, WriteMultipart};

use super::StoreFailure;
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
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord)]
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
        use object_store::Error as E;
        match e {
            E::NotFound { .. } => Error::Open {
                file: self.to_string(),
                source: std::io::Error::new(std::io::ErrorKind::NotFound, "no such object"),
            },
            E::PermissionDenied { .. }
            | E::Unauthenticated { .. }
            | E::UnknownConfigurationKey { .. }
            | E::InvalidPath { .. }
            | E::NotSupported { .. }
            | E::NotImplemented { .. } => {
                Error::Usage(format!("{self}: the store refused: {}", one_line(e)))
            }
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
        let refused = |e: object_store::Error| {
            Error::Usage(format!("{self}: cannot set up the store: {}", one_line(e)))
        };
        let store: Arc<dyn ObjectStore> = match self.scheme.as_str() {
            "s3" => Arc::new(
                object_store::aws::AmazonS3Builder::from_env()
                    .with_bucket_name(&self.bucket)
                    .with_retry(retry)
                    .build()
                    .map_err(refused)?,
            ),
            "gs" => Arc::new(
                object_store::gcp::GoogleCloudStorageBuilder::from_env()
                    .with_bucket_name(&self.bucket)
                    .with_retry(retry)
                    .build()
                    .map_err(refused)?,
            ),
            "az" => Arc::new(
                object_store::azure::MicrosoftAzureBuilder::from_env()
                    .with_container_name(&self.bucket)
                    .with_retry(retry)
                    .build()
                    .map_err(refused)?,
            ),
            other => {
                return Err(Error::Usage(format!(
                    "{self}: expected s3://, gs:// or az://, found {other}://"
                )));
            }
        };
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
        let size = self.size()?;
        let mut ranged = Ranged::new(self, size)?;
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
        let store = self.store()?;
        let path = self.path();
        let bytes = runtime()
            .block_on(async move { store.get(&path).await?.bytes().await })
            .map_err(|e| self.fail(e))?;
        String::from_utf8(bytes.to_vec()).map_err(|_| Error::Invalid {
            file: self.to_string(),
            what: "expected UTF-8 text, found other bytes".into(),
        })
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
        let store = self.store()?;
        let prefix = self.path();
        let found: Vec<_> =
            runtime().block_on(async move { store.list(Some(&prefix)).collect::<Vec<_>>().await });
        let mut out = Vec::with_capacity(found.len());
        for meta in found {
            let meta = meta.map_err(|e| self.fail(e))?;
            out.push(Self {
                key: meta.location.to_string(),
                ..self.clone()
            });
        }
        Ok(out)
    }

    /// The `harl` metadata of a finished labelled object, by ranged reads.
    pub fn harl_metadata(&self) -> Option<BTreeMap<String, String>> {
        let size = self.size().ok()?;
        let mut ranged = Ranged::new(self, size).ok()?;
        super::harl_metadata_of(&mut ranged)
    }

    /// Starts a multipart upload to this key.
    pub fn create(&self) -> Result<Upload, Error> {
        let store = self.store()?;
        let path = self.path();
        let upload = runtime()
            .block_on(async move { store.put_multipart(&path).await })
            .map_err(|e| write_fail(self, e))?;
        let state = Arc::new(UploadState::default());
        let (tx, rx) = tokio::sync::mpsc::channel(PARTS_IN_FLIGHT);
        let writer = WriteMultipart::new_with_chunk_size(upload, PART_BYTES);
        runtime().spawn(drive(writer, rx, state.clone()));
        Ok(Upload {
            tx: Some(tx),
            buf: Vec::with_capacity(HANDOFF_BYTES),
            state,
            name: self.to_string(),
        })
    }
}

fn write_fail(url: &ObjectUrl, e: object_store::Error) -> Error {
    match url.fail(e) {
        Error::Open { source, .. } => Error::Write {
            file: url.to_string(),
            message: source.to_string(),
        },
        other => other,
    }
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
                    return Err(std::io::Error::other(StoreFailure(message)));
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

/// Ranged reads of an object as `Read + Seek` (each read one request): the footer, the
/// summary section, a metadata record.
pub struct Ranged {
    store: Arc<dyn ObjectStore>,
    path: Key,
    size: u64,
    pos: u64,
}

impl Ranged {
    fn new(url: &ObjectUrl, size: u64) -> Result<Self, Error> {
        Ok(Self {
            store: url.store()?,
            path: url.path(),
            size,
            pos: 0,
        })
    }
}

impl Read for Ranged {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        if self.pos >= self.size || buf.is_empty() {
            return Ok(0);
        }
        let end = self.size.min(self.pos + buf.len() as u64);
        let store = self.store.clone();
        let path = self.path.clone();
        let range = self.pos..end;
        let bytes = runtime()
            .block_on(async move { store.get_range(&path, range).await })
            .map_err(|e| std::io::Error::other(StoreFailure(one_line(e))))?;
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

/// What an upload's task came to: `None` while it runs.
#[derive(Default)]
struct UploadState {
    outcome: Mutex<Option<Result<(), String>>>,
    done: Condvar,
    stop: tokio::sync::Notify,
}

impl UploadState {
    fn set(&self, outcome: Result<(), String>) {
        if let Ok(mut o) = self.outcome.lock() {
            *o = Some(outcome);
        }
        self.done.notify_all();
    }

    fn wait(&self, limit: Duration) -> Option<Result<(), String>> {
        let guard = self.outcome.lock().ok()?;
        let (guard, _) = self
            .done
            .wait_timeout_while(guard, limit, |o| o.is_none())
            .ok()?;
        guard.clone()
    }
}

const ABORTED: &str = "the upload was aborted";

async fn drive(
    mut writer: WriteMultipart,
    mut rx: tokio::sync::mpsc::Receiver<Msg>,
    state: Arc<UploadState>,
) {
    let outcome = loop {
        tokio::select! {
            _ = state.stop.notified() => {
                let _ = writer.abort().await;
                break Err(ABORTED.to_string());
            }
            msg = rx.recv() => match msg {
                Some(Msg::Data(bytes)) => {
                    if let Err(e) = writer.wait_for_capacity(PARTS_IN_FLIGHT).await {
                        let _ = writer.abort().await;
                        break Err(one_line(e));
                    }
                    writer.put(bytes);
                }
                Some(Msg::Finish) => break writer.finish().await.map(|_| ()).map_err(one_line),
                None => {
                    let _ = writer.abort().await;
                    break Err(ABORTED.to_string());
                }
            }
        }
    };
    state.set(outcome);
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

    /// Why the upload failed, when the store failed it (not an abort).
    pub fn store_failure(&self) -> Option<String> {
        match self.0.outcome.lock().ok()?.as_ref()? {
            Err(m) if m != ABORTED => Some(m.clone()),
            _ => None,
        }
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
                .and_then(Result::err)
                .unwrap_or_else(|| "the upload stopped".into());
            Err(std::io::Error::other(StoreFailure(why)))
        }
    }

    /// Sends what is left and completes the upload: the object appears whole.
    pub fn finish(mut self) -> Result<(), Error> {
        let name = self.name.clone();
        let fail = |message: String| Error::Unavailable {
            file: name.clone(),
            message,
        };
        self.hand_off().map_err(|e| fail(one_line(e)))?;
        let tx = self
            .tx
            .take()
            .ok_or_else(|| fail("already finished".into()))?;
        if tx.blocking_send(Msg::Finish).is_err() {
            drop(tx);
        }
        match self.state.wait(Duration::from_secs(24 * 3600)) {
            Some(Ok(())) => Ok(()),
            Some(Err(m)) => Err(fail(m)),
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
