//! Copy-through writer: every schema, channel, message, attachment and metadata record of
//! the input is written unchanged (ids, sequence numbers, times and bytes kept), and
//! harl's own channels are added. Input channels on harl's output topics (a log labelled
//! before) are dropped so a relabelled log holds one set of labels.

use std::collections::{BTreeMap, BTreeSet, HashSet};
use std::io::{Seek, Write};

use mcap::records::MessageHeader;
use mcap::{McapError, WriteOptions};

use super::reader::Item;

/// One of harl's output channels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum OutputChannel {
    /// `/harl/reward`, harl.v1.RewardLabel.
    Reward,
    /// `/harl/semantic`, foxglove.RawImage.
    Semantic,
}

/// Topic, schema name and FileDescriptorSet of an output channel.
#[derive(Debug, Clone)]
pub struct ChannelSpec {
    /// Topic.
    pub topic: String,
    /// Schema name.
    pub schema_name: &'static str,
    /// Schema encoding (`protobuf`: a serialized FileDescriptorSet; `ros2msg`).
    pub schema_encoding: &'static str,
    /// The schema's data.
    pub schema: &'static [u8],
    /// Message encoding (`protobuf`, `cdr`).
    pub message_encoding: &'static str,
}

/// Writes the output log.
pub struct LogWriter<W: Write + Seek> {
    pending: Option<(W, WriteOptions)>,
    writer: Option<mcap::Writer<W>>,
    sidecar: bool,
    specs: Vec<(OutputChannel, ChannelSpec)>,
    channels: BTreeMap<OutputChannel, u16>,
    schema_ids: BTreeSet<u16>,
    channel_ids: BTreeSet<u16>,
    dropped: HashSet<u16>,
    sequence: u32,
}

impl<W: Write + Seek> LogWriter<W> {
    /// A writer to `out`. With `sidecar`, input records are not copied. `specs` are the
    /// output channels that may be written.
    pub fn new(
        out: W,
        options: WriteOptions,
        sidecar: bool,
        specs: Vec<(OutputChannel, ChannelSpec)>,
    ) -> Self {
        Self {
            pending: Some((out, options)),
            writer: None,
            sidecar,
            specs,
            channels: BTreeMap::new(),
            schema_ids: BTreeSet::new(),
            channel_ids: BTreeSet::new(),
            dropped: HashSet::new(),
            sequence: 0,
        }
    }

    fn open(&mut self, profile: &str) -> Result<&mut mcap::Writer<W>, McapError> {
        if self.writer.is_none()
            && let Some((out, options)) = self.pending.take()
        {
            let options = if self.sidecar {
                options
            } else {
                options.profile(profile)
            };
            self.writer = Some(options.create(out)?);
        }
        self.writer
            .as_mut()
            .ok_or_else(|| McapError::Io(std::io::Error::other("output already finished")))
    }

    fn is_output_topic(&self, topic: &str) -> bool {
        self.specs.iter().any(|(_, s)| s.topic == topic)
    }

    /// Copies one input record (nothing in sidecar mode but the header's presence).
    pub fn copy(&mut self, item: &Item) -> Result<(), McapError> {
        if self.sidecar {
            if let Item::Header { profile } = item {
                self.open(profile)?;
            }
            return Ok(());
        }
        match item {
            Item::Header { profile } => {
                self.open(profile)?;
            }
            Item::Schema {
                id,
                name,
                encoding,
                data,
            } => {
                self.schema_ids.insert(*id);
                self.open("")?
                    .add_schema_with_id(*id, name, encoding, data)?;
            }
            Item::Channel {
                id,
                schema_id,
                topic,
                message_encoding,
                metadata,
            } => {
                if self.is_output_topic(topic) {
                    tracing::info!("dropping the input's earlier labels on {topic}");
                    self.dropped.insert(*id);
                    return Ok(());
                }
                self.channel_ids.insert(*id);
                self.open("")?.add_channel_with_id(
                    *id,
                    *schema_id,
                    topic,
                    message_encoding,
                    metadata,
                )?;
            }
            Item::Message { header, data } => {
                if !self.dropped.contains(&header.channel_id) {
                    self.open("")?.write_to_known_channel(header, data)?;
                }
            }
            Item::Attachment { header, data } => {
                let attachment = mcap::Attachment {
                    log_time: header.log_time,
                    create_time: header.create_time,
                    name: header.name.clone(),
                    media_type: header.media_type.clone(),
                    data: std::borrow::Cow::Borrowed(data),
                };
                self.open("")?.attach(&attachment)?;
            }
            Item::Metadata { name, metadata } => {
                if name != "harl" {
                    let record = mcap::records::Metadata {
                        name: name.clone(),
                        metadata: metadata.clone(),
                    };
                    self.open("")?.write_metadata(&record)?;
                }
            }
        }
        Ok(())
    }

    /// The channel id of an output channel, registered on first use with the highest ids
    /// free so far (input ids are kept as they are).
    fn channel(&mut self, which: OutputChannel) -> Result<u16, McapError> {
        if let Some(id) = self.channels.get(&which) {
            return Ok(*id);
        }
        let spec = self
            .specs
            .iter()
            .find(|(w, _)| *w == which)
            .map(|(_, s)| s.clone())
            .ok_or_else(|| McapError::Io(std::io::Error::other("output channel not configured")))?;
        let schema_id = (1..=u16::MAX)
            .rev()
            .find(|id| !self.schema_ids.contains(id))
            .unwrap_or(u16::MAX);
        let channel_id = (0..=u16::MAX)
            .rev()
            .find(|id| !self.channel_ids.contains(id) && !self.dropped.contains(id))
            .unwrap_or(u16::MAX);
        self.schema_ids.insert(schema_id);
        self.channel_ids.insert(channel_id);
        let writer = self.open("")?;
        writer.add_schema_with_id(
            schema_id,
            spec.schema_name,
            spec.schema_encoding,
            spec.schema,
        )?;
        writer.add_channel_with_id(
            channel_id,
            schema_id,
            &spec.topic,
            spec.message_encoding,
            &BTreeMap::new(),
        )?;
        self.channels.insert(which, channel_id);
        Ok(channel_id)
    }

    /// Writes one message on an output channel.
    pub fn write(
        &mut self,
        which: OutputChannel,
        log_time: u64,
        data: &[u8],
    ) -> Result<(), McapError> {
        let channel_id = self.channel(which)?;
        let header = MessageHeader {
            channel_id,
            sequence: self.sequence,
            log_time,
            publish_time: log_time,
        };
        self.sequence = self.sequence.wrapping_add(1);
        self.open("")?.write_to_known_channel(&header, data)
    }

    /// Writes the metadata record, the summary and the footer; hands back the output.
    pub fn finish(mut self, metadata: mcap::records::Metadata) -> Result<W, McapError> {
        let writer = self.open("")?;
        writer.write_metadata(&metadata)?;
        writer.finish()?;
        let writer = self
            .writer
            .take()
            .ok_or_else(|| McapError::Io(std::io::Error::other("no writer")))?;
        Ok(writer.into_inner())
    }
}
