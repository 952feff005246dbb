//! `harl serve`: labelling over HTTP. `POST /v1/label` takes an MCAP log as the request
//! body and streams the labelled log back while the upload is still arriving: the body
//! feeds the pipeline through a small bounded channel and the pipeline's output leaves
//! through another, so a slow client (either way) holds the pipeline back instead of
//! filling memory. The answer is held until its first [`HOLD_BYTES`] are ready or the
//! run has ended, so a log found bad early gets 422 with the one-line reason (the exit-3
//! message of `harl label`); a failure after streaming began cuts the answer before the
//! MCAP footer (no reader takes it for a whole log).
//!
//! Also `GET /healthz`, `/readyz`, `/metrics` (Prometheus text), `/v1/config`. At most
//! `max_concurrent` labelling requests run and at most `queue` more wait for a slot;
//! past both, 503 with `Retry-After` at once (a client sending `Expect: 100-continue`
//! gets it before uploading anything).
//! SIGTERM or SIGINT stops accepting, lets in-flight requests finish within the drain
//! deadline, then exits.

use std::io::{Read, Write};
use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::atomic::{AtomicBool, AtomicU8, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};
use std::time::{Duration, Instant};

use axum::body::{Body, Bytes};
use axum::extract::{Query, State};
use axum::http::{StatusCode, header};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use http_body_util::BodyExt as _;
use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::Histogram;
use prometheus_client::registry::Registry;
use tokio::sync::{Semaphore, mpsc, oneshot};

use crate::config::Config;
use crate::error::{Error, ErrorKind};
use crate::pipeline::{self, LabelOptions, Quiet, Report};
use crate::segment::Source;

/// Output bytes gathered before the answer's status is sent.
pub const HOLD_BYTES: usize = 1 << 20;
/// Output is handed to the socket in pieces of about this size.
const PIECE: usize = 64 << 10;
/// Pieces of body (in) and of answer (out) in flight per request.
const QUEUE: usize = 8;

/// What `harl serve` runs with.
pub struct ServeOptions {
    /// Address to listen on.
    pub listen: SocketAddr,
    /// The configuration every request is labelled with.
    pub config: Config,
    /// Where maps come from (a model is loaded once and shared).
    pub source: Source,
    /// Labelling requests at once.
    pub max_concurrent: usize,
    /// Requests that may wait for a free slot (0: none); more get 503.
    pub queue: usize,
    /// Largest request body.
    pub max_body_bytes: u64,
    /// A request whose body sends nothing for this long is dropped (408).
    pub idle_timeout: Duration,
    /// After SIGTERM, in-flight requests get this long before the process exits.
    pub drain_timeout: Duration,
    /// Called once the socket is bound, with its address (port 0 picks one).
    pub on_ready: Box<dyn FnOnce(SocketAddr) + Send>,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct StatusLabel {
    status: String,
}

#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct KindLabel {
    kind: String,
}

struct Metrics {
    registry: Registry,
    frames: Counter,
    labelled: Counter,
    unsafe_frames: Counter,
    bytes_in: Counter,
    bytes_out: Counter,
    requests: Family<StatusLabel, Counter>,
    errors: Family<KindLabel, Counter>,
    duration: Histogram,
    in_flight: Gauge,
}

impl Metrics {
    fn new() -> Self {
        let mut registry = Registry::with_prefix("harl");
        let frames = Counter::default();
        let labelled = Counter::default();
        let unsafe_frames = Counter::default();
        let bytes_in = Counter::default();
        let bytes_out = Counter::default();
        let requests = Family::<StatusLabel, Counter>::default();
        let errors = Family::<KindLabel, Counter>::default();
        let duration = Histogram::new([
            0.01, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0, 300.0, 1800.0,
        ]);
        let in_flight = Gauge::default();
        registry.register(
            "frames",
            "Camera frames seen in labelled logs",
            frames.clone(),
        );
        registry.register(
            "frames_labelled",
            "Camera frames labelled",
            labelled.clone(),
        );
        registry.register(
            "unsafe_frames",
            "Labelled frames with c_t = 1",
            unsafe_frames.clone(),
        );
        registry.register(
            "bytes_received",
            "Request body bytes received",
            bytes_in.clone(),
        );
        registry.register("bytes_sent", "Labelled log bytes sent", bytes_out.clone());
        registry.register(
            "requests",
            "Labelling requests by HTTP status",
            requests.clone(),
        );
        registry.register(
            "errors",
            "Failed labelling requests by kind",
            errors.clone(),
        );
        registry.register(
            "request_duration_seconds",
            "Labelling request duration, from arrival to the answer's last byte",
            duration.clone(),
        );
        registry.register(
            "in_flight_requests",
            "Labelling requests running",
            in_flight.clone(),
        );
        Self {
            registry,
            frames,
            labelled,
            unsafe_frames,
            bytes_in,
            bytes_out,
            requests,
            errors,
            duration,
            in_flight,
        }
    }

    fn status(&self, status: StatusCode) {
        self.requests
            .get_or_create(&StatusLabel {
                status: status.as_u16().to_string(),
            })
            .inc();
    }

    fn error(&self, kind: &str) {
        self.errors
            .get_or_create(&KindLabel {
                kind: kind.to_string(),
            })
            .inc();
    }

    fn done(&self, report: &Report) {
        self.frames.inc_by(report.frames);
        self.labelled.inc_by(report.labelled);
        self.unsafe_frames.inc_by(report.unsafe_frames);
    }
}

struct AppState {
    config: Config,
    config_toml: String,
    source: Source,
    permits: Arc<Semaphore>,
    max_concurrent: usize,
    queue: usize,
    waiting: std::sync::atomic::AtomicUsize,
    max_body_bytes: u64,
    idle_timeout: Duration,
    draining: AtomicBool,
    metrics: Metrics,
    requests: AtomicU64,
}

#[derive(serde::Deserialize, Default)]
#[serde(default)]
struct LabelQuery {
    sidecar: bool,
    prefer_model: bool,
    /// Also write `/harl/annotations` (as `harl label --annotate`).
    annotate: bool,
    /// The input's name for the metadata record (default `upload.mcap`).
    name: Option<String>,
}

/// Why the body stopped early, as the pump saw it.
const BODY_OK: u8 = 0;
const BODY_TOO_LARGE: u8 = 1;
const BODY_IDLE: u8 = 2;
const BODY_BROKEN: u8 = 3;

/// The request body as a blocking `Read` for the pipeline.
struct BodyReader {
    rx: mpsc::Receiver<Bytes>,
    current: Bytes,
}

impl Read for BodyReader {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        while self.current.is_empty() {
            match self.rx.blocking_recv() {
                Some(b) => self.current = b,
                None => return Ok(0),
            }
        }
        let n = buf.len().min(self.current.len());
        buf[..n].copy_from_slice(&self.current[..n]);
        self.current = self.current.slice(n..);
        Ok(n)
    }
}

/// The labelled log as a blocking `Write` into the answer.
struct AnswerWriter {
    tx: mpsc::Sender<Vec<u8>>,
    buf: Vec<u8>,
}

impl AnswerWriter {
    fn send(&mut self) -> std::io::Result<()> {
        if self.buf.is_empty() {
            return Ok(());
        }
        let piece = std::mem::replace(&mut self.buf, Vec::with_capacity(PIECE));
        self.tx.blocking_send(piece).map_err(|_| {
            std::io::Error::new(std::io::ErrorKind::BrokenPipe, "the client went away")
        })
    }
}

impl Write for AnswerWriter {
    fn write(&mut self, data: &[u8]) -> std::io::Result<usize> {
        self.buf.extend_from_slice(data);
        if self.buf.len() >= PIECE {
            self.send()?;
        }
        Ok(data.len())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.send()
    }
}

impl Drop for AnswerWriter {
    fn drop(&mut self) {
        let _ = self.send();
    }
}

/// Called once a streamed answer has ended, with the run's error if it failed.
type Finish = Box<dyn FnOnce(Option<&Error>) + Send>;

/// The answer's body after its status: the held pieces, the rest as it comes, then the
/// run's outcome (an error cuts the body).
struct AnswerStream {
    held: std::collections::VecDeque<Vec<u8>>,
    rx: mpsc::Receiver<Vec<u8>>,
    done: Option<oneshot::Receiver<Result<Report, Error>>>,
    finish: Option<Finish>,
    state: Arc<AppState>,
}

impl futures_core::Stream for AnswerStream {
    type Item = Result<Bytes, std::io::Error>;

    fn poll_next(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<Self::Item>> {
        if let Some(piece) = self.held.pop_front() {
            self.state.metrics.bytes_out.inc_by(piece.len() as u64);
            return Poll::Ready(Some(Ok(Bytes::from(piece))));
        }
        match self.rx.poll_recv(cx) {
            Poll::Ready(Some(piece)) => {
                self.state.metrics.bytes_out.inc_by(piece.len() as u64);
                return Poll::Ready(Some(Ok(Bytes::from(piece))));
            }
            Poll::Ready(None) => {}
            Poll::Pending => return Poll::Pending,
        }
        let Some(done) = self.done.as_mut() else {
            return Poll::Ready(None);
        };
        let outcome = match Pin::new(done).poll(cx) {
            Poll::Pending => return Poll::Pending,
            Poll::Ready(r) => r.unwrap_or_else(|_| {
                Err(Error::Usage(
                    "internal error: the labelling thread died".into(),
                ))
            }),
        };
        self.done = None;
        let finish = self.finish.take();
        match outcome {
            Ok(report) => {
                self.state.metrics.done(&report);
                if let Some(f) = finish {
                    f(None);
                }
                Poll::Ready(None)
            }
            Err(e) => {
                tracing::warn!("labelling failed after the answer began: {e}");
                let line = e.to_string();
                if let Some(f) = finish {
                    f(Some(&e));
                }
                Poll::Ready(Some(Err(std::io::Error::other(line))))
            }
        }
    }
}

use std::future::Future as _;

/// The status, error kind and line for a body that stopped early, if it did.
fn body_problem(
    state: u8,
    name: &str,
    limit: u64,
    idle: Duration,
) -> Option<(StatusCode, &'static str, String)> {
    match state {
        BODY_TOO_LARGE => Some((
            StatusCode::PAYLOAD_TOO_LARGE,
            "too_large",
            format!("{name}: request body over {limit} bytes"),
        )),
        BODY_IDLE => Some((
            StatusCode::REQUEST_TIMEOUT,
            "idle",
            format!(
                "{name}: request body idle for over {} s",
                idle.as_secs_f64()
            ),
        )),
        BODY_BROKEN => Some((
            StatusCode::BAD_REQUEST,
            "body",
            format!("{name}: the request body broke off"),
        )),
        _ => None,
    }
}

fn kind_name(e: &Error) -> &'static str {
    match e.kind() {
        ErrorKind::BadInput => "bad_input",
        ErrorKind::Usage => "usage",
        ErrorKind::Output => "output",
        ErrorKind::Transient => "transient",
    }
}

fn text(status: StatusCode, body: String) -> Response {
    (
        status,
        [(header::CONTENT_TYPE, "text/plain; charset=utf-8")],
        body,
    )
        .into_response()
}

/// A body left unread makes the connection close under a client still sending, which
/// then loses the answer; so a refused or failed request's body is read and dropped,
/// up to [`DISCARD_BYTES`] and [`DISCARD_TIME`], while the answer goes out.
const DISCARD_BYTES: u64 = 64 << 20;
const DISCARD_TIME: Duration = Duration::from_secs(10);

async fn discard(mut body: Body) {
    let deadline = tokio::time::Instant::now() + DISCARD_TIME;
    let mut left = DISCARD_BYTES;
    while let Ok(Some(Ok(frame))) = tokio::time::timeout_at(deadline, body.frame()).await {
        let n = frame.data_ref().map_or(0, |d| d.len() as u64);
        if n > left {
            break;
        }
        left -= n;
    }
}

async fn label(
    State(s): State<Arc<AppState>>,
    Query(q): Query<LabelQuery>,
    headers: axum::http::HeaderMap,
    body: Body,
) -> Response {
    let started = Instant::now();
    // A free slot, or a place among the `queue` requests that wait for one (bounded:
    // past both, 503 at once). A waiting client that sent `Expect: 100-continue` has
    // uploaded nothing yet: its body is first read once it runs.
    let permit = match s.permits.clone().try_acquire_owned() {
        Ok(p) => Some(p),
        Err(_) if s.waiting.fetch_add(1, Ordering::AcqRel) < s.queue => {
            let p = s.permits.clone().acquire_owned().await.ok();
            s.waiting.fetch_sub(1, Ordering::AcqRel);
            p
        }
        Err(_) => {
            s.waiting.fetch_sub(1, Ordering::AcqRel);
            None
        }
    };
    let Some(permit) = permit else {
        // A client waiting for `100 Continue` has sent nothing: reading the body would
        // ask it to upload, only to drop the upload.
        let waits = headers
            .get(header::EXPECT)
            .is_some_and(|v| v.as_bytes().eq_ignore_ascii_case(b"100-continue"));
        if !waits {
            tokio::spawn(discard(body));
        }
        s.metrics.status(StatusCode::SERVICE_UNAVAILABLE);
        return (
            StatusCode::SERVICE_UNAVAILABLE,
            [
                (header::RETRY_AFTER, "1"),
                (header::CONTENT_TYPE, "text/plain; charset=utf-8"),
            ],
            format!(
                "busy: {} labelling requests in flight and {} waiting; retry later\n",
                s.max_concurrent, s.queue
            ),
        )
            .into_response();
    };
    s.metrics.in_flight.inc();
    let n = s.requests.fetch_add(1, Ordering::Relaxed);
    let name = q.name.clone().unwrap_or_else(|| "upload.mcap".to_string());

    // The body, piece by piece, into a bounded channel: when the pipeline reads slower
    // than the client sends, the pump waits and the socket's window closes.
    let (in_tx, in_rx) = mpsc::channel::<Bytes>(QUEUE);
    let body_state = Arc::new(AtomicU8::new(BODY_OK));
    let pump_state = body_state.clone();
    let (limit, idle) = (s.max_body_bytes, s.idle_timeout);
    let pump_metrics = s.clone();
    tokio::spawn(async move {
        let mut body = body;
        let mut total = 0u64;
        loop {
            let frame = match tokio::time::timeout(idle, body.frame()).await {
                Err(_) => {
                    pump_state.store(BODY_IDLE, Ordering::Release);
                    break;
                }
                Ok(None) => break,
                Ok(Some(Err(_))) => {
                    pump_state.store(BODY_BROKEN, Ordering::Release);
                    break;
                }
                Ok(Some(Ok(frame))) => frame,
            };
            let Ok(data) = frame.into_data() else {
                continue;
            };
            total += data.len() as u64;
            pump_metrics.metrics.bytes_in.inc_by(data.len() as u64);
            if total > limit {
                pump_state.store(BODY_TOO_LARGE, Ordering::Release);
                break;
            }
            if in_tx.send(data).await.is_err() {
                // The run ended early (a bad log): the rest is read and dropped so
                // that the client gets to read the answer.
                discard(body).await;
                break;
            }
        }
    });

    // The pipeline on threads of its own; its output into another bounded channel.
    let (out_tx, mut out_rx) = mpsc::channel::<Vec<u8>>(QUEUE);
    let (done_tx, done_rx) = oneshot::channel::<Result<Report, Error>>();
    let mut source = s.source.clone();
    if let Source::Model(m) = &mut source {
        m.prefer = q.prefer_model;
        m.workers = 1;
    }
    let config = s.config.clone();
    let write_options = crate::mcap_io::write_options(&config.output).disable_seeking(true);
    let options = LabelOptions {
        sidecar: q.sidecar,
        annotate: q.annotate,
        ..LabelOptions::plain(config, source, name.clone(), write_options)
    };
    let thread_state = s.clone();
    let spawned = std::thread::Builder::new()
        .name(format!("harl-request-{n}"))
        .spawn(move || {
            let reader = BodyReader {
                rx: in_rx,
                current: Bytes::new(),
            };
            let writer = mcap::write::NoSeek::new(AnswerWriter {
                tx: out_tx,
                buf: Vec::with_capacity(PIECE),
            });
            let result = pipeline::label(reader, writer, options, Arc::new(Quiet)).and_then(
                |(report, w)| {
                    let mut w = w.into_inner();
                    w.flush().map_err(|e| Error::Write {
                        file: "<answer>".into(),
                        message: e.to_string(),
                    })?;
                    Ok(report)
                },
            );
            drop(permit);
            thread_state.metrics.in_flight.dec();
            let _ = done_tx.send(result);
        });
    if spawned.is_err() {
        s.metrics.in_flight.dec();
        s.metrics.status(StatusCode::INTERNAL_SERVER_ERROR);
        return text(
            StatusCode::INTERNAL_SERVER_ERROR,
            "cannot start a labelling thread\n".into(),
        );
    }

    // Hold the answer until its first HOLD_BYTES are ready, or the run has ended.
    let mut held = std::collections::VecDeque::new();
    let mut held_bytes = 0usize;
    let mut ended = false;
    while held_bytes < HOLD_BYTES {
        match out_rx.recv().await {
            Some(piece) => {
                held_bytes += piece.len();
                held.push_back(piece);
            }
            None => {
                ended = true;
                break;
            }
        }
    }
    let body_problem = move |state: u8| body_problem(state, &name, limit, idle);
    if ended {
        let outcome = done_rx.await.unwrap_or_else(|_| {
            Err(Error::Usage(
                "internal error: the labelling thread died".into(),
            ))
        });
        s.metrics.duration.observe(started.elapsed().as_secs_f64());
        return match outcome {
            Ok(report) => {
                s.metrics.done(&report);
                s.metrics.status(StatusCode::OK);
                let bytes: Vec<u8> = held.into_iter().flatten().collect();
                s.metrics.bytes_out.inc_by(bytes.len() as u64);
                Response::builder()
                    .status(StatusCode::OK)
                    .header(header::CONTENT_TYPE, "application/x-mcap")
                    .header("x-harl-frames", report.frames)
                    .header("x-harl-labelled", report.labelled)
                    .header("x-harl-unsafe", report.unsafe_frames)
                    .body(Body::from(bytes))
                    .unwrap_or_else(|_| StatusCode::INTERNAL_SERVER_ERROR.into_response())
            }
            Err(e) => {
                let (status, kind, line) = match body_problem(body_state.load(Ordering::Acquire)) {
                    Some(p) => p,
                    None => {
                        let status = match e.kind() {
                            ErrorKind::BadInput => StatusCode::UNPROCESSABLE_ENTITY,
                            ErrorKind::Transient => StatusCode::SERVICE_UNAVAILABLE,
                            _ => StatusCode::INTERNAL_SERVER_ERROR,
                        };
                        (status, kind_name(&e), e.to_string())
                    }
                };
                s.metrics.error(kind);
                s.metrics.status(status);
                text(status, format!("{line}\n"))
            }
        };
    }
    s.metrics.status(StatusCode::OK);
    let finish_state = s.clone();
    let finish: Finish = Box::new(move |e| {
        finish_state
            .metrics
            .duration
            .observe(started.elapsed().as_secs_f64());
        if let Some(e) = e {
            let kind =
                body_problem(body_state.load(Ordering::Acquire)).map_or(kind_name(e), |p| p.1);
            finish_state.metrics.error(kind);
        }
    });
    let stream = AnswerStream {
        held,
        rx: out_rx,
        done: Some(done_rx),
        finish: Some(finish),
        state: s.clone(),
    };
    Response::builder()
        .status(StatusCode::OK)
        .header(header::CONTENT_TYPE, "application/x-mcap")
        .body(Body::from_stream(stream))
        .unwrap_or_else(|_| StatusCode::INTERNAL_SERVER_ERROR.into_response())
}

async fn healthz() -> &'static str {
    "ok\n"
}

async fn readyz(State(s): State<Arc<AppState>>) -> Response {
    if s.draining.load(Ordering::Acquire) {
        return text(StatusCode::SERVICE_UNAVAILABLE, "draining\n".into());
    }
    let what = match &s.source {
        Source::GroundTruth => "ready: ground-truth maps\n".to_string(),
        Source::Model(m) => format!("ready: model {} loaded\n", m.file),
    };
    text(StatusCode::OK, what)
}

async fn metrics(State(s): State<Arc<AppState>>) -> Response {
    let mut out = String::new();
    if prometheus_client::encoding::text::encode(&mut out, &s.metrics.registry).is_err() {
        return StatusCode::INTERNAL_SERVER_ERROR.into_response();
    }
    (
        [(
            header::CONTENT_TYPE,
            "application/openmetrics-text; version=1.0.0; charset=utf-8",
        )],
        out,
    )
        .into_response()
}

async fn config_toml(State(s): State<Arc<AppState>>) -> Response {
    (
        [(header::CONTENT_TYPE, "application/toml")],
        s.config_toml.clone(),
    )
        .into_response()
}

/// Waits for SIGTERM or SIGINT.
async fn shutdown_signal() {
    #[cfg(unix)]
    match crate::signal::Signals::new() {
        Ok(mut signals) => {
            signals.next().await;
        }
        Err(_) => std::future::pending::<()>().await,
    }
    #[cfg(not(unix))]
    std::future::pending::<()>().await;
}

/// Runs the server until SIGTERM / SIGINT and the drain.
pub fn run(options: ServeOptions) -> Result<(), Error> {
    let ServeOptions {
        listen,
        config,
        source,
        max_concurrent,
        queue,
        max_body_bytes,
        idle_timeout,
        drain_timeout,
        on_ready,
    } = options;
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .thread_name("harl-http")
        .enable_io()
        .enable_time()
        .build()
        .map_err(|e| Error::Usage(format!("cannot start the runtime: {e}")))?;
    let state = Arc::new(AppState {
        config_toml: config.to_toml(),
        config,
        source,
        permits: Arc::new(Semaphore::new(max_concurrent)),
        max_concurrent,
        queue,
        waiting: std::sync::atomic::AtomicUsize::new(0),
        max_body_bytes,
        idle_timeout,
        draining: AtomicBool::new(false),
        metrics: Metrics::new(),
        requests: AtomicU64::new(0),
    });
    runtime.block_on(async move {
        let listener = tokio::net::TcpListener::bind(listen)
            .await
            .map_err(|e| Error::Usage(format!("cannot listen on {listen}: {e}")))?;
        let bound = listener
            .local_addr()
            .map_err(|e| Error::Usage(format!("cannot listen on {listen}: {e}")))?;
        let app = axum::Router::new()
            .route("/v1/label", post(label))
            .route("/healthz", get(healthz))
            .route("/readyz", get(readyz))
            .route("/metrics", get(metrics))
            .route("/v1/config", get(config_toml))
            .with_state(state.clone());
        on_ready(bound);
        let drain_state = state.clone();
        let stopping = Arc::new(Mutex::new(None::<Instant>));
        let stop = stopping.clone();
        let shutdown = async move {
            shutdown_signal().await;
            drain_state.draining.store(true, Ordering::Release);
            if let Ok(mut s) = stop.lock() {
                *s = Some(Instant::now());
            }
            eprintln!(
                "harl serve: stopping: {} requests in flight get {} s to finish",
                drain_state.metrics.in_flight.get(),
                drain_timeout.as_secs_f64()
            );
            let deadline_state = drain_state.clone();
            tokio::spawn(async move {
                tokio::time::sleep(drain_timeout).await;
                eprintln!(
                    "harl serve: drain deadline passed with {} requests in flight; exiting",
                    deadline_state.metrics.in_flight.get()
                );
                std::process::exit(75);
            });
        };
        axum::serve(listener, app)
            .with_graceful_shutdown(shutdown)
            .await
            .map_err(|e| Error::Usage(format!("the server failed: {e}")))?;
        // Connections are closed; labelling threads whose client left may still run.
        while state.metrics.in_flight.get() > 0 {
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        eprintln!("harl serve: drained, exiting");
        Ok(())
    })
}
