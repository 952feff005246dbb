//! Camera frames paired with their ground-truth maps, streamed out of logs.
//!
//! Any log with the configured camera and semantic topics serves (harl's simulator,
//! `harl import a2d2`, a fleet's own, labelled or not): a frame and a map with the same
//! log time are one sample. The frame goes through harl's own preprocessing (grey,
//! resized, normalised: what `harl label --model` feeds the UNet) and the map is brought
//! to the model's input size by nearest-neighbour sampling. Episodes are numbered in
//! reading order: each log starts one, and so does every `/sim/episode` START marker.
//!
//! Messages wait undecoded for their partner; at most [`MAX_UNPAIRED`] log times wait,
//! past that the oldest is dropped and counted, so memory stays bounded.

use std::collections::BTreeMap;
use std::io::Read;
use std::ops::ControlFlow;
use std::sync::Arc;

use harl::Config;
use harl::decode::{ChannelDecoder, Decoded, Role};
use harl::mcap_io::walk::{self, Record};
use harl::proto::harl::v1::{Episode, episode};
use prost::Message as _;

/// The most log times that wait for a frame's partner.
pub const MAX_UNPAIRED: usize = 256;

/// A frame and its map, before decoding: what a pass that only counts needs.
pub struct Pair<'a> {
    /// Episode number, across every log read by this reader.
    pub episode: u64,
    /// Log time of both messages, ns.
    pub log_time: u64,
    decoder: &'a Decoders,
    image: (u16, Arc<[u8]>),
    map: (u16, Arc<[u8]>),
}

/// One training sample.
#[derive(Debug, Clone)]
pub struct Sample {
    /// The frame as the UNet's input: `input * input` normalised floats, row-major.
    pub image: Arc<[f32]>,
    /// Its class ids at the same size, row-major.
    pub map: Arc<[u8]>,
}

struct Decoders {
    channels: BTreeMap<u16, (Role, ChannelDecoder)>,
    config: Config,
    file: String,
}

impl Pair<'_> {
    /// The decoded sample; an error names the file, the topic and the log time.
    pub fn decode(&self) -> Result<Sample, String> {
        let d = self.decoder;
        let (camera, semantic) = (&d.config.topics.camera, &d.config.topics.semantic);
        let at = |topic: &str| {
            format!(
                "{}: {topic} message at log_time {} ns",
                d.file, self.log_time
            )
        };
        let decoded = |(channel, bytes): &(u16, Arc<[u8]>)| {
            let (_, dec) = &d.channels[channel];
            dec.decode(self.log_time, bytes)
        };
        let model = &d.config.model;
        let size = model.input_size as usize;
        let frame = match decoded(&self.image) {
            Ok(Decoded::Frame(frame)) => frame,
            Ok(_) => return Err(format!("{}: expected a camera frame", at(camera))),
            Err(e) => return Err(format!("{}: {e}", at(camera))),
        };
        let grey = harl::segment::preprocess::to_grey(&frame.image, model.luma)
            .map_err(|e| format!("{}: {e}", at(camera)))?;
        let image = harl::segment::preprocess::normalised_input(&grey, size, model);
        let map = match decoded(&self.map) {
            Ok(Decoded::Map(m)) => m,
            Ok(_) => return Err(format!("{}: expected a semantic map", at(semantic))),
            Err(e) => return Err(format!("{}: {e}", at(semantic))),
        };
        let classes = d.config.classes.count as usize;
        let mut out = Vec::with_capacity(size * size);
        for y in 0..size {
            let row = &map.data[(y * map.size / size) * map.size..][..map.size];
            out.extend((0..size).map(|x| row[x * map.size / size]));
        }
        if let Some(&bad) = out.iter().find(|&&c| c as usize >= classes) {
            return Err(format!(
                "{}: expected class ids below {classes} (classes.count), found {bad}",
                at(semantic)
            ));
        }
        Ok(Sample {
            image: image.into(),
            map: out.into(),
        })
    }
}

/// What a pass over logs found.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct FrameCounts {
    /// Frames with a map, per episode number.
    pub per_episode: Vec<u64>,
    /// Camera frames without a map at their log time (and maps without a frame).
    pub unpaired: u64,
}

impl FrameCounts {
    /// Frames with a map.
    pub fn pairs(&self) -> u64 {
        self.per_episode.iter().sum()
    }
}

/// Reads logs one after another; numbers episodes across them.
pub struct FrameReader<'a> {
    config: &'a Config,
    /// Counts so far.
    pub counts: FrameCounts,
}

#[derive(Default)]
struct Waiting {
    image: Option<(u16, Arc<[u8]>)>,
    map: Option<(u16, Arc<[u8]>)>,
}

impl<'a> FrameReader<'a> {
    /// A reader under `config` (topics, preprocessing, class count).
    pub fn new(config: &'a Config) -> Self {
        Self {
            config,
            counts: FrameCounts::default(),
        }
    }

    /// Reads one log (`file` names it in errors), handing each pair to `sink` in log
    /// order; `sink` returns false to stop reading.
    pub fn read_log<R: Read>(
        &mut self,
        source: R,
        file: &str,
        sink: &mut dyn FnMut(&Pair) -> Result<bool, String>,
    ) -> Result<(), String> {
        let config = self.config;
        let mut decoders = Decoders {
            channels: BTreeMap::new(),
            config: config.clone(),
            file: file.to_string(),
        };
        let mut episode_channel = None;
        let mut waiting: BTreeMap<u64, Waiting> = BTreeMap::new();
        let mut episode = self.counts.per_episode.len() as u64;
        self.counts.per_episode.push(0);
        let mut seen = (false, false);
        let read_error = |e| format!("{file}: {e}");
        let flow = walk::each_in(source, read_error, &mut |record| {
            match record {
                Record::Channel(chan) => {
                    if chan.topic == "/sim/episode" {
                        episode_channel = Some(chan.id);
                    } else if let Some(role @ (Role::Camera | Role::Semantic)) =
                        Role::of_topic(&chan.topic, config)
                    {
                        let d = ChannelDecoder::new(
                            role,
                            &chan.topic,
                            &chan.encoding,
                            chan.schema.as_ref(),
                            config,
                        )
                        .map_err(|e| format!("{file}: {e}"))?;
                        if role == Role::Camera {
                            seen.0 = true;
                        } else {
                            seen.1 = true;
                        }
                        decoders.channels.insert(chan.id, (role, d));
                    }
                }
                Record::Message(chan, t, data) => {
                    if Some(chan.id) == episode_channel {
                        let marker = Episode::decode(&data[..]).map_err(|e| {
                            format!("{file}: /sim/episode message at log_time {t} ns: expected harl.v1.Episode, found {e}")
                        })?;
                        if marker.event() == episode::Event::Start
                            && self.counts.per_episode[episode as usize] > 0
                        {
                            // Frames waiting belong to the episode before the marker.
                            self.drop_waiting(&mut waiting);
                            episode += 1;
                            self.counts.per_episode.push(0);
                        }
                        return Ok(ControlFlow::Continue(()));
                    }
                    let Some((role, _)) = decoders.channels.get(&chan.id) else {
                        return Ok(ControlFlow::Continue(()));
                    };
                    let slot = waiting.entry(t).or_default();
                    match role {
                        Role::Camera => slot.image = Some((chan.id, data.clone())),
                        _ => slot.map = Some((chan.id, data.clone())),
                    }
                    if let Some(w) = waiting.get(&t)
                        && w.image.is_some()
                        && w.map.is_some()
                    {
                        let w = waiting.remove(&t).expect("just seen");
                        if !self.emit(episode, t, w, &decoders, sink)? {
                            return Ok(ControlFlow::Break(()));
                        }
                    }
                    while waiting.len() > MAX_UNPAIRED {
                        waiting.pop_first();
                        self.counts.unpaired += 1;
                    }
                }
                Record::Metadata(..) => {}
            }
            Ok(ControlFlow::Continue(()))
        })?;
        if flow.is_break() {
            return Ok(());
        }
        let topics = &config.topics;
        if !seen.0 || !seen.1 {
            let (topic, what) = if seen.0 {
                (&topics.semantic, "ground-truth semantic maps")
            } else {
                (&topics.camera, "camera frames")
            };
            return Err(format!(
                "{file}: expected {what} on {topic}, found no such channel"
            ));
        }
        self.drop_waiting(&mut waiting);
        Ok(())
    }

    fn emit(
        &mut self,
        episode: u64,
        log_time: u64,
        w: Waiting,
        decoders: &Decoders,
        sink: &mut dyn FnMut(&Pair) -> Result<bool, String>,
    ) -> Result<bool, String> {
        let (Some(image), Some(map)) = (w.image, w.map) else {
            self.counts.unpaired += 1;
            return Ok(true);
        };
        self.counts.per_episode[episode as usize] += 1;
        sink(&Pair {
            episode,
            log_time,
            decoder: decoders,
            image,
            map,
        })
    }

    /// Unpaired messages left waiting are counted and dropped.
    fn drop_waiting(&mut self, waiting: &mut BTreeMap<u64, Waiting>) {
        self.counts.unpaired += waiting.len() as u64;
        waiting.clear();
    }
}
