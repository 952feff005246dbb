//! Copy-through writer: every schema, channel, message, attachment and metadata record of
//! the input is written unchanged (ids, sequence numbers, times and bytes kept), and
//! harl's own channels are added. Input channels on harl's output topics (a log labelled
//! before) are dropped so a relabelled log holds one set of labels.

use std::collections::{BTreeMap, BTreeSet, HashSet};
use std::io::{Seek, Write};
use std::sync::Arc;

use mcap::records::MessageHeader;
use mcap::{McapError, WriteOptions};

use super::reader::Item;
use super::verbatim::VerbatimWriter;
use crate::config::Compression;

const LIBRARY: &str = concat!("harl ", env!("CARGO_PKG_VERSION"));

fn io(e: std::io::Error) -> McapError {
    McapError::Io(e)
}

/// One of harl's output channels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum OutputChannel {
    /// `/harl/reward`, harl.v1.RewardLabel.
    Reward,
    /// `/harl/semantic`, foxglove.RawImage.
    Semantic,
    /// `/harl/annotations`, foxglove.ImageAnnotations.
    Annotations,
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

/// How input chunks reach the output.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ChunkCopy {
    /// Every input message re-written into new chunks (the mcap crate's writer).
    Rewrite,
    /// Input chunks copied as stored, harl's messages in chunks of their own
    /// ([`VerbatimWriter`]); the reader must hand out raw chunks.
    Verbatim {
        /// harl's chunks' compression.
        compression: Compression,
        /// Its level.
        level: u32,
        /// Their size.
        chunk_size: u64,
    },
}

/// Writes the output log.
pub struct LogWriter<W: Write + Seek> {
    pending: Option<(W, WriteOptions)>,
    writer: Option<mcap::Writer<W>>,
    verbatim: Option<VerbatimWriter<W>>,
    sidecar: bool,
    specs: Vec<(OutputChannel, ChannelSpec)>,
    channels: BTreeMap<OutputChannel, u16>,
    schema_ids: BTreeSet<u16>,
    channel_ids: BTreeSet<u16>,
    dropped: HashSet<u16>,
    /// Topics of harl's outputs not written this run, dropped from the input as well.
    stale: Vec<String>,
    sequence: u32,
}

impl<W: Write + Seek> LogWriter<W> {
    /// A writer to `out`. With `sidecar`, input records are not copied (and `copy` does
    /// not matter). `specs` are the output channels that may be written.
    pub fn new(
        out: W,
        options: WriteOptions,
        sidecar: bool,
        copy: ChunkCopy,
        specs: Vec<(OutputChannel, ChannelSpec)>,
    ) -> Self {
        let (pending, verbatim) = match copy {
            ChunkCopy::Verbatim {
                compression,
                level,
                chunk_size,
            } if !sidecar => (
                None,
                Some(VerbatimWriter::new(
                    out,
                    compression,
                    level,
                    chunk_size,
                    LIBRARY,
                )),
            ),
            _ => (Some((out, options)), None),
        };
        Self {
            pending,
            writer: None,
            verbatim,
            sidecar,
            specs,
            channels: BTreeMap::new(),
            schema_ids: BTreeSet::new(),
            channel_ids: BTreeSet::new(),
            dropped: HashSet::new(),
            stale: Vec::new(),
            sequence: 0,
        }
    }

    /// Also drops the input's channels on `topics` (harl's outputs this run does not
    /// write: a relabelled log must not keep an earlier run's maps or overlays).
    pub fn dropping(mut self, topics: Vec<String>) -> Self {
        self.stale = topics;
        self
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
        self.specs.iter().any(|(_, s)| s.topic == topic) || self.stale.iter().any(|t| t == topic)
    }

    /// Notes an input channel's id: taken, or (on one of harl's output topics, a log
    /// labelled before) dropped with its messages. Whether it is copied.
    fn admit_channel(&mut self, id: u16, topic: &str) -> bool {
        if self.is_output_topic(topic) {
            tracing::info!("dropping the input's earlier labels on {topic}");
            self.dropped.insert(id);
            return false;
        }
        self.channel_ids.insert(id);
        true
    }

    /// Copies one input record (nothing in sidecar mode but the header's presence).
    pub fn copy(&mut self, item: &Item) -> Result<(), McapError> {
        if self.verbatim.is_some() {
            return self.copy_verbatim(item);
        }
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
            Item::Schema { .. } | Item::Channel { .. } => self.define(item, false)?,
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
            Item::Chunk(_) => {
                return Err(io(std::io::Error::other(
                    "internal error: a raw chunk given to the re-writing writer",
                )));
            }
        }
        Ok(())
    }

    /// [`LogWriter::copy`] for the verbatim writer.
    fn copy_verbatim(&mut self, item: &Item) -> Result<(), McapError> {
        self.define(item, false)?;
        let Some(w) = self.verbatim.as_mut() else {
            return Ok(());
        };
        let written = match item {
            Item::Header { profile } => w.header(profile),
            Item::Schema { .. } | Item::Channel { .. } => Ok(()),
            Item::Message { header, data } => {
                if self.dropped.contains(&header.channel_id) {
                    Ok(())
                } else {
                    w.message(header, data)
                }
            }
            Item::Attachment { header, data } => w.attachment(
                header.log_time,
                header.create_time,
                &header.name,
                &header.media_type,
                data,
            ),
            Item::Metadata { name, metadata } if name != "harl" => w.metadata(name, metadata),
            Item::Metadata { .. } => Ok(()),
            Item::Chunk(chunk) => {
                for def in &chunk.defs {
                    self.define(def, true)?;
                }
                match self.verbatim.as_mut() {
                    Some(w) => w.raw_chunk(chunk, &self.dropped),
                    None => Ok(()),
                }
            }
        };
        written.map_err(io)
    }

    /// Registers a schema or channel and writes its record (the verbatim writer leaves
    /// out one that sits in a copied chunk); channels on harl's topics are dropped.
    fn define(&mut self, item: &Item, in_chunk: bool) -> Result<(), McapError> {
        match item {
            Item::Schema {
                id,
                name,
                encoding,
                data,
            } => {
                self.schema_ids.insert(*id);
                match self.verbatim.as_mut() {
                    Some(w) => w.schema(*id, name, encoding, data, in_chunk).map_err(io)?,
                    None => {
                        self.open("")?
                            .add_schema_with_id(*id, name, encoding, data)?;
                    }
                }
            }
            Item::Channel {
                id,
                schema_id,
                topic,
                message_encoding,
                metadata,
            } => {
                if !self.admit_channel(*id, topic) {
                    return Ok(());
                }
                match self.verbatim.as_mut() {
                    Some(w) => w
                        .channel(*id, *schema_id, topic, message_encoding, metadata, in_chunk)
                        .map_err(io)?,
                    None => {
                        self.open("")?.add_channel_with_id(
                            *id,
                            *schema_id,
                            topic,
                            message_encoding,
                            metadata,
                        )?;
                    }
                }
            }
            _ => {}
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
        self.channels.insert(which, channel_id);
        if let Some(w) = self.verbatim.as_mut() {
            let schema: Arc<[u8]> = Arc::from(spec.schema);
            w.schema(
                schema_id,
                spec.schema_name,
                spec.schema_encoding,
                &schema,
                false,
            )
            .map_err(io)?;
            w.channel(
                channel_id,
                schema_id,
                &spec.topic,
                spec.message_encoding,
                &BTreeMap::new(),
                false,
            )
            .map_err(io)?;
            return Ok(channel_id);
        }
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
        if let Some(w) = self.verbatim.as_mut() {
            return w.message(&header, data).map_err(io);
        }
        self.open("")?.write_to_known_channel(&header, data)
    }

    /// Writes the metadata record, the summary and the footer; hands back the output.
    pub fn finish(mut self, metadata: mcap::records::Metadata) -> Result<W, McapError> {
        if let Some(mut w) = self.verbatim.take() {
            w.metadata(&metadata.name, &metadata.metadata).map_err(io)?;
            tracing::debug!(
                "{} chunks copied verbatim, {} written anew",
                w.copied_chunks,
                w.rewritten_chunks
            );
            return w.finish().map_err(io);
        }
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
