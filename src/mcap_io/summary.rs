//! The summary section of a seekable log, read without touching the data section: the
//! channels and message counts known up front (for the progress bar's total and an early
//! missing-channel check). A log without a summary, or a pipe, simply has none.

use std::collections::BTreeMap;
use std::io::{Read, Seek, SeekFrom};

use mcap::records::Record;

/// Footer record (opcode, length, three fields) and the end magic.
const FOOTER_AND_MAGIC: u64 = 1 + 8 + 8 + 8 + 4 + 8;
/// Summaries larger than this are not read (the data is read anyway).
const SUMMARY_LIMIT: u64 = 64 << 20;

/// What the summary section tells before reading the data.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Summary {
    /// Channel id to topic.
    pub topics: BTreeMap<u16, String>,
    /// Messages per channel id.
    pub message_counts: BTreeMap<u16, u64>,
    /// First and last message log_time, ns.
    pub time_range: Option<(u64, u64)>,
    /// Metadata records: name, offset and length of the record.
    pub metadata_indexes: Vec<(String, u64, u64)>,
}

impl Summary {
    /// Messages on `topic`, if the summary counts them.
    pub fn count_on(&self, topic: &str) -> Option<u64> {
        let ids: Vec<u16> = self
            .topics
            .iter()
            .filter(|(_, t)| t.as_str() == topic)
            .map(|(id, _)| *id)
            .collect();
        if ids.is_empty() || self.message_counts.is_empty() {
            return None;
        }
        Some(
            ids.iter()
                .filter_map(|id| self.message_counts.get(id))
                .sum(),
        )
    }

    /// Whether the summary lists a channel on `topic`.
    pub fn has_topic(&self, topic: &str) -> bool {
        self.topics.values().any(|t| t == topic)
    }
}

/// Reads the summary section of a seekable log, then seeks back to the start.
/// `Ok(None)` when the log has no usable summary.
pub fn read_summary<F: Read + Seek>(file: &mut F) -> std::io::Result<Option<Summary>> {
    let len = file.seek(SeekFrom::End(0))?;
    let summary = read_at_end(file, len);
    file.seek(SeekFrom::Start(0))?;
    Ok(summary.ok().flatten())
}

/// The key-value pairs of the metadata record at `offset` (`length` bytes, as its index
/// says), or `Ok(None)` when the bytes there are not one.
pub fn read_metadata<F: Read + Seek>(
    file: &mut F,
    offset: u64,
    length: u64,
) -> std::io::Result<Option<BTreeMap<String, String>>> {
    if !(9..=SUMMARY_LIMIT).contains(&length) {
        return Ok(None);
    }
    file.seek(SeekFrom::Start(offset))?;
    let mut record = vec![0u8; length as usize];
    file.read_exact(&mut record)?;
    let body = &record[9..];
    if super::lengths::check(record[0], body).is_err() {
        return Ok(None);
    }
    Ok(match mcap::parse_record(record[0], body) {
        Ok(Record::Metadata(m)) => Some(m.metadata),
        _ => None,
    })
}

fn read_at_end<F: Read + Seek>(file: &mut F, len: u64) -> std::io::Result<Option<Summary>> {
    if len < 8 + FOOTER_AND_MAGIC {
        return Ok(None);
    }
    let footer_start = len - FOOTER_AND_MAGIC;
    file.seek(SeekFrom::Start(footer_start))?;
    let mut tail = [0u8; FOOTER_AND_MAGIC as usize];
    file.read_exact(&mut tail)?;
    if tail[0] != mcap::records::op::FOOTER || &tail[29..] != mcap::MAGIC {
        return Ok(None);
    }
    let summary_start = u64::from_le_bytes(tail[9..17].try_into().unwrap_or_default());
    if summary_start == 0
        || summary_start >= footer_start
        || footer_start - summary_start > SUMMARY_LIMIT
    {
        return Ok(None);
    }
    file.seek(SeekFrom::Start(summary_start))?;
    let mut section = vec![0u8; (footer_start - summary_start) as usize];
    file.read_exact(&mut section)?;

    let mut out = Summary::default();
    let mut rest = section.as_slice();
    while rest.len() >= 9 {
        let opcode = rest[0];
        let body_len = u64::from_le_bytes(rest[1..9].try_into().unwrap_or_default());
        let Some(body) = usize::try_from(body_len)
            .ok()
            .and_then(|n| rest.get(9..9 + n))
        else {
            return Ok(None);
        };
        if super::lengths::check(opcode, body).is_err() {
            return Ok(None);
        }
        match mcap::parse_record(opcode, body) {
            Ok(Record::Channel(c)) => {
                out.topics.insert(c.id, c.topic);
            }
            Ok(Record::MetadataIndex(m)) => {
                out.metadata_indexes.push((m.name, m.offset, m.length));
            }
            Ok(Record::Statistics(s)) => {
                out.message_counts = s.channel_message_counts;
                if s.message_count > 0 {
                    out.time_range = Some((s.message_start_time, s.message_end_time));
                }
            }
            Ok(_) => {}
            Err(_) => return Ok(None),
        }
        rest = &rest[9 + body.len()..];
    }
    Ok(Some(out))
}
