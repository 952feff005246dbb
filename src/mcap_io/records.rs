//! MCAP records as bytes, written from the specification (mcap.dev/spec): each record is
//! an opcode byte, a little-endian u64 content length, then the content. Strings are a
//! u32 byte length and UTF-8; maps and arrays a u32 byte length and their entries; all
//! integers little endian. Only what the verbatim writer needs that the mcap crate's
//! writer does not offer: raw chunks, message and chunk indexes, and the summary.

use std::collections::BTreeMap;

/// Opcodes.
pub mod op {
    /// Header.
    pub const HEADER: u8 = 0x01;
    /// Footer.
    pub const FOOTER: u8 = 0x02;
    /// Schema.
    pub const SCHEMA: u8 = 0x03;
    /// Channel.
    pub const CHANNEL: u8 = 0x04;
    /// Message.
    pub const MESSAGE: u8 = 0x05;
    /// Chunk.
    pub const CHUNK: u8 = 0x06;
    /// Message index.
    pub const MESSAGE_INDEX: u8 = 0x07;
    /// Chunk index.
    pub const CHUNK_INDEX: u8 = 0x08;
    /// Attachment.
    pub const ATTACHMENT: u8 = 0x09;
    /// Attachment index.
    pub const ATTACHMENT_INDEX: u8 = 0x0A;
    /// Statistics.
    pub const STATISTICS: u8 = 0x0B;
    /// Metadata.
    pub const METADATA: u8 = 0x0C;
    /// Metadata index.
    pub const METADATA_INDEX: u8 = 0x0D;
    /// Summary offset.
    pub const SUMMARY_OFFSET: u8 = 0x0E;
    /// Data end.
    pub const DATA_END: u8 = 0x0F;
}

/// The magic bytes at both ends of a file.
pub const MAGIC: &[u8; 8] = b"\x89MCAP0\r\n";

/// Builds one record's content; [`Record::finish`] prefixes opcode and length.
#[derive(Debug, Default)]
pub struct Record {
    buf: Vec<u8>,
}

impl Record {
    /// An empty content.
    pub fn new() -> Self {
        Self::default()
    }

    /// A u8.
    pub fn u8(&mut self, v: u8) -> &mut Self {
        self.buf.push(v);
        self
    }

    /// A u16.
    pub fn u16(&mut self, v: u16) -> &mut Self {
        self.buf.extend_from_slice(&v.to_le_bytes());
        self
    }

    /// A u32.
    pub fn u32(&mut self, v: u32) -> &mut Self {
        self.buf.extend_from_slice(&v.to_le_bytes());
        self
    }

    /// A u64.
    pub fn u64(&mut self, v: u64) -> &mut Self {
        self.buf.extend_from_slice(&v.to_le_bytes());
        self
    }

    /// Bytes as they are (the rest of a record, or a prefixed field's body).
    pub fn raw(&mut self, v: &[u8]) -> &mut Self {
        self.buf.extend_from_slice(v);
        self
    }

    /// A string: u32 length, bytes.
    pub fn str(&mut self, v: &str) -> &mut Self {
        self.u32(len32(v.len())).raw(v.as_bytes())
    }

    /// Bytes with a u32 length.
    pub fn bytes32(&mut self, v: &[u8]) -> &mut Self {
        self.u32(len32(v.len())).raw(v)
    }

    /// Bytes with a u64 length.
    pub fn bytes64(&mut self, v: &[u8]) -> &mut Self {
        self.u64(v.len() as u64).raw(v)
    }

    /// A map of strings: u32 byte length, then key and value strings.
    pub fn str_map(&mut self, m: &BTreeMap<String, String>) -> &mut Self {
        let mut inner = Record::new();
        for (k, v) in m {
            inner.str(k).str(v);
        }
        self.bytes32(&inner.buf)
    }

    /// A map of u16 to u64 (channel ids to counts or offsets).
    pub fn id_map(&mut self, m: &BTreeMap<u16, u64>) -> &mut Self {
        let mut inner = Record::new();
        for (k, v) in m {
            inner.u16(*k).u64(*v);
        }
        self.bytes32(&inner.buf)
    }

    /// The record: opcode, content length, content.
    pub fn finish(&self, opcode: u8) -> Vec<u8> {
        let mut out = Vec::with_capacity(9 + self.buf.len());
        out.push(opcode);
        out.extend_from_slice(&(self.buf.len() as u64).to_le_bytes());
        out.extend_from_slice(&self.buf);
        out
    }
}

/// A length as the u32 the format stores; longer fields cannot occur in what harl writes
/// (strings and maps of its own, or copied from records that held them).
fn len32(n: usize) -> u32 {
    u32::try_from(n).unwrap_or(u32::MAX)
}

/// Header: profile, library.
pub fn header(profile: &str, library: &str) -> Vec<u8> {
    Record::new().str(profile).str(library).finish(op::HEADER)
}

/// Schema.
pub fn schema(id: u16, name: &str, encoding: &str, data: &[u8]) -> Vec<u8> {
    Record::new()
        .u16(id)
        .str(name)
        .str(encoding)
        .bytes32(data)
        .finish(op::SCHEMA)
}

/// Channel.
pub fn channel(
    id: u16,
    schema_id: u16,
    topic: &str,
    message_encoding: &str,
    metadata: &BTreeMap<String, String>,
) -> Vec<u8> {
    Record::new()
        .u16(id)
        .u16(schema_id)
        .str(topic)
        .str(message_encoding)
        .str_map(metadata)
        .finish(op::CHANNEL)
}

/// Message.
pub fn message(
    channel_id: u16,
    sequence: u32,
    log_time: u64,
    publish_time: u64,
    data: &[u8],
) -> Vec<u8> {
    Record::new()
        .u16(channel_id)
        .u32(sequence)
        .u64(log_time)
        .u64(publish_time)
        .raw(data)
        .finish(op::MESSAGE)
}

/// Chunk fields besides its records.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ChunkInfo {
    /// Earliest message log time in the chunk (0 when it has none).
    pub message_start_time: u64,
    /// Latest message log time.
    pub message_end_time: u64,
    /// Bytes of the records uncompressed.
    pub uncompressed_size: u64,
    /// CRC-32 of the uncompressed records (0: not computed).
    pub uncompressed_crc: u32,
    /// `zstd`, `lz4` or `` (none).
    pub compression: String,
    /// Bytes of the records as stored.
    pub compressed_size: u64,
}

/// Chunk, around records already compressed.
pub fn chunk(info: &ChunkInfo, records: &[u8]) -> Vec<u8> {
    Record::new()
        .u64(info.message_start_time)
        .u64(info.message_end_time)
        .u64(info.uncompressed_size)
        .u32(info.uncompressed_crc)
        .str(&info.compression)
        .bytes64(records)
        .finish(op::CHUNK)
}

/// Message index of one channel in the chunk before it: (log time, offset of the
/// message record in the uncompressed records).
pub fn message_index(channel_id: u16, entries: &[(u64, u64)]) -> Vec<u8> {
    let mut inner = Record::new();
    for (t, off) in entries {
        inner.u64(*t).u64(*off);
    }
    Record::new()
        .u16(channel_id)
        .bytes32(&inner.buf)
        .finish(op::MESSAGE_INDEX)
}

/// Where a chunk and its message indexes sit in the file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ChunkIndex {
    /// The chunk's fields.
    pub info: ChunkInfo,
    /// Offset of the chunk record.
    pub chunk_start_offset: u64,
    /// Length of the chunk record, opcode and length prefix included.
    pub chunk_length: u64,
    /// Offsets of the message index records by channel.
    pub message_index_offsets: BTreeMap<u16, u64>,
    /// Bytes of all message index records after the chunk.
    pub message_index_length: u64,
}

/// Chunk index.
pub fn chunk_index(c: &ChunkIndex) -> Vec<u8> {
    Record::new()
        .u64(c.info.message_start_time)
        .u64(c.info.message_end_time)
        .u64(c.chunk_start_offset)
        .u64(c.chunk_length)
        .id_map(&c.message_index_offsets)
        .u64(c.message_index_length)
        .str(&c.info.compression)
        .u64(c.info.compressed_size)
        .u64(c.info.uncompressed_size)
        .finish(op::CHUNK_INDEX)
}

/// Attachment (its CRC computed here).
pub fn attachment(
    log_time: u64,
    create_time: u64,
    name: &str,
    media_type: &str,
    data: &[u8],
) -> Vec<u8> {
    let mut r = Record::new();
    r.u64(log_time)
        .u64(create_time)
        .str(name)
        .str(media_type)
        .bytes64(data);
    let crc = crc32fast::hash(&r.buf);
    r.u32(crc).finish(op::ATTACHMENT)
}

/// Attachment index.
pub fn attachment_index(
    offset: u64,
    length: u64,
    log_time: u64,
    create_time: u64,
    data_size: u64,
    name: &str,
    media_type: &str,
) -> Vec<u8> {
    Record::new()
        .u64(offset)
        .u64(length)
        .u64(log_time)
        .u64(create_time)
        .u64(data_size)
        .str(name)
        .str(media_type)
        .finish(op::ATTACHMENT_INDEX)
}

/// Statistics.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Statistics {
    /// Messages.
    pub message_count: u64,
    /// Schemas.
    pub schema_count: u16,
    /// Channels.
    pub channel_count: u32,
    /// Attachments.
    pub attachment_count: u32,
    /// Metadata records.
    pub metadata_count: u32,
    /// Chunks.
    pub chunk_count: u32,
    /// Earliest message log time (0 with no messages).
    pub message_start_time: u64,
    /// Latest message log time.
    pub message_end_time: u64,
    /// Messages by channel.
    pub channel_message_counts: BTreeMap<u16, u64>,
}

/// Statistics record.
pub fn statistics(s: &Statistics) -> Vec<u8> {
    Record::new()
        .u64(s.message_count)
        .u16(s.schema_count)
        .u32(s.channel_count)
        .u32(s.attachment_count)
        .u32(s.metadata_count)
        .u32(s.chunk_count)
        .u64(s.message_start_time)
        .u64(s.message_end_time)
        .id_map(&s.channel_message_counts)
        .finish(op::STATISTICS)
}

/// Metadata.
pub fn metadata(name: &str, metadata: &BTreeMap<String, String>) -> Vec<u8> {
    Record::new()
        .str(name)
        .str_map(metadata)
        .finish(op::METADATA)
}

/// Metadata index.
pub fn metadata_index(offset: u64, length: u64, name: &str) -> Vec<u8> {
    Record::new()
        .u64(offset)
        .u64(length)
        .str(name)
        .finish(op::METADATA_INDEX)
}

/// Summary offset: where the group of records with `group_opcode` sits in the summary.
pub fn summary_offset(group_opcode: u8, group_start: u64, group_length: u64) -> Vec<u8> {
    Record::new()
        .u8(group_opcode)
        .u64(group_start)
        .u64(group_length)
        .finish(op::SUMMARY_OFFSET)
}

/// Data end.
pub fn data_end(data_section_crc: u32) -> Vec<u8> {
    Record::new().u32(data_section_crc).finish(op::DATA_END)
}

/// The footer's content up to (not including) the summary CRC: opcode, length (20), the
/// summary start and summary-offset start. The CRC covers the summary through these.
pub fn footer_head(summary_start: u64, summary_offset_start: u64) -> Vec<u8> {
    let mut out = vec![op::FOOTER];
    out.extend_from_slice(&20u64.to_le_bytes());
    out.extend_from_slice(&summary_start.to_le_bytes());
    out.extend_from_slice(&summary_offset_start.to_le_bytes());
    out
}

/// The records of a run of them (a chunk's records): each as (offset, opcode, the whole
/// record, its content); an error names the offset where a record header or content
/// runs past the end. Stops after the first error.
pub fn walk(bytes: &[u8]) -> Walk<'_> {
    Walk { bytes, pos: 0 }
}

/// See [`walk`].
pub struct Walk<'a> {
    bytes: &'a [u8],
    pos: usize,
}

impl<'a> Iterator for Walk<'a> {
    type Item = Result<(usize, u8, &'a [u8], &'a [u8]), String>;

    fn next(&mut self) -> Option<Self::Item> {
        let pos = self.pos;
        let rest = self.bytes.get(pos..).filter(|r| !r.is_empty())?;
        self.pos = self.bytes.len();
        if rest.len() < 9 {
            return Some(Err(format!(
                "a record header at byte {pos} of its records, found {} bytes",
                rest.len()
            )));
        }
        let len = u64::from_le_bytes(rest[1..9].try_into().unwrap_or_default());
        let Some(record) = usize::try_from(len)
            .ok()
            .and_then(|n| rest.get(..9usize.checked_add(n)?))
        else {
            return Some(Err(format!(
                "a record of {len} bytes at byte {pos} of its records, which end first"
            )));
        };
        self.pos = pos + record.len();
        Some(Ok((pos, rest[0], record, &record[9..])))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn records_walk_and_stop_at_what_runs_past_the_end() {
        let a = metadata("a", &BTreeMap::new());
        let b = data_end(7);
        let mut run = [a.clone(), b.clone()].concat();
        let got: Vec<_> = walk(&run).collect::<Result<_, _>>().expect("two records");
        assert_eq!(got.len(), 2);
        assert_eq!((got[0].0, got[0].1, got[0].2), (0, op::METADATA, &a[..]));
        assert_eq!(
            (got[1].0, got[1].1, got[1].3),
            (a.len(), op::DATA_END, &7u32.to_le_bytes()[..])
        );
        run.pop();
        let last = walk(&run).last().expect("an item");
        assert!(last.unwrap_err().contains(&format!("at byte {}", a.len())));
        let short = [op::HEADER, 1, 0];
        assert!(walk(&short).next().expect("one").is_err());
        assert_eq!(walk(&[]).count(), 0);
    }
}
