//! The verbatim writer: input chunks go to the output as they were stored (compressed
//! bytes, CRC and all), harl's own messages into chunks of their own (closed before each
//! input chunk, so labels stay near their frames in file order), and a summary
//! (schemas, channels, statistics, chunk, attachment and metadata indexes, summary
//! offsets) covers both. Message indexes are written after every chunk from where its
//! messages sit. Needs `Write` only: nothing is seeked, so the output can be a pipe.
//!
//! A chunk holding records that must not be copied (earlier labels on harl's topics) is
//! written anew without them, as is any message stored outside a chunk.

use std::collections::{BTreeMap, HashSet};
use std::io::Write;
use std::sync::Arc;

use mcap::records::MessageHeader;

use super::reader::RawChunk;
use super::records::{self, ChunkIndex, ChunkInfo, Statistics, op};
use crate::config::Compression;

struct SchemaRec {
    name: String,
    encoding: String,
    data: Arc<[u8]>,
}

struct ChannelRec {
    schema_id: u16,
    topic: String,
    message_encoding: String,
    metadata: BTreeMap<String, String>,
}

/// A chunk being filled with records harl writes.
#[derive(Default)]
struct Builder {
    records: Vec<u8>,
    index: BTreeMap<u16, Vec<(u64, u64)>>,
    times: Option<(u64, u64)>,
}

impl Builder {
    /// One whole record; a message's (channel, log time) goes into the index.
    fn push(&mut self, record: &[u8], message: Option<(u16, u64)>) {
        if let Some((channel, t)) = message {
            let offset = self.records.len() as u64;
            self.index.entry(channel).or_default().push((t, offset));
            self.times = Some(self.times.map_or((t, t), |(a, b)| (a.min(t), b.max(t))));
        }
        self.records.extend_from_slice(record);
    }

    fn message(&mut self, header: &MessageHeader, data: &[u8]) {
        let record = records::message(
            header.channel_id,
            header.sequence,
            header.log_time,
            header.publish_time,
            data,
        );
        self.push(&record, Some((header.channel_id, header.log_time)));
    }
}

/// Writes an MCAP log out of verbatim chunks and chunks of its own.
pub struct VerbatimWriter<W: Write> {
    out: W,
    pos: u64,
    crc: crc32fast::Hasher,
    compression: Compression,
    level: i32,
    chunk_size: usize,
    library: String,
    started: bool,
    schemas: BTreeMap<u16, SchemaRec>,
    channels: BTreeMap<u16, ChannelRec>,
    stats: Statistics,
    chunk_indexes: Vec<ChunkIndex>,
    attachment_indexes: Vec<Vec<u8>>,
    metadata_indexes: Vec<Vec<u8>>,
    builder: Builder,
    /// Chunks copied verbatim and written anew (for the report and tests).
    pub copied_chunks: u64,
    /// Chunks written anew because records had to be left out.
    pub rewritten_chunks: u64,
}

impl<W: Write> VerbatimWriter<W> {
    /// A writer to `out`; harl's chunks use `compression` at `level`, closed at
    /// `chunk_size` uncompressed bytes.
    pub fn new(
        out: W,
        compression: Compression,
        level: u32,
        chunk_size: u64,
        library: &str,
    ) -> Self {
        Self {
            out,
            pos: 0,
            crc: crc32fast::Hasher::new(),
            compression,
            level: i32::try_from(level).unwrap_or(3),
            chunk_size: usize::try_from(chunk_size).unwrap_or(usize::MAX),
            library: library.to_string(),
            started: false,
            schemas: BTreeMap::new(),
            channels: BTreeMap::new(),
            stats: Statistics::default(),
            chunk_indexes: Vec::new(),
            attachment_indexes: Vec::new(),
            metadata_indexes: Vec::new(),
            builder: Builder::default(),
            copied_chunks: 0,
            rewritten_chunks: 0,
        }
    }

    fn put(&mut self, bytes: &[u8]) -> std::io::Result<()> {
        self.out.write_all(bytes)?;
        self.crc.update(bytes);
        self.pos += bytes.len() as u64;
        Ok(())
    }

    /// Writes the magic and the header (once; later calls do nothing).
    pub fn header(&mut self, profile: &str) -> std::io::Result<()> {
        if self.started {
            return Ok(());
        }
        self.started = true;
        self.put(records::MAGIC)?;
        let header = records::header(profile, &self.library);
        self.put(&header)
    }

    /// A schema; written as a record of its own unless it came inside a chunk that is
    /// copied (it is in the summary either way).
    pub fn schema(
        &mut self,
        id: u16,
        name: &str,
        encoding: &str,
        data: &Arc<[u8]>,
        in_chunk: bool,
    ) -> std::io::Result<()> {
        self.header("")?;
        if !in_chunk {
            let r = records::schema(id, name, encoding, data);
            self.put(&r)?;
        }
        self.schemas.insert(
            id,
            SchemaRec {
                name: name.to_string(),
                encoding: encoding.to_string(),
                data: data.clone(),
            },
        );
        Ok(())
    }

    /// A channel, as [`VerbatimWriter::schema`].
    pub fn channel(
        &mut self,
        id: u16,
        schema_id: u16,
        topic: &str,
        message_encoding: &str,
        metadata: &BTreeMap<String, String>,
        in_chunk: bool,
    ) -> std::io::Result<()> {
        self.header("")?;
        if !in_chunk {
            let r = records::channel(id, schema_id, topic, message_encoding, metadata);
            self.put(&r)?;
        }
        self.channels.insert(
            id,
            ChannelRec {
                schema_id,
                topic: topic.to_string(),
                message_encoding: message_encoding.to_string(),
                metadata: metadata.clone(),
            },
        );
        Ok(())
    }

    fn count(&mut self, channel_id: u16, log_time: u64) {
        let s = &mut self.stats;
        s.message_start_time = if s.message_count == 0 {
            log_time
        } else {
            s.message_start_time.min(log_time)
        };
        s.message_end_time = s.message_end_time.max(log_time);
        s.message_count += 1;
        *s.channel_message_counts.entry(channel_id).or_insert(0) += 1;
    }

    /// A message into harl's current chunk (closed when full).
    pub fn message(&mut self, header: &MessageHeader, data: &[u8]) -> std::io::Result<()> {
        self.header("")?;
        self.count(header.channel_id, header.log_time);
        self.builder.message(header, data);
        if self.builder.records.len() >= self.chunk_size {
            self.close_chunk()?;
        }
        Ok(())
    }

    /// An input chunk: copied verbatim, or, when it holds messages of `dropped`
    /// channels, its other records written anew into harl's chunks. The schemas and
    /// channels inside it must have been given (with `in_chunk`) first.
    pub fn raw_chunk(&mut self, chunk: &RawChunk, dropped: &HashSet<u16>) -> std::io::Result<()> {
        self.header("")?;
        if chunk.messages.iter().any(|m| dropped.contains(&m.0)) {
            return self.rewrite(chunk, dropped);
        }
        // harl's messages so far go out first, in a chunk of their own: a reader going
        // through the file in order (pairing each frame with its label) then finds a
        // label at most one input chunk after the chunk of its frame (the pipeline's
        // merge decides which messages come before this chunk).
        self.close_chunk()?;
        let start = self.pos;
        let mut head = vec![op::CHUNK];
        head.extend_from_slice(&(chunk.record.len() as u64).to_le_bytes());
        self.put(&head)?;
        self.out.write_all(&chunk.record)?;
        self.crc.update(&chunk.record);
        self.pos += chunk.record.len() as u64;
        let mut index: BTreeMap<u16, Vec<(u64, u64)>> = BTreeMap::new();
        for &(channel, log_time, offset) in &chunk.messages {
            index.entry(channel).or_default().push((log_time, offset));
            self.count(channel, log_time);
        }
        self.indexes(start, chunk.info.clone(), &index)?;
        self.copied_chunks += 1;
        Ok(())
    }

    /// The records of `chunk` but the messages on `dropped` channels (and those
    /// channels), into harl's chunks.
    fn rewrite(&mut self, chunk: &RawChunk, dropped: &HashSet<u16>) -> std::io::Result<()> {
        // Closed before and after: the schemas and channels it holds must come before
        // the messages of later chunks that use them.
        self.close_chunk()?;
        let bad = |what: String| std::io::Error::new(std::io::ErrorKind::InvalidData, what);
        // The stored records follow the fixed fields, the compression string and the
        // records' u64 length.
        let skip = 28 + 4 + chunk.info.compression.len() + 8;
        let compressed = chunk.record.get(skip..).unwrap_or_default();
        let size = usize::try_from(chunk.info.uncompressed_size).unwrap_or(usize::MAX);
        let mut r = Vec::new();
        super::reader::decompress(&chunk.info.compression, compressed, size, &mut r)
            .map_err(bad)?;
        for walked in records::walk(&r) {
            let (_, opcode, record, body) = walked.map_err(bad)?;
            let id = body.get(..2).map(|b| u16::from_le_bytes([b[0], b[1]]));
            match (opcode, id) {
                (op::CHANNEL | op::MESSAGE, Some(id)) if dropped.contains(&id) => {}
                (op::MESSAGE, Some(channel)) if body.len() >= 22 => {
                    let t = u64::from_le_bytes(body[6..14].try_into().unwrap_or_default());
                    self.count(channel, t);
                    self.builder.push(record, Some((channel, t)));
                }
                _ => self.builder.push(record, None),
            }
        }
        self.close_chunk()?;
        self.rewritten_chunks += 1;
        Ok(())
    }

    /// Writes the message index records after the chunk at `start` and notes the chunk.
    fn indexes(
        &mut self,
        start: u64,
        info: ChunkInfo,
        index: &BTreeMap<u16, Vec<(u64, u64)>>,
    ) -> std::io::Result<()> {
        let chunk_length = self.pos - start;
        let index_start = self.pos;
        let mut offsets = BTreeMap::new();
        for (channel, entries) in index {
            offsets.insert(*channel, self.pos);
            let r = records::message_index(*channel, entries);
            self.put(&r)?;
        }
        self.chunk_indexes.push(ChunkIndex {
            info,
            chunk_start_offset: start,
            chunk_length,
            message_index_offsets: offsets,
            message_index_length: self.pos - index_start,
        });
        Ok(())
    }

    /// Compresses and writes harl's current chunk, if it holds anything.
    fn close_chunk(&mut self) -> std::io::Result<()> {
        if self.builder.records.is_empty() {
            return Ok(());
        }
        let b = std::mem::take(&mut self.builder);
        let (compression, stored) = match self.compression {
            Compression::Zstd => ("zstd", zstd::bulk::compress(&b.records, self.level)?),
            Compression::Lz4 => {
                let mut e = lz4::EncoderBuilder::new().build(Vec::new())?;
                e.write_all(&b.records)?;
                let (v, r) = e.finish();
                r?;
                ("lz4", v)
            }
            Compression::None => ("", b.records.clone()),
        };
        let (t0, t1) = b.times.unwrap_or((0, 0));
        let info = ChunkInfo {
            message_start_time: t0,
            message_end_time: t1,
            uncompressed_size: b.records.len() as u64,
            uncompressed_crc: crc32fast::hash(&b.records),
            compression: compression.to_string(),
            compressed_size: stored.len() as u64,
        };
        let start = self.pos;
        let r = records::chunk(&info, &stored);
        self.put(&r)?;
        self.indexes(start, info, &b.index)
    }

    /// An attachment record (and its index).
    pub fn attachment(
        &mut self,
        log_time: u64,
        create_time: u64,
        name: &str,
        media_type: &str,
        data: &[u8],
    ) -> std::io::Result<()> {
        self.header("")?;
        let start = self.pos;
        let r = records::attachment(log_time, create_time, name, media_type, data);
        self.put(&r)?;
        self.attachment_indexes.push(records::attachment_index(
            start,
            r.len() as u64,
            log_time,
            create_time,
            data.len() as u64,
            name,
            media_type,
        ));
        self.stats.attachment_count += 1;
        Ok(())
    }

    /// A metadata record (and its index).
    pub fn metadata(
        &mut self,
        name: &str,
        metadata: &BTreeMap<String, String>,
    ) -> std::io::Result<()> {
        self.header("")?;
        let start = self.pos;
        let r = records::metadata(name, metadata);
        self.put(&r)?;
        self.metadata_indexes
            .push(records::metadata_index(start, r.len() as u64, name));
        self.stats.metadata_count += 1;
        Ok(())
    }

    /// Closes the last chunk, writes data end, the summary, the footer and the magic;
    /// hands back the output.
    pub fn finish(mut self) -> std::io::Result<W> {
        self.header("")?;
        self.close_chunk()?;
        let crc = self.crc.clone().finalize();
        let end = records::data_end(crc);
        self.put(&end)?;

        let summary_start = self.pos;
        let mut summary = Vec::new();
        let mut offsets = Vec::new();
        let mut group = |summary: &mut Vec<u8>, opcode: u8, records: Vec<Vec<u8>>| {
            if records.is_empty() {
                return;
            }
            let start = summary_start + summary.len() as u64;
            for r in records {
                summary.extend_from_slice(&r);
            }
            let len = summary_start + summary.len() as u64 - start;
            offsets.push(records::summary_offset(opcode, start, len));
        };
        let schemas = self
            .schemas
            .iter()
            .map(|(id, s)| records::schema(*id, &s.name, &s.encoding, &s.data))
            .collect();
        group(&mut summary, op::SCHEMA, schemas);
        let channels = self
            .channels
            .iter()
            .map(|(id, c)| {
                records::channel(*id, c.schema_id, &c.topic, &c.message_encoding, &c.metadata)
            })
            .collect();
        group(&mut summary, op::CHANNEL, channels);
        self.stats.schema_count = u16::try_from(self.schemas.len()).unwrap_or(u16::MAX);
        self.stats.channel_count = self.channels.len() as u32;
        self.stats.chunk_count = self.chunk_indexes.len() as u32;
        group(
            &mut summary,
            op::STATISTICS,
            vec![records::statistics(&self.stats)],
        );
        let chunks = self
            .chunk_indexes
            .iter()
            .map(records::chunk_index)
            .collect();
        group(&mut summary, op::CHUNK_INDEX, chunks);
        group(
            &mut summary,
            op::ATTACHMENT_INDEX,
            std::mem::take(&mut self.attachment_indexes),
        );
        group(
            &mut summary,
            op::METADATA_INDEX,
            std::mem::take(&mut self.metadata_indexes),
        );
        let summary_offset_start = summary_start + summary.len() as u64;
        for o in offsets {
            summary.extend_from_slice(&o);
        }
        summary.extend_from_slice(&records::footer_head(summary_start, summary_offset_start));
        let summary_crc = crc32fast::hash(&summary);
        summary.extend_from_slice(&summary_crc.to_le_bytes());
        summary.extend_from_slice(records::MAGIC);
        self.out.write_all(&summary)?;
        self.out.flush()?;
        Ok(self.out)
    }
}
