//! Streaming reader: records one after another from any `Read`, through the mcap crate's
//! sans-io linear reader. Memory scales with the record or chunk being read, never with
//! the log's length. Chunk CRCs are checked before any of a chunk's records is yielded.

use std::collections::BTreeMap;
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
        }
    }

    /// Bytes read from the source so far.
    pub fn bytes_read(&self) -> u64 {
        self.bytes
    }

    /// The next data-section record harl keeps, or `None` at the end of the log.
    /// Index and summary records are skipped: the writer makes its own.
    pub fn next_item(&mut self) -> Result<Option<Item>, ReadError> {
        if self.done {
            return Ok(None);
        }
        loop {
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
                    if let Some(item) = keep(&mut self.in_summary, record) {
                        return Ok(Some(item));
                    }
                }
            }
        }
    }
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
