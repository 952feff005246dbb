//! Streaming reader: records one after another from any `Read`, through the mcap crate's
//! sans-io linear reader. Memory scales with the record or chunk being read, never with
//! the log's length. Chunk CRCs are checked before any of a chunk's records is yielded.
//!
//! With [`RecordReader::with_raw_chunks`] the reader also hands out each chunk as it was
//! stored ([`RawChunk`]: compressed bytes, and where each message sits in it), after the
//! records inside it, so a writer can copy the chunk without compressing it again.

use std::collections::{BTreeMap, VecDeque};
use std::io::Read;
use std::sync::Arc;

use mcap::records::{AttachmentHeader, MessageHeader, Record};
use mcap::sans_io::linear_reader::{LinearReadEvent, LinearReader, LinearReaderOptions};

/// Records larger than this are refused rather than buffered.
const RECORD_LIMIT: usize = 1 << 30;

/// A record of the data section that harl uses or copies through, owning its bytes.
#[derive(Debug, Clone)]
pub enum Item {
    /// The header: profile and writing library.
    Header {
        /// The profile, for example `ros2`; copied to the output.
        profile: String,
    },
    /// A schema.
    Schema {
        /// Schema id.
        id: u16,
        /// Schema name, for example `foxglove.RawImage`.
        name: String,
        /// Schema encoding, for example `protobuf`.
        encoding: String,
        /// Schema data, for example a FileDescriptorSet.
        data: Arc<[u8]>,
    },
    /// A channel.
    Channel {
        /// Channel id.
        id: u16,
        /// Its schema's id (0: none).
        schema_id: u16,
        /// Topic.
        topic: String,
        /// Message encoding.
        message_encoding: String,
        /// Channel metadata.
        metadata: BTreeMap<String, String>,
    },
    /// A message.
    Message {
        /// Channel, sequence, log and publish time.
        header: MessageHeader,
        /// The serialized message, shared between the writer and the decoder.
        data: Arc<[u8]>,
    },
    /// An attachment.
    Attachment {
        /// Times, name and media type.
        header: AttachmentHeader,
        /// Its bytes.
        data: Vec<u8>,
    },
    /// A metadata record.
    Metadata {
        /// Its name.
        name: String,
        /// Its key-value pairs.
        metadata: BTreeMap<String, String>,
    },
    /// A chunk as stored (raw-chunk mode only), after the records inside it.
    Chunk(Box<RawChunk>),
}

/// A chunk record as it was read, with what a writer needs to index it and, should it
/// have to drop records from it, to write it anew.
#[derive(Debug, Clone)]
pub struct RawChunk {
    /// The chunk record's content (after opcode and length), byte for byte.
    pub record: Vec<u8>,
    /// Its fields.
    pub info: super::records::ChunkInfo,
    /// Each message inside: channel, log time, offset of its record in the chunk's
    /// uncompressed records.
    pub messages: Vec<(u16, u64, u64)>,
    /// The schemas and channels inside ([`Item::Schema`], [`Item::Channel`]).
    pub defs: Vec<Item>,
}

/// Why a log cannot be read further.
#[derive(Debug, thiserror::Error)]
pub enum ReadError {
    /// The source failed.
    #[error("read failed after {bytes} bytes: {source}")]
    Io {
        /// Bytes read before the failure.
        bytes: u64,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The bytes are not a valid MCAP log (truncated, corrupt, not MCAP).
    #[error("{what} (record {record}, after byte {bytes})")]
    Format {
        /// What is wrong, with the numbers the reader saw.
        what: String,
        /// Records read before it.
        record: u64,
        /// Bytes read before it.
        bytes: u64,
    },
}

impl ReadError {
    /// Records read before the error.
    pub fn records_read(&self) -> Option<u64> {
        match self {
            Self::Format { record, .. } => Some(*record),
            Self::Io { .. } => None,
        }
    }
}

fn describe(e: &mcap::McapError, records: u64) -> String {
    match e {
        mcap::McapError::UnexpectedEof if records == 0 => {
            "not an MCAP log: ended before the first record".to_string()
        }
        mcap::McapError::UnexpectedEof => {
            "truncated log: the file ends in the middle of a record".to_string()
        }
        mcap::McapError::BadMagic => "not an MCAP log: bad magic bytes".to_string(),
        other => format!("corrupt log: {other}"),
    }
}

/// Reads records from `R` one at a time.
pub struct RecordReader<R> {
    source: R,
    reader: LinearReader,
    bytes: u64,
    records: u64,
    in_summary: bool,
    done: bool,
    /// Raw-chunk mode: items of the chunk being handed out, then the chunk itself.
    raw: Option<VecDeque<Item>>,
    /// Whether the last item came from inside a chunk (raw-chunk mode).
    from_chunk: bool,
    /// Where chunks are decompressed (raw-chunk mode), kept from one to the next.
    scratch: Vec<u8>,
}

impl<R: Read> RecordReader<R> {
    /// A reader over a byte source positioned at the start of an MCAP log.
    pub fn new(source: R) -> Self {
        let options = LinearReaderOptions::default()
            .with_prevalidate_chunk_crcs(true)
            .with_validate_data_section_crc(true)
            .with_record_length_limit(RECORD_LIMIT);
        Self {
            source,
            reader: LinearReader::new_with_options(options),
            bytes: 0,
            records: 0,
            in_summary: false,
            done: false,
            raw: None,
            from_chunk: false,
            scratch: Vec::new(),
        }
    }

    /// A reader that also hands out every chunk as stored ([`Item::Chunk`]), after the
    /// schemas, channels and messages inside it ([`RecordReader::from_chunk`] tells
    /// those apart from records outside chunks).
    pub fn with_raw_chunks(source: R) -> Self {
        let options = LinearReaderOptions::default()
            .with_emit_chunks(true)
            .with_validate_data_section_crc(true)
            .with_record_length_limit(RECORD_LIMIT);
        Self {
            reader: LinearReader::new_with_options(options),
            raw: Some(VecDeque::new()),
            ..Self::new(source)
        }
    }

    /// Whether the item last returned was a record inside a chunk (raw-chunk mode; such
    /// records reach the writer as part of their [`Item::Chunk`]).
    pub fn from_chunk(&self) -> bool {
        self.from_chunk
    }

    /// Bytes read from the source so far.
    pub fn bytes_read(&self) -> u64 {
        self.bytes
    }

    /// The next data-section record harl keeps, or `None` at the end of the log.
    /// Index and summary records are skipped: the writer makes its own.
    pub fn next_item(&mut self) -> Result<Option<Item>, ReadError> {
        loop {
            if let Some(item) = self.raw.as_mut().and_then(VecDeque::pop_front) {
                self.from_chunk = !matches!(item, Item::Chunk(_));
                return Ok(Some(item));
            }
            self.from_chunk = false;
            if self.done {
                return Ok(None);
            }
            let Some(event) = self.reader.next_event() else {
                self.done = true;
                return Ok(None);
            };
            let event = event.map_err(|e| {
                self.done = true;
                ReadError::Format {
                    what: describe(&e, self.records),
                    record: self.records,
                    bytes: self.bytes,
                }
            })?;
            match event {
                LinearReadEvent::ReadRequest(need) => {
                    let buf = self.reader.insert(need.max(64 * 1024));
                    let n = loop {
                        match self.source.read(buf) {
                            Ok(n) => break n,
                            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
                            Err(source) => {
                                self.done = true;
                                return Err(ReadError::Io {
                                    bytes: self.bytes,
                                    source,
                                });
                            }
                        }
                    };
                    self.bytes += n as u64;
                    self.reader.notify_read(n);
                }
                LinearReadEvent::Record { opcode, data } => {
                    self.records += 1;
                    let record = super::lengths::check(opcode, data)
                        .and_then(|()| mcap::parse_record(opcode, data).map_err(|e| e.to_string()))
                        .map_err(|e| {
                            self.done = true;
                            ReadError::Format {
                                what: format!("corrupt log: record with opcode {opcode:#04x}: {e}"),
                                record: self.records,
                                bytes: self.bytes,
                            }
                        })?;
                    if let (
                        Record::Chunk {
                            header,
                            data: compressed,
                        },
                        true,
                    ) = (&record, self.raw.is_some())
                    {
                        if self.in_summary {
                            continue;
                        }
                        let opened = open_chunk(header, compressed, &mut self.scratch);
                        match opened {
                            Ok((items, mut chunk)) => {
                                chunk.record = data.to_vec();
                                if let Some(queue) = self.raw.as_mut() {
                                    queue.extend(items);
                                    queue.push_back(Item::Chunk(Box::new(chunk)));
                                }
                            }
                            Err(what) => {
                                self.done = true;
                                return Err(ReadError::Format {
                                    what: format!("corrupt log: chunk: {what}"),
                                    record: self.records,
                                    bytes: self.bytes,
                                });
                            }
                        }
                        continue;
                    }
                    if let Some(item) = keep(&mut self.in_summary, record) {
                        return Ok(Some(item));
                    }
                }
            }
        }
    }
}

/// Decompresses the records of a chunk stored with `compression` into `out` (cleared
/// first), which must come to `size` bytes.
pub(crate) fn decompress(
    compression: &str,
    compressed: &[u8],
    size: usize,
    out: &mut Vec<u8>,
) -> Result<(), String> {
    out.clear();
    match compression {
        "" => out.extend_from_slice(compressed),
        "zstd" => {
            out.reserve(size);
            zstd::bulk::Decompressor::new()
                .and_then(|mut d| d.decompress_to_buffer(compressed, out))
                .map_err(|e| format!("zstd: {e}"))?;
        }
        "lz4" => {
            out.reserve(size);
            let mut d = lz4::Decoder::new(compressed).map_err(|e| format!("lz4: {e}"))?;
            (&mut d)
                .take(size as u64 + 1)
                .read_to_end(out)
                .map_err(|e| format!("lz4: {e}"))?;
        }
        other => {
            return Err(format!(
                "compression `zstd`, `lz4` or none, found `{other}`"
            ));
        }
    }
    if out.len() != size {
        return Err(format!(
            "{size} bytes uncompressed as its header says, found {}",
            out.len()
        ));
    }
    Ok(())
}

/// Decompresses a chunk into `scratch`, checks its size and CRC, and reads the records
/// inside.
fn open_chunk(
    header: &mcap::records::ChunkHeader,
    compressed: &[u8],
    scratch: &mut Vec<u8>,
) -> Result<(Vec<Item>, RawChunk), String> {
    let size = usize::try_from(header.uncompressed_size)
        .ok()
        .filter(|&n| n <= RECORD_LIMIT)
        .ok_or_else(|| {
            format!(
                "{} bytes uncompressed, over the limit",
                header.uncompressed_size
            )
        })?;
    decompress(&header.compression, compressed, size, scratch)?;
    let records = &scratch[..];
    if header.uncompressed_crc != 0 {
        let crc = crc32fast::hash(records);
        if crc != header.uncompressed_crc {
            return Err(format!(
                "CRC {:08x} as its header says, found {crc:08x}",
                header.uncompressed_crc
            ));
        }
    }
    let mut items = Vec::new();
    let mut messages = Vec::new();
    let mut defs = Vec::new();
    let mut in_summary = false;
    for walked in super::records::walk(records) {
        let (pos, opcode, _, body) = walked?;
        let record = super::lengths::check(opcode, body)
            .and_then(|()| mcap::parse_record(opcode, body).map_err(|e| e.to_string()))
            .map_err(|e| {
                format!("record with opcode {opcode:#04x} at byte {pos} of its records: {e}")
            })?;
        match record {
            Record::Schema { .. } | Record::Channel(_) => {
                let item = keep(&mut in_summary, record);
                defs.extend(item.clone());
                items.extend(item);
            }
            Record::Message { header, data } => {
                messages.push((header.channel_id, header.log_time, pos as u64));
                items.push(Item::Message {
                    header,
                    data: Arc::from(data.as_ref()),
                });
            }
            other => {
                return Err(format!(
                    "schema, channel and message records inside, found opcode {:#04x}",
                    other.opcode()
                ));
            }
        }
    }
    let info = super::records::ChunkInfo {
        message_start_time: header.message_start_time,
        message_end_time: header.message_end_time,
        uncompressed_size: header.uncompressed_size,
        uncompressed_crc: header.uncompressed_crc,
        compression: header.compression.clone(),
        compressed_size: header.compressed_size,
    };
    let chunk = RawChunk {
        record: Vec::new(),
        info,
        messages,
        defs,
    };
    Ok((items, chunk))
}

/// Turns a parsed record into an owned item, or drops it.
fn keep(in_summary: &mut bool, record: Record<'_>) -> Option<Item> {
    match record {
        Record::DataEnd(_) => {
            *in_summary = true;
            None
        }
        // The summary repeats schemas, channels and metadata indexes: skip all of it.
        _ if *in_summary => None,
        Record::Header(h) => Some(Item::Header { profile: h.profile }),
        Record::Schema { header, data } => Some(Item::Schema {
            id: header.id,
            name: header.name,
            encoding: header.encoding,
            data: Arc::from(data.as_ref()),
        }),
        Record::Channel(c) => Some(Item::Channel {
            id: c.id,
            schema_id: c.schema_id,
            topic: c.topic,
            message_encoding: c.message_encoding,
            metadata: c.metadata,
        }),
        Record::Message { header, data } => Some(Item::Message {
            header,
            data: Arc::from(data.as_ref()),
        }),
        Record::Attachment { header, data, .. } => Some(Item::Attachment {
            header,
            data: data.into_owned(),
        }),
        Record::Metadata(m) => Some(Item::Metadata {
            name: m.name,
            metadata: m.metadata,
        }),
        Record::Unknown { opcode, .. } => {
            tracing::debug!("skipping private record with opcode {opcode:#04x}");
            None
        }
        _ => None,
    }
}
