//! The labelling pipeline: stages joined by bounded channels on a tokio runtime.
//!
//! ```text
//! read ──records──────────────────────────────────────────────▶ write
//!   └──channels, messages──▶ decode ─▶ align ─▶ segment ─▶ risk ──labels──┘
//! ```
//!
//! Every stage runs on the runtime's blocking pool (CPU work never runs on an async
//! worker) and hands batches to the next through a bounded channel, so a slow stage
//! holds the reader back instead of filling memory. Frames stay in log-time order from
//! the aligner on, as the risk tracker needs. The pipeline takes a byte stream in and a
//! byte sink out; files, temp files and renames live in [`crate::files`].

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::io::{Read, Seek, Write};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};

use prost::Message as _;
use tokio::sync::mpsc::{Receiver, Sender, channel};

use crate::align::{AlignedFrame, Aligner, Event};
use crate::config::Config;
use crate::decode::{ChannelDecoder, DecodeError, Role, Schema};
use crate::error::Error;
use crate::map::ClassMap;
use crate::mcap_io::summary::Summary;
use crate::mcap_io::writer::{ChannelSpec, OutputChannel};
use crate::mcap_io::{ChunkCopy, Item, LogWriter, RecordReader};
use crate::proto::harl::v1::RewardLabel;
use crate::risk::RiskTracker;
use crate::segment::{ModelSource, NoMap, Source};
use crate::{distance, reward};

mod merge;

/// Items per batch handed between stages.
const BATCH: usize = 128;
/// Batches a channel holds before its sender waits.
const DEPTH: usize = 4;

/// Told about progress as frames are labelled.
pub trait Progress: Send + Sync {
    /// `frames` frames done so far, the latest at `log_time` ns.
    fn advance(&self, frames: u64, log_time: u64);
}

/// A progress sink that ignores everything.
#[derive(Debug, Default)]
pub struct Quiet;

impl Progress for Quiet {
    fn advance(&self, _: u64, _: u64) {}
}

/// Everything a labelling run needs besides its input and output.
pub struct LabelOptions {
    /// The configuration (validated).
    pub config: Config,
    /// Write only harl's channels.
    pub sidecar: bool,
    /// Label what is readable of a truncated or corrupt log instead of failing.
    pub recover: bool,
    /// The input's name, for messages and the metadata record.
    pub input_name: String,
    /// The input's summary section, when it could be read up front.
    pub summary: Option<Summary>,
    /// Where semantic maps come from.
    pub source: Source,
    /// Also write the map of every labelled frame on `topics.semantic_out`.
    pub write_semantic: bool,
    /// Also write `foxglove.ImageAnnotations` of every labelled frame on
    /// `topics.annotations_out` ([`crate::annotate`]).
    pub annotate: bool,
    /// Extra key-value pairs for the `harl` metadata record (for example a model's sha256).
    pub metadata: BTreeMap<String, String>,
    /// mcap write options (compression, chunk size, seeking).
    pub write_options: mcap::WriteOptions,
    /// Succeed even when no frame could be labelled (otherwise that is bad input).
    pub allow_empty: bool,
}

impl LabelOptions {
    /// A plain run of `config` on the input named `input_name`: the whole log copied
    /// with harl's label channel, nothing else written, no recovery, an empty result an
    /// error (what `harl batch`, `harl watch` and `harl serve` start from).
    pub fn plain(
        config: Config,
        source: Source,
        input_name: String,
        write_options: mcap::WriteOptions,
    ) -> Self {
        Self {
            config,
            sidecar: false,
            recover: false,
            input_name,
            summary: None,
            source,
            write_semantic: false,
            annotate: false,
            metadata: BTreeMap::new(),
            write_options,
            allow_empty: false,
        }
    }
}

/// What a run did.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Report {
    /// Camera frames seen.
    pub frames: u64,
    /// Frames labelled.
    pub labelled: u64,
    /// Labelled frames with c_t = 1.
    pub unsafe_frames: u64,
    /// Frames not labelled, by reason.
    pub skipped: BTreeMap<String, u64>,
    /// Input messages copied to the output.
    pub copied_messages: u64,
    /// Messages skipped as undecodable (only with `recover`).
    pub undecodable: u64,
    /// Where reading stopped early (only with `recover`).
    pub stopped_early: Option<String>,
    /// Smallest, largest and summed reward.
    pub reward_min: f64,
    /// Largest reward.
    pub reward_max: f64,
    /// Sum of rewards.
    pub reward_sum: f64,
}

impl Report {
    fn skip(&mut self, reason: &str) {
        *self.skipped.entry(reason.to_string()).or_insert(0) += 1;
    }
}

enum ToDecode {
    Channel {
        id: u16,
        role: Role,
        topic: String,
        encoding: String,
        schema: Option<Schema>,
    },
    Message {
        channel: u16,
        log_time: u64,
        data: Arc<[u8]>,
    },
}

enum ToWrite {
    /// A record of the input, with the latest camera log time inside it.
    Copy { item: Item, camera: Option<u64> },
    /// One of harl's messages for the frame being done.
    Own {
        channel: OutputChannel,
        log_time: u64,
        bytes: Vec<u8>,
    },
    /// The frame at this log time is done, labelled or not.
    FrameDone(u64),
    /// The run's figures for the metadata record; nothing is written for frames after it.
    Metadata(BTreeMap<String, String>),
}

struct Segmented {
    frame: AlignedFrame,
    map: Result<ClassMap, NoMap>,
}

/// A batching sender: collects items and sends full batches, waiting when the channel
/// is full. `false` from `push` or `flush` means the receiver is gone.
struct Batcher<T> {
    tx: Sender<Vec<T>>,
    buf: Vec<T>,
}

impl<T> Batcher<T> {
    fn new(tx: Sender<Vec<T>>) -> Self {
        Self {
            tx,
            buf: Vec::with_capacity(BATCH),
        }
    }

    fn push(&mut self, item: T) -> bool {
        self.buf.push(item);
        self.buf.len() < BATCH || self.flush()
    }

    fn flush(&mut self) -> bool {
        if self.buf.is_empty() {
            return true;
        }
        let batch = std::mem::replace(&mut self.buf, Vec::with_capacity(BATCH));
        self.tx.blocking_send(batch).is_ok()
    }
}

/// What the reader saw.
#[derive(Default)]
struct ReadOutcome {
    roles: BTreeSet<Role>,
    copied: u64,
    stopped_early: Option<String>,
}

#[expect(clippy::too_many_arguments, reason = "one stage's wiring, called once")]
fn read_stage<R: Read>(
    input: R,
    config: &Config,
    file: &str,
    sidecar: bool,
    recover: bool,
    semantic_seen: &AtomicBool,
    mut to_write: Batcher<ToWrite>,
    mut to_decode: Batcher<ToDecode>,
) -> Result<ReadOutcome, Error> {
    // Raw chunks only for a full copy that copies chunks as stored.
    let mut reader = if !sidecar && config.output.copy_chunks {
        RecordReader::with_raw_chunks(input)
    } else {
        RecordReader::new(input)
    };
    let mut schemas: HashMap<u16, Schema> = HashMap::new();
    let mut roles: HashMap<u16, Role> = HashMap::new();
    let mut out = ReadOutcome::default();
    loop {
        let item = match reader.next_item() {
            Ok(Some(item)) => item,
            Ok(None) => break,
            Err(source) if recover => {
                let message =
                    format!("{file}: stopped reading: {source}; labelled what came before");
                tracing::warn!("{message}");
                out.stopped_early = Some(message);
                break;
            }
            Err(source) => {
                return Err(Error::Read {
                    file: file.to_string(),
                    source,
                });
            }
        };
        let sent = match &item {
            Item::Schema {
                id,
                name,
                encoding,
                data,
            } => {
                schemas.insert(
                    *id,
                    Schema {
                        name: name.clone(),
                        encoding: encoding.clone(),
                        data: data.clone(),
                    },
                );
                true
            }
            Item::Channel {
                id,
                schema_id,
                topic,
                message_encoding,
                ..
            } => match Role::of_topic(topic, config) {
                Some(role) if roles.get(id) != Some(&role) => {
                    roles.insert(*id, role);
                    if role == Role::Semantic {
                        semantic_seen.store(true, Ordering::Release);
                    }
                    out.roles.insert(role);
                    to_decode.push(ToDecode::Channel {
                        id: *id,
                        role,
                        topic: topic.clone(),
                        encoding: message_encoding.clone(),
                        schema: schemas.get(schema_id).cloned(),
                    })
                }
                _ => true,
            },
            Item::Message { header, data } => {
                out.copied += 1;
                if roles.contains_key(&header.channel_id) {
                    to_decode.push(ToDecode::Message {
                        channel: header.channel_id,
                        log_time: header.log_time,
                        data: data.clone(),
                    })
                } else {
                    true
                }
            }
            _ => true,
        };
        // A record inside a chunk reaches the writer with the chunk.
        let is_chunk = matches!(item, Item::Chunk(_));
        let copied = sidecar || reader.from_chunk() || {
            let is_camera = |channel: &u16| roles.get(channel) == Some(&Role::Camera);
            let camera = match &item {
                Item::Message { header, .. } if is_camera(&header.channel_id) => {
                    Some(header.log_time)
                }
                Item::Chunk(chunk) => chunk
                    .messages
                    .iter()
                    .filter(|(channel, ..)| is_camera(channel))
                    .map(|&(_, log_time, _)| log_time)
                    .max(),
                _ => None,
            };
            to_write.push(ToWrite::Copy { item, camera }) && (!is_chunk || to_write.flush())
        };
        if !sent || !copied {
            return Ok(out);
        }
    }
    to_decode.flush();
    to_write.flush();
    if sidecar {
        out.copied = 0;
    }
    Ok(out)
}

fn decode_stage(
    config: &Config,
    file: &str,
    recover: bool,
    mut rx: Receiver<Vec<ToDecode>>,
    mut to_align: Batcher<Event>,
) -> Result<u64, Error> {
    let mut decoders: HashMap<u16, ChannelDecoder> = HashMap::new();
    let mut undecodable = 0;
    let fail = |source: DecodeError| Error::Decode {
        file: file.to_string(),
        source,
    };
    while let Some(batch) = rx.blocking_recv() {
        for item in batch {
            match item {
                ToDecode::Channel {
                    id,
                    role,
                    topic,
                    encoding,
                    schema,
                } => {
                    let decoder =
                        ChannelDecoder::new(role, &topic, &encoding, schema.as_ref(), config)
                            .map_err(fail)?;
                    decoders.insert(id, decoder);
                }
                ToDecode::Message {
                    channel,
                    log_time,
                    data,
                } => {
                    let Some(decoder) = decoders.get(&channel) else {
                        continue;
                    };
                    match decoder.decode(log_time, &data) {
                        Ok(value) => {
                            let event = Event {
                                log_time,
                                role: decoder.role,
                                value,
                            };
                            if !to_align.push(event) {
                                return Ok(undecodable);
                            }
                        }
                        Err(e) if recover => {
                            tracing::warn!("{file}: skipping: {e}");
                            undecodable += 1;
                        }
                        Err(e) => return Err(fail(e)),
                    }
                }
            }
        }
    }
    to_align.flush();
    Ok(undecodable)
}

fn align_stage(
    config: &Config,
    mut rx: Receiver<Vec<Event>>,
    tx: Sender<Vec<AlignedFrame>>,
) -> u64 {
    let mut aligner = Aligner::new(config);
    let mut out = Vec::new();
    while let Some(batch) = rx.blocking_recv() {
        for event in batch {
            aligner.push(event, &mut out);
        }
        if !out.is_empty() && tx.blocking_send(std::mem::take(&mut out)).is_err() {
            return aligner.stats().late_frames;
        }
    }
    aligner.finish(&mut out);
    if !out.is_empty() {
        let _ = tx.blocking_send(out);
    }
    aligner.stats().late_frames
}

fn ground_truth_stage(mut rx: Receiver<Vec<AlignedFrame>>, tx: Sender<Vec<Segmented>>) {
    while let Some(batch) = rx.blocking_recv() {
        let out = batch
            .into_iter()
            .map(|mut frame| {
                let map = crate::segment::ground_truth::map(&mut frame);
                Segmented { frame, map }
            })
            .collect();
        if tx.blocking_send(out).is_err() {
            break;
        }
    }
}

/// Segments one frame on a worker: the log's map unless the model is preferred or the
/// log has no semantic channel.
fn model_frame(
    session: &mut dyn crate::segment::engine::Session,
    mut frame: AlignedFrame,
    model: &ModelSource,
    semantic_seen: &AtomicBool,
    config: &Config,
) -> Result<Segmented, Error> {
    if !model.prefer && semantic_seen.load(Ordering::Acquire) {
        let map = crate::segment::ground_truth::map(&mut frame);
        return Ok(Segmented { frame, map });
    }
    let t = frame.frame.log_time;
    match crate::segment::model::segment(session, &frame.frame.image, config) {
        Ok(map) => Ok(Segmented {
            frame,
            map: Ok(map),
        }),
        Err(crate::segment::model::FrameError::Image(found)) => Err(Error::Decode {
            file: String::new(),
            source: DecodeError {
                topic: config.topics.camera.clone(),
                at: format!(" message at log_time {t} ns"),
                expected: "a decodable camera image".into(),
                found,
            },
        }),
        Err(crate::segment::model::FrameError::Inference(message)) => {
            Err(Error::Model(crate::segment::engine::ModelError {
                file: model.file.clone(),
                message: format!("inference failed on the frame at log_time {t} ns: {message}"),
            }))
        }
    }
}

/// Runs the model on `workers` named threads, each with its own session, and hands the
/// frames on in their original order. Queues are bounded (two frames a worker), so a
/// slow model holds the reader back.
fn model_stage(
    model: &ModelSource,
    semantic_seen: &AtomicBool,
    config: &Config,
    mut rx: Receiver<Vec<AlignedFrame>>,
    tx: Sender<Vec<Segmented>>,
) -> Result<(), Error> {
    let workers = model.workers.max(1);
    let (job_tx, job_rx) = std::sync::mpsc::sync_channel::<(u64, AlignedFrame)>(2 * workers);
    // Shared by the workers only: when the last one stops, sending fails.
    let job_rx = Arc::new(Mutex::new(job_rx));
    let (done_tx, done_rx) =
        std::sync::mpsc::sync_channel::<(u64, Result<Segmented, Error>)>(2 * workers);
    std::thread::scope(|scope| -> Result<(), Error> {
        for i in 0..workers {
            let (job_rx, done_tx) = (Arc::clone(&job_rx), done_tx.clone());
            std::thread::Builder::new()
                .name(format!("harl-infer-{i}"))
                .spawn_scoped(scope, move || {
                    // Each worker opens its own session, all at once.
                    let mut session = match model.engine.session() {
                        Ok(s) => s,
                        Err(e) => {
                            let _ = done_tx.send((0, Err(e.into())));
                            return;
                        }
                    };
                    loop {
                        let job = match job_rx.lock() {
                            Ok(rx) => rx.recv(),
                            Err(_) => return,
                        };
                        let Ok((seq, frame)) = job else { return };
                        let result =
                            model_frame(session.as_mut(), frame, model, semantic_seen, config);
                        if done_tx.send((seq, result)).is_err() {
                            return;
                        }
                    }
                })
                .map_err(|e| Error::Usage(format!("cannot start an inference thread: {e}")))?;
        }
        drop(job_rx);
        drop(done_tx);
        let collector = std::thread::Builder::new()
            .name("harl-reorder".into())
            .spawn_scoped(scope, move || -> Result<(), Error> {
                let mut pending = BTreeMap::new();
                let mut next = 0u64;
                while let Ok((seq, result)) = done_rx.recv() {
                    pending.insert(seq, result?);
                    let mut out = Vec::new();
                    while let Some(s) = pending.remove(&next) {
                        out.push(s);
                        next += 1;
                    }
                    if !out.is_empty() && tx.blocking_send(out).is_err() {
                        break;
                    }
                }
                Ok(())
            })
            .map_err(|e| Error::Usage(format!("cannot start the reorder thread: {e}")))?;
        let mut seq = 0u64;
        'frames: while let Some(batch) = rx.blocking_recv() {
            for frame in batch {
                if job_tx.send((seq, frame)).is_err() {
                    break 'frames;
                }
                seq += 1;
            }
        }
        drop(job_tx);
        collector
            .join()
            .map_err(|_| Error::Usage("internal error: the reorder thread panicked".into()))?
    })
}

fn risk_stage(
    config: &Config,
    write_semantic: bool,
    annotate: bool,
    progress: &dyn Progress,
    mut rx: Receiver<Vec<Segmented>>,
    mut to_write: Batcher<ToWrite>,
) -> Report {
    let mut tracker = RiskTracker::new(config);
    let mut annotator = annotate.then(|| crate::annotate::Annotator::new(config));
    let mut report = Report {
        reward_min: f64::INFINITY,
        reward_max: f64::NEG_INFINITY,
        ..Report::default()
    };
    let unseen = config.distance.unseen_hazard_distance_m.metres();
    while let Some(batch) = rx.blocking_recv() {
        for Segmented { frame, map } in batch {
            report.frames += 1;
            let t = frame.frame.log_time;
            progress.advance(report.frames, t);
            // Every frame ends in a done marker, labelled or not (the writer's merge).
            'frame: {
                let map = match map {
                    Ok(map) => map,
                    Err(no) => {
                        report.skip(no.reason());
                        break 'frame;
                    }
                };
                // The tracker sees every frame with a map, labelled or not.
                tracker.set_focal_px(frame.focal_px);
                let risk = tracker.update_at(&map, t as f64 * 1e-9);
                if write_semantic {
                    let bytes = crate::proto::mono8_image(t, map.size as u32, map.data.to_vec())
                        .encode_to_vec();
                    if !to_write.push(ToWrite::Own {
                        channel: OutputChannel::Semantic,
                        log_time: t,
                        bytes,
                    }) {
                        return report;
                    }
                }
                let (Some(speed), Some(acceleration)) = (frame.speed, frame.acceleration) else {
                    report.skip(if frame.speed.is_none() {
                        "no speed sample within max_sample_gap_s"
                    } else {
                        "no acceleration sample within max_sample_gap_s"
                    });
                    break 'frame;
                };
                let estimate = distance::estimate(
                    &risk.blobs,
                    config.distance.pedestrian_height_m,
                    frame.focal_px,
                );
                let d = distance::frame_distance(estimate, frame.distance, frame.collided);
                let terms = reward::reward(
                    &reward::Inputs {
                        speed,
                        acceleration,
                        dt: frame.dt,
                        unsafe_: risk.unsafe_,
                        distance: d,
                        unseen_hazard_distance: unseen,
                    },
                    &config.reward,
                );
                let label = RewardLabel {
                    timestamp: Some(crate::proto::timestamp(t)),
                    reward: terms.total,
                    safety: terms.safety,
                    efficiency: terms.efficiency,
                    smoothness: terms.smoothness,
                    r#unsafe: risk.unsafe_,
                    risk_probability: risk.probability,
                    risk_total: risk.total,
                    risk_pedestrian: risk.pedestrian,
                    risk_crossing: risk.crossing,
                    risk_history: risk.history,
                    speed_mps: speed,
                    acceleration_mps2: acceleration,
                    dt_s: frame.dt,
                    pedestrian_distance_m: d,
                    action: frame.action,
                };
                if let Some(a) = annotator.as_mut() {
                    let size = crate::annotate::image_size(&frame.frame.image);
                    let bytes = a.annotate(t, size, &map, &risk, &label).encode_to_vec();
                    if !to_write.push(ToWrite::Own {
                        channel: OutputChannel::Annotations,
                        log_time: t,
                        bytes,
                    }) {
                        return report;
                    }
                }
                report.labelled += 1;
                report.unsafe_frames += u64::from(risk.unsafe_);
                report.reward_min = report.reward_min.min(terms.total);
                report.reward_max = report.reward_max.max(terms.total);
                report.reward_sum += terms.total;
                if !to_write.push(ToWrite::Own {
                    channel: OutputChannel::Reward,
                    log_time: t,
                    bytes: config.output.label_encoding.encode(&label),
                }) {
                    return report;
                }
            }
            if !to_write.push(ToWrite::FrameDone(t)) {
                return report;
            }
        }
        // Labels on as soon as a batch is done: the writer holds the input's records
        // until the labels that go before them are known.
        if !to_write.flush() {
            return report;
        }
    }
    let mut metadata = BTreeMap::new();
    metadata.insert("labelled_frames".to_string(), report.labelled.to_string());
    metadata.insert(
        "unsafe_frames".to_string(),
        report.unsafe_frames.to_string(),
    );
    metadata.insert(
        "skipped_frames".to_string(),
        report.skipped.values().sum::<u64>().to_string(),
    );
    if !report.skipped.is_empty() {
        let reasons: Vec<String> = report
            .skipped
            .iter()
            .map(|(reason, n)| format!("{n} {reason}"))
            .collect();
        metadata.insert("skip_reasons".to_string(), reasons.join("; "));
    }
    to_write.push(ToWrite::Metadata(metadata));
    to_write.flush();
    report
}

fn write_stage<W: Write + Seek>(
    mut rx: Receiver<Vec<ToWrite>>,
    mut writer: LogWriter<W>,
    mut metadata: BTreeMap<String, String>,
    sidecar: bool,
    file: &str,
    aborted: &AtomicBool,
) -> Result<W, Error> {
    let fail = |e: mcap::McapError| Error::Write {
        file: file.to_string(),
        message: e.to_string(),
    };
    // Where harl's messages go among the input's is decided by the data alone
    // ([`merge`]), so the output's bytes do not depend on the stages' timing.
    let mut merge = if sidecar {
        merge::Merge::alone()
    } else {
        merge::Merge::default()
    };
    let mut emit = |out: merge::Out<Item, (OutputChannel, u64, Vec<u8>)>| match out {
        merge::Out::Copy(item) => writer.copy(&item).map_err(fail),
        merge::Out::Own((channel, log_time, bytes)) => {
            writer.write(channel, log_time, &bytes).map_err(fail)
        }
    };
    while let Some(batch) = rx.blocking_recv() {
        for msg in batch {
            match msg {
                ToWrite::Copy { item, camera } => merge.copy(item, camera),
                ToWrite::Own {
                    channel,
                    log_time,
                    bytes,
                } => merge.own((channel, log_time, bytes)),
                ToWrite::FrameDone(log_time) => merge.frame_done(log_time),
                ToWrite::Metadata(extra) => {
                    metadata.extend(extra);
                    merge.end_frames();
                }
            }
        }
        merge.drain(&mut emit)?;
    }
    merge.finish(&mut emit)?;
    if aborted.load(Ordering::Acquire) {
        return Err(Error::Write {
            file: file.to_string(),
            message: "the run failed; the output is left without its summary".into(),
        });
    }
    writer
        .finish(mcap::records::Metadata {
            name: "harl".to_string(),
            metadata,
        })
        .map_err(fail)
}

/// Checks up front, from the input's summary, that the channels a run needs exist.
pub fn check_channels(
    summary: &Summary,
    config: &Config,
    file: &str,
    ground_truth: bool,
) -> Result<(), Error> {
    let t = &config.topics;
    let mut needed = vec![
        (&t.camera, "camera frames"),
        (&t.speed, "ego speed"),
        (&t.acceleration, "acceleration"),
    ];
    if ground_truth {
        needed.push((&t.semantic, "semantic maps"));
    }
    for (topic, what) in needed {
        if !summary.has_topic(topic) {
            return Err(missing(file, topic, what, ground_truth));
        }
    }
    Ok(())
}

fn missing(file: &str, topic: &str, what: &'static str, ground_truth: bool) -> Error {
    Error::MissingChannel {
        file: file.to_string(),
        topic: topic.to_string(),
        what,
        hint: if ground_truth && what == "semantic maps" {
            "; give --model to segment the camera frames"
        } else {
            "; set its topic under [topics] in --config"
        },
    }
}

/// Why frames were not labelled, for the error of a run that labelled none.
fn skip_reasons(report: &Report) -> String {
    let mut reasons: Vec<String> = report
        .skipped
        .iter()
        .map(|(reason, n)| format!("{n} {reason}"))
        .collect();
    if report.undecodable > 0 {
        reasons.push(format!("{} undecodable messages", report.undecodable));
    }
    if let Some(stopped) = &report.stopped_early {
        reasons.push(format!("stopped early: {stopped}"));
    }
    if reasons.is_empty() {
        String::new()
    } else {
        format!(" (skipped: {})", reasons.join("; "))
    }
}

/// Labels one log: reads `input`, writes the labelled log to `output`, and hands the
/// output back with a report. On error the output holds garbage: the caller drops it.
pub fn label<R, W>(
    input: R,
    output: W,
    options: LabelOptions,
    progress: Arc<dyn Progress>,
) -> Result<(Report, W), Error>
where
    R: Read + Send + 'static,
    W: Write + Seek + Send + 'static,
{
    let LabelOptions {
        config,
        sidecar,
        recover,
        input_name,
        summary,
        source,
        write_semantic,
        annotate,
        metadata: extra_metadata,
        write_options,
        allow_empty,
    } = options;
    let ground_truth = matches!(source, Source::GroundTruth);
    if let Some(summary) = &summary {
        check_channels(summary, &config, &input_name, ground_truth)?;
    }

    let mut metadata = BTreeMap::new();
    metadata.insert("version".to_string(), env!("CARGO_PKG_VERSION").to_string());
    metadata.insert("config_sha256".to_string(), config.sha256());
    metadata.insert("input".to_string(), input_name.clone());
    let semantic_source = match &source {
        Source::GroundTruth => "log".to_string(),
        Source::Model(m) => {
            metadata.insert("model".to_string(), m.file.clone());
            metadata.insert("model_sha256".to_string(), m.sha256.clone());
            metadata.insert("engine".to_string(), m.engine.name().to_string());
            if m.prefer { "model" } else { "log, else model" }.to_string()
        }
    };
    metadata.insert("semantic_source".to_string(), semantic_source);
    metadata.extend(extra_metadata);

    let mut specs = vec![(OutputChannel::Reward, {
        let enc = config.output.label_encoding;
        let (schema_name, schema_encoding, schema) = enc.schema();
        ChannelSpec {
            topic: config.topics.reward.clone(),
            schema_name,
            schema_encoding,
            schema,
            message_encoding: enc.message_encoding(),
        }
    })];
    if write_semantic {
        specs.push((
            OutputChannel::Semantic,
            ChannelSpec {
                topic: config.topics.semantic_out.clone(),
                schema_name: "foxglove.RawImage",
                schema_encoding: "protobuf",
                schema: crate::proto::RAW_IMAGE_FDS,
                message_encoding: "protobuf",
            },
        ));
    }
    if annotate {
        specs.push((
            OutputChannel::Annotations,
            ChannelSpec {
                topic: config.topics.annotations_out.clone(),
                schema_name: "foxglove.ImageAnnotations",
                schema_encoding: "protobuf",
                schema: crate::proto::IMAGE_ANNOTATIONS_FDS,
                message_encoding: "protobuf",
            },
        ));
    }
    let semantic_seen = Arc::new(AtomicBool::new(false));
    let verbatim = config.output.copy_chunks && !sidecar;
    let copy = if verbatim {
        ChunkCopy::Verbatim {
            compression: config.output.compression,
            level: config.output.compression_level,
            chunk_size: config.output.chunk_size,
        }
    } else {
        ChunkCopy::Rewrite
    };
    let stale = [&config.topics.semantic_out, &config.topics.annotations_out]
        .into_iter()
        .filter(|t| !specs.iter().any(|(_, s)| &&s.topic == t))
        .cloned()
        .collect();
    let writer = LogWriter::new(output, write_options, sidecar, copy, specs).dropping(stale);

    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .thread_name("harl-stage")
        .build()
        .map_err(|e| Error::Usage(format!("cannot start the runtime: {e}")))?;

    let config = Arc::new(config);
    let (write_tx, write_rx) = channel::<Vec<ToWrite>>(DEPTH);
    let (decode_tx, decode_rx) = channel::<Vec<ToDecode>>(DEPTH);
    let (align_tx, align_rx) = channel::<Vec<Event>>(DEPTH);
    let (segment_tx, segment_rx) = channel::<Vec<AlignedFrame>>(DEPTH);
    let (risk_tx, risk_rx) = channel::<Vec<Segmented>>(DEPTH);

    // A stage that fails sets `aborted` while it still holds a sender to the writer, so
    // the writer, which finishes only once every sender is gone, sees it and leaves the
    // output without its summary and footer: a stream already handed on (stdout, an
    // HTTP answer) then cannot pass for a whole log.
    let aborted = Arc::new(AtomicBool::new(false));
    let results = runtime.block_on(async move {
        let guarded = |tx: &Sender<Vec<ToWrite>>| (tx.clone(), aborted.clone());
        let file = input_name.clone();
        let c = config.clone();
        let reader_write = Batcher::new(write_tx.clone());
        let seen = semantic_seen.clone();
        let (hold, abort) = guarded(&write_tx);
        let read = tokio::task::spawn_blocking(move || {
            let r = read_stage(
                input,
                &c,
                &file,
                sidecar,
                recover,
                &seen,
                reader_write,
                Batcher::new(decode_tx),
            );
            if r.is_err() {
                abort.store(true, Ordering::Release);
            }
            drop(hold);
            r
        });
        let (c, file) = (config.clone(), input_name.clone());
        let (hold, abort) = guarded(&write_tx);
        let decode = tokio::task::spawn_blocking(move || {
            let r = decode_stage(&c, &file, recover, decode_rx, Batcher::new(align_tx));
            if r.is_err() {
                abort.store(true, Ordering::Release);
            }
            drop(hold);
            r
        });
        let c = config.clone();
        let align = tokio::task::spawn_blocking(move || align_stage(&c, align_rx, segment_tx));
        let c = config.clone();
        let (hold, abort) = guarded(&write_tx);
        let segment = tokio::task::spawn_blocking(move || {
            let r = match &source {
                Source::GroundTruth => {
                    ground_truth_stage(segment_rx, risk_tx);
                    Ok(())
                }
                Source::Model(model) => model_stage(model, &semantic_seen, &c, segment_rx, risk_tx),
            };
            if r.is_err() {
                abort.store(true, Ordering::Release);
            }
            drop(hold);
            r
        });
        let c = config.clone();
        let risk_write = Batcher::new(write_tx);
        let risk = tokio::task::spawn_blocking(move || {
            risk_stage(
                &c,
                write_semantic,
                annotate,
                progress.as_ref(),
                risk_rx,
                risk_write,
            )
        });
        let file = input_name.clone();
        let abort = aborted.clone();
        let write = tokio::task::spawn_blocking(move || {
            write_stage(write_rx, writer, metadata, sidecar, &file, &abort)
        });
        (
            read.await,
            decode.await,
            align.await,
            segment.await,
            risk.await,
            write.await,
            config,
            input_name,
        )
    });
    let (read, decode, align, segment, risk, write, config, input_name) = results;
    let panicked =
        |stage: &str| Error::Usage(format!("internal error: the {stage} stage panicked"));
    // The earliest stage's error is the cause; later stages only saw their input end.
    let read = read.map_err(|_| panicked("read"))??;
    let undecodable = decode.map_err(|_| panicked("decode"))??;
    let late_frames = align.map_err(|_| panicked("align"))?;
    segment.map_err(|_| panicked("segment"))??;
    let mut report = risk.map_err(|_| panicked("risk"))?;
    let output = write.map_err(|_| panicked("write"))??;

    if read.stopped_early.is_none() {
        let t = &config.topics;
        for (role, topic, what) in [
            (Role::Camera, &t.camera, "camera frames"),
            (Role::Speed, &t.speed, "ego speed"),
            (Role::Acceleration, &t.acceleration, "acceleration"),
        ] {
            if !read.roles.contains(&role) {
                return Err(missing(&input_name, topic, what, ground_truth));
            }
        }
        if ground_truth && !read.roles.contains(&Role::Semantic) {
            return Err(missing(&input_name, &t.semantic, "semantic maps", true));
        }
    }
    if late_frames > 0 {
        report.frames += late_frames;
        *report
            .skipped
            .entry("arrived later than reorder_window_s".to_string())
            .or_insert(0) += late_frames;
    }
    report.copied_messages = read.copied;
    report.undecodable = undecodable;
    report.stopped_early = read.stopped_early;
    if report.labelled == 0 {
        if !allow_empty {
            return Err(Error::NothingLabelled {
                file: input_name,
                frames: report.frames,
                reasons: skip_reasons(&report),
            });
        }
        report.reward_min = 0.0;
        report.reward_max = 0.0;
    }
    Ok((report, output))
}
