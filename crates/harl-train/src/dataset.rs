//! Transitions from labelled logs (`harl label` output): one per labelled camera frame.
//!
//! A frame's observation is its camera image through harl's own preprocessing (the
//! UNet's grey, resized, normalised input, so the trainer sees what the labeller saw),
//! its semantic map and the ego speed; its action and reward come from the frame's
//! `/harl/reward` label. The log is read once, as a stream. Labels come in frame order,
//! so a frame is final once a later frame's label arrives: the buffer holds the
//! undecoded messages from the second-newest label to the reader. harl now writes a
//! frame's label right after the record or chunk holding the next frame's image, a
//! place fixed by the log; logs labelled by earlier builds have labels trailing by as
//! much as the labeller was busy (and, seen under load, a label before the copy of its
//! own image), so the buffer is bounded by frames, not log time: at most
//! [`MAX_WAITING_FRAMES`] frames wait for a label; past that the oldest is dropped.
//!
//! Episodes end at the simulator's `/sim/episode` END markers (success and collision are
//! terminal, timeout is not), at a collision (`/sim/collision`), at a gap between
//! labelled frames longer than [`DatasetOptions::gap_s`], and at the end of the log. The
//! last frame of an episode that ends without a terminal has no next observation and
//! gives no transition (it is counted); a terminal's next observation is its own.

use std::collections::BTreeMap;
use std::io::Read;
use std::ops::ControlFlow;
use std::sync::Arc;

use harl::Config;
use harl::decode::{ChannelDecoder, Decoded, Role};
use harl::mcap_io::walk::{self, Record};
use harl::proto::harl::v1::{Episode, RewardLabel, episode};
use prost::Message as _;

/// The most camera frames that wait for their labels (undecoded: about 80 KB each for
/// the simulator's frames and maps). A frame pushed out gets no transition.
pub const MAX_WAITING_FRAMES: usize = 1024;

/// How logs become transitions.
#[derive(Debug, Clone)]
pub struct DatasetOptions {
    /// Topics, field paths, preprocessing and map size (harl's configuration).
    pub config: Config,
    /// A gap between consecutive labelled frames longer than this ends an episode (s).
    pub gap_s: f64,
}

impl Default for DatasetOptions {
    fn default() -> Self {
        Self {
            config: Config::default(),
            gap_s: 1.0,
        }
    }
}

/// One labelled frame, as the policy observes it.
#[derive(Debug, Clone, PartialEq)]
pub struct Observation {
    /// The frame's log time, ns.
    pub log_time: u64,
    /// The camera frame as the UNet's input: grey, `model.input_size` squared,
    /// normalised by `[model] mean` and `std`, row-major.
    pub image: Arc<[f32]>,
    /// The frame's semantic map: `classes.map_size` squared class ids, row-major.
    pub map: Arc<[u8]>,
    /// Ego speed, m/s (the label's).
    pub speed_mps: f64,
}

/// How an episode ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum End {
    /// The goal was reached (terminal).
    Goal,
    /// A collision (terminal).
    Collision,
    /// The simulator's time limit (not terminal).
    Timeout,
    /// A gap between labelled frames (not terminal).
    Gap,
    /// The log ended without an END marker (not terminal).
    LogEnd,
}

impl End {
    /// Whether the episode's last state is terminal: no bootstrapping past it.
    pub fn is_terminal(self) -> bool {
        matches!(self, Self::Goal | Self::Collision)
    }
}

/// (s, a, r, s'), with whether s' ends the episode for good.
#[derive(Debug, Clone, PartialEq)]
pub struct Transition {
    /// Episode number across all logs read, from 0.
    pub episode: u64,
    /// The state.
    pub obs: Observation,
    /// The action taken in it, in [-1, 1].
    pub action: f64,
    /// The reward label of the state.
    pub reward: f64,
    /// The next state (the state itself when `terminal`).
    pub next: Observation,
    /// The episode ends here for good (goal or collision).
    pub terminal: bool,
}

/// What reading the logs gave.
#[derive(Debug, Clone, Default, PartialEq, serde::Serialize)]
pub struct DatasetReport {
    /// Logs read.
    pub logs: u64,
    /// Labelled camera frames found.
    pub frames: u64,
    /// Transitions made.
    pub transitions: u64,
    /// Episodes, by how they ended.
    pub episodes: BTreeMap<End, u64>,
    /// Frames that gave no transition, by reason.
    pub skipped: BTreeMap<String, u64>,
    /// The simulator seeds of the logs that `harl simulate` made (their `harl.simulate`
    /// metadata): the collision test keeps clear of them.
    pub sim_seeds: std::collections::BTreeSet<u64>,
}

impl DatasetReport {
    fn skip(&mut self, reason: &str) {
        *self.skipped.entry(reason.to_string()).or_insert(0) += 1;
    }

    /// Episodes in all.
    pub fn episode_count(&self) -> u64 {
        self.episodes.values().sum()
    }
}

/// Why a log cannot be read as training data.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    /// The log cannot be read further.
    #[error("{file}: {source}")]
    Read {
        /// The log.
        file: String,
        /// What the reader found.
        source: harl::mcap_io::ReadError,
    },
    /// A message or channel cannot be decoded.
    #[error("{file}: {message}")]
    Decode {
        /// The log.
        file: String,
        /// The channel, message and what is wrong.
        message: String,
    },
    /// The log is not a labelled log.
    #[error("{file}: missing channel {topic} ({what}): expected a log labelled by `harl label`")]
    Missing {
        /// The log.
        file: String,
        /// The topic looked for.
        topic: String,
        /// What it carries.
        what: &'static str,
    },
}

impl DatasetError {
    /// The exit status: 3, bad input.
    pub fn exit_code(&self) -> i32 {
        3
    }
}

/// What arrives for one frame, gathered by log time: the camera and map messages as
/// they are (channel id and bytes), decoded only once the frame is labelled.
#[derive(Default)]
struct Pending {
    image: Option<(u16, Arc<[u8]>)>,
    map: Option<(u16, Arc<[u8]>)>,
    label: Option<RewardLabel>,
    /// An episode marker or collision at this log time, applied after the frame.
    end: Option<End>,
    /// A START marker at this log time, applied before the frame.
    start: bool,
}

enum ChannelKind {
    Decoder(ChannelDecoder),
    /// The label channel, by its message encoding (`protobuf` or `cdr`).
    Reward(String),
    Episode,
}

fn decode(
    time: u64,
    (channel, data): &(u16, Arc<[u8]>),
    channels: &BTreeMap<u16, ChannelKind>,
) -> Result<Decoded, String> {
    match channels.get(channel) {
        Some(ChannelKind::Decoder(d)) => d.decode(time, data).map_err(|e| e.to_string()),
        _ => Err(format!(
            "message at log_time {time} ns: channel {channel} has no decoder"
        )),
    }
}

/// The transitions of one episode under construction.
struct EpisodeState {
    number: u64,
    last: Option<(Observation, f64, f64)>,
}

/// Reads labelled logs one after another into transitions, handed to `sink` in order.
pub struct DatasetReader<'a> {
    options: &'a DatasetOptions,
    report: DatasetReport,
    next_episode: u64,
}

impl<'a> DatasetReader<'a> {
    /// A reader with `options`.
    pub fn new(options: &'a DatasetOptions) -> Self {
        Self {
            options,
            report: DatasetReport::default(),
            next_episode: 0,
        }
    }

    /// The counts so far.
    pub fn report(&self) -> &DatasetReport {
        &self.report
    }

    /// Reads one log (`file` names it in errors).
    pub fn read_log<R: Read>(
        &mut self,
        source: R,
        file: &str,
        sink: &mut dyn FnMut(Transition),
    ) -> Result<(), DatasetError> {
        let options = self.options;
        let (config, topics) = (&options.config, &options.config.topics);
        let mut channels: BTreeMap<u16, ChannelKind> = BTreeMap::new();
        let mut seen = (false, false, false);
        let mut pending: BTreeMap<u64, Pending> = BTreeMap::new();
        let mut waiting = 0usize;
        let mut episode = EpisodeState {
            number: self.next_episode,
            last: None,
        };
        let mut open = false;
        let decode_error = |message: String| DatasetError::Decode {
            file: file.to_string(),
            message,
        };
        let read_error = |source| DatasetError::Read {
            file: file.to_string(),
            source,
        };
        // The callback never breaks: the walk reads the log to its end.
        let _ = walk::each_in(source, read_error, &mut |record| {
            match record {
                Record::Channel(chan) => {
                    let topic = &chan.topic;
                    let kind = if *topic == topics.reward {
                        seen.2 = true;
                        Some(ChannelKind::Reward(chan.encoding.clone()))
                    } else if topic == "/sim/episode" {
                        Some(ChannelKind::Episode)
                    } else {
                        match Role::of_topic(topic, config) {
                            Some(role @ (Role::Camera | Role::Semantic | Role::Collision)) => {
                                if role == Role::Camera {
                                    seen.0 = true;
                                }
                                if role == Role::Semantic {
                                    seen.1 = true;
                                }
                                let d = ChannelDecoder::new(
                                    role,
                                    topic,
                                    &chan.encoding,
                                    chan.schema.as_ref(),
                                    config,
                                )
                                .map_err(|e| decode_error(e.to_string()))?;
                                Some(ChannelKind::Decoder(d))
                            }
                            _ => None,
                        }
                    };
                    if let Some(kind) = kind {
                        channels.insert(chan.id, kind);
                    }
                }
                Record::Metadata(name, metadata) => {
                    if name == "harl.simulate"
                        && let Some(seed) = metadata.get("seed").and_then(|s| s.parse().ok())
                    {
                        self.report.sim_seeds.insert(seed);
                    }
                }
                Record::Message(chan, t, data) => {
                    let Some(kind) = channels.get(&chan.id) else {
                        return Ok(ControlFlow::Continue(()));
                    };
                    let slot = pending.entry(t).or_default();
                    let mut labelled = false;
                    match kind {
                        ChannelKind::Reward(encoding) => {
                            let label = harl::label_codec::decode(encoding, &data[..]).map_err(|e| {
                                decode_error(format!(
                                    "{} message at log_time {t} ns: expected a reward label, found {e}",
                                    topics.reward
                                ))
                            })?;
                            slot.label = Some(label);
                            labelled = true;
                        }
                        ChannelKind::Episode => {
                            let marker = Episode::decode(&data[..]).map_err(|e| {
                                decode_error(format!(
                                    "/sim/episode message at log_time {t} ns: expected harl.v1.Episode, found {e}"
                                ))
                            })?;
                            match marker.event() {
                                episode::Event::Start => slot.start = true,
                                episode::Event::End => {
                                    slot.end = Some(match marker.outcome() {
                                        episode::Outcome::Success => End::Goal,
                                        episode::Outcome::Collision => End::Collision,
                                        _ => End::Timeout,
                                    });
                                }
                                episode::Event::Unspecified => {}
                            }
                        }
                        ChannelKind::Decoder(d) => match d.role {
                            Role::Camera => {
                                if slot.image.is_none() {
                                    waiting += 1;
                                }
                                slot.image = Some((chan.id, data.clone()));
                            }
                            Role::Semantic => slot.map = Some((chan.id, data.clone())),
                            _ => {
                                let v =
                                    d.decode(t, data).map_err(|e| decode_error(e.to_string()))?;
                                if let Decoded::Scalar(v) = v
                                    && v > 0.5
                                {
                                    slot.end.get_or_insert(End::Collision);
                                }
                            }
                        },
                    }
                    // Labels come in frame order: a label at t makes every earlier frame
                    // final. Frame t itself waits for the next label (or the log's end):
                    // the labeller may write a frame's label before the copy of that
                    // frame's own image or map (seen under load).
                    while let Some((&first, _)) = pending.first_key_value() {
                        if !(labelled && first < t) && waiting <= MAX_WAITING_FRAMES {
                            break;
                        }
                        if let Some((time, p)) = pending.pop_first() {
                            waiting -= usize::from(p.image.is_some());
                            self.settle(time, p, &channels, &mut episode, &mut open, sink)
                                .map_err(decode_error)?;
                        }
                    }
                }
            }
            Ok(ControlFlow::Continue(()))
        })?;
        for (topic, ok, what) in [
            (&topics.camera, seen.0, "camera frames"),
            (&topics.semantic, seen.1, "semantic maps"),
            (&topics.reward, seen.2, "reward labels"),
        ] {
            if !ok {
                return Err(DatasetError::Missing {
                    file: file.to_string(),
                    topic: topic.clone(),
                    what,
                });
            }
        }
        while let Some((time, p)) = pending.pop_first() {
            self.settle(time, p, &channels, &mut episode, &mut open, sink)
                .map_err(decode_error)?;
        }
        if open {
            self.close(&mut episode, End::LogEnd, sink);
        }
        self.next_episode = episode.number;
        self.report.logs += 1;
        Ok(())
    }

    /// One log time's messages, in log order; an error names the message.
    fn settle(
        &mut self,
        time: u64,
        p: Pending,
        channels: &BTreeMap<u16, ChannelKind>,
        episode: &mut EpisodeState,
        open: &mut bool,
        sink: &mut dyn FnMut(Transition),
    ) -> Result<(), String> {
        if p.start && *open {
            self.close(episode, End::LogEnd, sink);
            *open = false;
        }
        if let Some(label) = p.label {
            self.report.frames += 1;
            match (p.image, p.map, label.action) {
                (Some(image), Some(map), Some(action)) => {
                    let image = self.image(time, &image, channels)?;
                    let map = match decode(time, &map, channels)? {
                        Decoded::Map(map) => Arc::from(&*map.data),
                        _ => return Err(format!("message at log_time {time} ns: not a map")),
                    };
                    let obs = Observation {
                        log_time: time,
                        image,
                        map,
                        speed_mps: label.speed_mps,
                    };
                    let gap_ns = (self.options.gap_s * 1e9) as u64;
                    if let Some((last, _, _)) = &episode.last
                        && time.saturating_sub(last.log_time) > gap_ns
                    {
                        self.close(episode, End::Gap, sink);
                    }
                    if let Some((prev, a, r)) = episode.last.take() {
                        sink(Transition {
                            episode: episode.number,
                            obs: prev,
                            action: a,
                            reward: r,
                            next: obs.clone(),
                            terminal: false,
                        });
                        self.report.transitions += 1;
                    }
                    episode.last = Some((obs, action.clamp(-1.0, 1.0), label.reward));
                    *open = true;
                }
                (None, _, _) => self.report.skip("no camera frame at the label's log_time"),
                (_, None, _) => self.report.skip("no semantic map at the label's log_time"),
                (_, _, None) => self.report.skip("no action in the label"),
            }
        }
        if let Some(end) = p.end
            && *open
        {
            self.close(episode, end, sink);
            *open = false;
        }
        Ok(())
    }

    /// A camera message as the UNet's normalised input.
    fn image(
        &self,
        time: u64,
        message: &(u16, Arc<[u8]>),
        channels: &BTreeMap<u16, ChannelKind>,
    ) -> Result<Arc<[f32]>, String> {
        let model = &self.options.config.model;
        let Decoded::Frame(frame) = decode(time, message, channels)? else {
            return Err(format!("message at log_time {time} ns: not a camera frame"));
        };
        let grey = harl::segment::preprocess::to_grey(&frame.image, model.luma).map_err(|e| {
            format!(
                "{} message at log_time {time} ns: {e}",
                self.options.config.topics.camera
            )
        })?;
        Ok(
            harl::segment::preprocess::normalised_input(&grey, model.input_size as usize, model)
                .into(),
        )
    }

    /// Ends the current episode: a terminal keeps its last state, anything else drops it.
    fn close(&mut self, episode: &mut EpisodeState, end: End, sink: &mut dyn FnMut(Transition)) {
        if let Some((obs, action, reward)) = episode.last.take() {
            if end.is_terminal() {
                sink(Transition {
                    episode: episode.number,
                    next: obs.clone(),
                    obs,
                    action,
                    reward,
                    terminal: true,
                });
                self.report.transitions += 1;
            } else {
                self.report
                    .skip("last frame of an episode that ended without a terminal state");
            }
        }
        *self.report.episodes.entry(end).or_insert(0) += 1;
        episode.number += 1;
    }

    /// The counts, once every log is read.
    pub fn finish(self) -> DatasetReport {
        self.report
    }
}
