//! Length prefixes checked before a record is parsed. The `mcap` crate reserves what a
//! string's or array's length prefix claims before it reads the bytes, so a few bytes
//! claiming 4 GiB would make harl ask for 4 GiB. Every variable-length field of the
//! records harl parses is walked here and must fit inside its record (or its map).

use mcap::records::op;

/// The fields of a record, in order, as far as lengths go.
#[derive(Clone, Copy)]
enum Field {
    /// A fixed-size field of this many bytes.
    Fixed(usize),
    /// A u32 byte length, then that many bytes (strings, schema data, byte arrays).
    Len32,
    /// A u64 byte length, then that many bytes (chunk records, attachment data).
    Len64,
    /// A u32 byte length, then string -> string entries filling exactly that many bytes.
    StrMap,
}

use Field::{Fixed, Len32, Len64, StrMap};

/// The length-bearing layout of `opcode`, up to its last variable-length field.
fn layout(opcode: u8) -> &'static [Field] {
    match opcode {
        op::HEADER => &[Len32, Len32],
        op::SCHEMA => &[Fixed(2), Len32, Len32, Len32],
        op::CHANNEL => &[Fixed(4), Len32, Len32, StrMap],
        op::CHUNK => &[Fixed(28), Len32, Len64],
        op::MESSAGE_INDEX => &[Fixed(2), Len32],
        // The message index offsets map holds fixed-size entries: a plain byte length.
        op::CHUNK_INDEX => &[Fixed(32), Len32, Fixed(8), Len32],
        op::ATTACHMENT => &[Fixed(16), Len32, Len32, Len64],
        op::ATTACHMENT_INDEX => &[Fixed(40), Len32, Len32],
        op::STATISTICS => &[Fixed(42), Len32],
        op::METADATA => &[Len32, StrMap],
        op::METADATA_INDEX => &[Fixed(16), Len32],
        _ => &[],
    }
}

fn length(body: &[u8], at: usize, width: usize) -> Option<u64> {
    let bytes = body.get(at..at + width)?;
    let mut le = [0u8; 8];
    le[..width].copy_from_slice(bytes);
    Some(u64::from_le_bytes(le))
}

/// Skips one `width`-byte length prefix and what it claims; the end, or what is wrong.
fn skip(body: &[u8], at: usize, width: usize, end: usize) -> Result<usize, String> {
    let n = length(body, at, width)
        .filter(|_| at + width <= end)
        .ok_or_else(|| format!("a length field at byte {at} runs past the record"))?;
    let start = at + width;
    match usize::try_from(n).ok().and_then(|n| start.checked_add(n)) {
        Some(stop) if stop <= end => Ok(stop),
        _ => Err(format!(
            "a field at byte {at} claims {n} bytes, but only {} remain in the record",
            end - start
        )),
    }
}

/// Checks every length prefix of a record body against the bytes the record holds.
pub fn check(opcode: u8, body: &[u8]) -> Result<(), String> {
    let end = body.len();
    let mut at = 0usize;
    for field in layout(opcode) {
        at = match *field {
            Fixed(n) if at + n <= end => at + n,
            Fixed(_) => {
                return Err(format!(
                    "the record is {end} bytes, too short for its fields"
                ));
            }
            Len32 => skip(body, at, 4, end)?,
            Len64 => skip(body, at, 8, end)?,
            StrMap => {
                let stop = skip(body, at, 4, end)?;
                let mut entry = at + 4;
                while entry < stop {
                    entry = skip(body, entry, 4, stop)?;
                    entry = skip(body, entry, 4, stop)?;
                }
                stop
            }
        };
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn string(s: &str) -> Vec<u8> {
        let mut v = (s.len() as u32).to_le_bytes().to_vec();
        v.extend_from_slice(s.as_bytes());
        v
    }

    #[test]
    fn well_formed_records_pass_and_parse() {
        let header = [string("ros2"), string("harl")].concat();
        assert!(check(op::HEADER, &header).is_ok());
        assert!(mcap::parse_record(op::HEADER, &header).is_ok());
        let mut map = [string("k"), string("v"), string("k2"), string("")].concat();
        let mut channel = vec![1, 0, 2, 0];
        channel.extend(string("/camera/image"));
        channel.extend(string("protobuf"));
        channel.extend((map.len() as u32).to_le_bytes());
        channel.append(&mut map);
        assert!(check(op::CHANNEL, &channel).is_ok());
        assert!(mcap::parse_record(op::CHANNEL, &channel).is_ok());
        // Records without variable-length fields, and unknown opcodes, pass as they are.
        assert!(check(op::MESSAGE, &[0; 22]).is_ok());
        assert!(check(0x80, &[1, 2, 3]).is_ok());
    }

    #[test]
    fn a_length_larger_than_the_record_is_refused_before_parsing() {
        // A header whose profile claims 3.7 GB (a fuzzer's find).
        let mut header = 3_772_055_552u32.to_le_bytes().to_vec();
        header.extend_from_slice(b"ros2");
        let err = check(op::HEADER, &header).unwrap_err();
        assert!(err.contains("claims 3772055552 bytes"), "{err}");
        // A metadata map whose entry runs past the map's own length.
        let mut meta = string("harl");
        let entry = [string("key"), 100u32.to_le_bytes().to_vec()].concat();
        meta.extend((entry.len() as u32).to_le_bytes());
        meta.extend(entry);
        meta.extend([0u8; 100]);
        assert!(check(op::METADATA, &meta).is_err());
        // Too short for the fixed fields before a length.
        assert!(check(op::SCHEMA, &[1]).is_err());
        // An attachment claiming u64::MAX bytes of data.
        let mut att = vec![0u8; 16];
        att.extend(string("a.bin"));
        att.extend(string("application/octet-stream"));
        att.extend(u64::MAX.to_le_bytes());
        assert!(check(op::ATTACHMENT, &att).is_err());
    }
}
