//! `harl inspect`: a log's channels, schemas, message counts and time range, streamed;
//! for a labelled log also the label statistics.

use std::collections::BTreeMap;

use serde::Serialize;

use crate::error::Error;
use crate::files::open_input;
use crate::label_codec;
use crate::mcap_io::{Item, RecordReader};

/// One channel of a log.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct ChannelInfo {
    /// Channel id.
    pub id: u16,
    /// Topic.
    pub topic: String,
    /// Message encoding.
    pub message_encoding: String,
    /// Schema name ("" without a schema).
    pub schema: String,
    /// Messages on the channel.
    pub messages: u64,
    /// First and last log_time, ns.
    pub first_ns: Option<u64>,
    /// Last log_time, ns.
    pub last_ns: Option<u64>,
}

/// Label statistics of a labelled log.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct LabelStats {
    /// The label topic.
    pub topic: String,
    /// Frames labelled.
    pub frames: u64,
    /// Share of frames with c_t = 1.
    pub unsafe_share: f64,
    /// Smallest reward.
    pub reward_min: f64,
    /// Median reward.
    pub reward_median: f64,
    /// Mean reward.
    pub reward_mean: f64,
    /// Largest reward.
    pub reward_max: f64,
}

/// What `harl inspect` reports.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct LogInfo {
    /// The file.
    pub file: String,
    /// The header's profile.
    pub profile: String,
    /// Schemas.
    pub schemas: u64,
    /// Channels, by id.
    pub channels: Vec<ChannelInfo>,
    /// Messages in all.
    pub messages: u64,
    /// Attachments.
    pub attachments: u64,
    /// Metadata records: name and key-value pairs.
    pub metadata: Vec<(String, BTreeMap<String, String>)>,
    /// First log_time, ns.
    pub start_ns: Option<u64>,
    /// Last log_time, ns.
    pub end_ns: Option<u64>,
    /// Label statistics, for a labelled log.
    pub labels: Option<LabelStats>,
}

/// Reads `path` (or `-`) from start to end.
pub fn inspect(path: &str) -> Result<LogInfo, Error> {
    inspect_with_topic(path, &crate::config::Topics::default().reward)
}

/// Like [`inspect`], with labels looked for on `reward_topic`.
pub fn inspect_with_topic(path: &str, reward_topic: &str) -> Result<LogInfo, Error> {
    let input = open_input(path)?;
    let mut reader = RecordReader::new(input.reader);
    let mut info = LogInfo {
        file: path.to_string(),
        profile: String::new(),
        schemas: 0,
        channels: Vec::new(),
        messages: 0,
        attachments: 0,
        metadata: Vec::new(),
        start_ns: None,
        end_ns: None,
        labels: None,
    };
    let mut schema_names: BTreeMap<u16, String> = BTreeMap::new();
    let mut channels: BTreeMap<u16, ChannelInfo> = BTreeMap::new();
    let mut rewards: Vec<f64> = Vec::new();
    let mut unsafe_frames = 0u64;
    let mut label_channel = None;
    loop {
        let item = reader.next_item().map_err(|source| Error::Read {
            file: path.to_string(),
            source,
        })?;
        let Some(item) = item else { break };
        match item {
            Item::Header { profile } => info.profile = profile,
            Item::Schema { id, name, .. } => {
                if schema_names.insert(id, name).is_none() {
                    info.schemas += 1;
                }
            }
            Item::Channel {
                id,
                schema_id,
                topic,
                message_encoding,
                ..
            } => {
                if topic == reward_topic {
                    label_channel = Some((id, message_encoding.clone()));
                }
                channels.entry(id).or_insert_with(|| ChannelInfo {
                    id,
                    topic,
                    message_encoding,
                    schema: schema_names.get(&schema_id).cloned().unwrap_or_default(),
                    messages: 0,
                    first_ns: None,
                    last_ns: None,
                });
            }
            Item::Message { header, data } => {
                info.messages += 1;
                let t = header.log_time;
                info.start_ns = Some(info.start_ns.map_or(t, |s| s.min(t)));
                info.end_ns = Some(info.end_ns.map_or(t, |e| e.max(t)));
                if let Some(c) = channels.get_mut(&header.channel_id) {
                    c.messages += 1;
                    c.first_ns = Some(c.first_ns.map_or(t, |s| s.min(t)));
                    c.last_ns = Some(c.last_ns.map_or(t, |e| e.max(t)));
                }
                if let Some((_, encoding)) = label_channel
                    .as_ref()
                    .filter(|(id, _)| *id == header.channel_id)
                {
                    let label = label_codec::decode(encoding, data.as_ref()).map_err(|e| {
                        Error::Decode {
                            file: path.to_string(),
                            source: crate::decode::DecodeError {
                                topic: reward_topic.to_string(),
                                at: format!(" message at log_time {t} ns"),
                                expected: "a reward label".into(),
                                found: e,
                            },
                        }
                    })?;
                    rewards.push(label.reward);
                    unsafe_frames += u64::from(label.r#unsafe);
                }
            }
            Item::Attachment { .. } => info.attachments += 1,
            Item::Metadata { name, metadata } => info.metadata.push((name, metadata)),
            Item::Chunk(_) => {}
        }
    }
    info.channels = channels.into_values().collect();
    if label_channel.is_some() {
        let n = rewards.len();
        rewards.sort_by(f64::total_cmp);
        let median = match n {
            0 => 0.0,
            _ if n % 2 == 1 => rewards[n / 2],
            _ => (rewards[n / 2 - 1] + rewards[n / 2]) / 2.0,
        };
        info.labels = Some(LabelStats {
            topic: reward_topic.to_string(),
            frames: n as u64,
            unsafe_share: if n == 0 {
                0.0
            } else {
                unsafe_frames as f64 / n as f64
            },
            reward_min: rewards.first().copied().unwrap_or(0.0),
            reward_median: median,
            reward_mean: if n == 0 {
                0.0
            } else {
                rewards.iter().sum::<f64>() / n as f64
            },
            reward_max: rewards.last().copied().unwrap_or(0.0),
        });
    }
    Ok(info)
}

fn seconds(ns: u64) -> f64 {
    ns as f64 / 1e9
}

impl LogInfo {
    /// The report as JSON.
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).unwrap_or_default()
    }

    /// The report as a table for people.
    pub fn to_table(&self) -> String {
        let mut s = format!("file:        {}\n", self.file);
        if !self.profile.is_empty() {
            s += &format!("profile:     {}\n", self.profile);
        }
        match (self.start_ns, self.end_ns) {
            (Some(a), Some(b)) => {
                s += &format!(
                    "time range:  {:.3} .. {:.3} s ({:.3} s)\n",
                    seconds(a),
                    seconds(b),
                    seconds(b - a)
                )
            }
            _ => s += "time range:  (no messages)\n",
        }
        s += &format!(
            "messages:    {}   schemas: {}   channels: {}   attachments: {}   metadata: {}\n\n",
            self.messages,
            self.schemas,
            self.channels.len(),
            self.attachments,
            self.metadata.len()
        );
        let width = self
            .channels
            .iter()
            .map(|c| c.topic.len())
            .max()
            .unwrap_or(5)
            .max(5);
        s += &format!(
            "{:>5}  {:<width$}  {:>9}  {:>8}  {:<9}  {}\n",
            "id", "topic", "messages", "rate Hz", "encoding", "schema"
        );
        for c in &self.channels {
            let rate = match (c.first_ns, c.last_ns) {
                (Some(a), Some(b)) if b > a && c.messages > 1 => {
                    format!("{:.1}", (c.messages - 1) as f64 / seconds(b - a))
                }
                _ => "-".to_string(),
            };
            s += &format!(
                "{:>5}  {:<width$}  {:>9}  {:>8}  {:<9}  {}\n",
                c.id, c.topic, c.messages, rate, c.message_encoding, c.schema
            );
        }
        for (name, pairs) in &self.metadata {
            let pairs: Vec<String> = pairs.iter().map(|(k, v)| format!("{k}={v}")).collect();
            s += &format!("\nmetadata {name}: {}", pairs.join(" "));
        }
        if !self.metadata.is_empty() {
            s += "\n";
        }
        if let Some(l) = &self.labels {
            s += &format!(
                "\nlabels ({}): {} frames, {:.1}% unsafe, reward min {:.4} median {:.4} mean {:.4} max {:.4}\n",
                l.topic,
                l.frames,
                100.0 * l.unsafe_share,
                l.reward_min,
                l.reward_median,
                l.reward_mean,
                l.reward_max
            );
        }
        s
    }
}
