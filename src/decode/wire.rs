//! A minimal protobuf wire-format reader for the hot path: the fields of an image
//! message as borrowed slices, so a 50 KB map or a camera frame is not copied to be
//! looked at. Field numbers come from the log's own schema (see [`super::image`]).

/// One field's value on the wire.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum WireValue<'a> {
    /// Wire type 0.
    Varint(u64),
    /// Wire type 1.
    Fixed64(u64),
    /// Wire type 2: bytes, strings, embedded messages, packed repeated fields.
    Bytes(&'a [u8]),
    /// Wire type 5.
    Fixed32(u32),
}

impl WireValue<'_> {
    /// An unsigned integer from a varint or fixed field.
    pub fn as_u64(&self) -> Option<u64> {
        match *self {
            Self::Varint(v) | Self::Fixed64(v) => Some(v),
            Self::Fixed32(v) => Some(u64::from(v)),
            Self::Bytes(_) => None,
        }
    }
}

/// Why bytes are not a protobuf message.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum WireError {
    /// The message ends inside a field.
    #[error("message ends inside field {field} (at byte {at})")]
    Truncated {
        /// The field being read (0 while reading a tag).
        field: u32,
        /// Offset of the field.
        at: usize,
    },
    /// A varint longer than 10 bytes.
    #[error("overlong varint at byte {at}")]
    Varint {
        /// Offset of the varint.
        at: usize,
    },
    /// A wire type harl does not read (groups) or that does not exist.
    #[error("wire type {wire_type} of field {field} at byte {at} is not supported")]
    WireType {
        /// The wire type found.
        wire_type: u8,
        /// The field.
        field: u32,
        /// Offset of the tag.
        at: usize,
    },
}

/// Iterates over the top-level fields of a message: (field number, value).
#[derive(Debug, Clone)]
pub struct Fields<'a> {
    buf: &'a [u8],
    at: usize,
    failed: bool,
}

impl<'a> Fields<'a> {
    /// The fields of the message in `buf`.
    pub fn new(buf: &'a [u8]) -> Self {
        Self {
            buf,
            at: 0,
            failed: false,
        }
    }

    fn varint(&mut self, field: u32) -> Result<u64, WireError> {
        let start = self.at;
        let mut value = 0u64;
        for shift in 0..10 {
            let Some(&b) = self.buf.get(self.at) else {
                return Err(WireError::Truncated { field, at: start });
            };
            self.at += 1;
            value |= u64::from(b & 0x7f) << (7 * shift);
            if b & 0x80 == 0 {
                return Ok(value);
            }
        }
        Err(WireError::Varint { at: start })
    }

    fn take(&mut self, n: usize, field: u32, start: usize) -> Result<&'a [u8], WireError> {
        let end = self
            .at
            .checked_add(n)
            .filter(|&e| e <= self.buf.len())
            .ok_or(WireError::Truncated { field, at: start })?;
        let slice = &self.buf[self.at..end];
        self.at = end;
        Ok(slice)
    }

    fn field(&mut self) -> Result<(u32, WireValue<'a>), WireError> {
        let start = self.at;
        let tag = self.varint(0)?;
        let field = (tag >> 3) as u32;
        let wire_type = (tag & 7) as u8;
        let value = match wire_type {
            0 => WireValue::Varint(self.varint(field)?),
            1 => {
                let b = self.take(8, field, start)?;
                WireValue::Fixed64(u64::from_le_bytes(b.try_into().unwrap_or_default()))
            }
            2 => {
                let len = self.varint(field)?;
                let len =
                    usize::try_from(len).map_err(|_| WireError::Truncated { field, at: start })?;
                WireValue::Bytes(self.take(len, field, start)?)
            }
            5 => {
                let b = self.take(4, field, start)?;
                WireValue::Fixed32(u32::from_le_bytes(b.try_into().unwrap_or_default()))
            }
            _ => {
                return Err(WireError::WireType {
                    wire_type,
                    field,
                    at: start,
                });
            }
        };
        if field == 0 {
            return Err(WireError::WireType {
                wire_type,
                field,
                at: start,
            });
        }
        Ok((field, value))
    }
}

impl<'a> Iterator for Fields<'a> {
    type Item = Result<(u32, WireValue<'a>), WireError>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.failed || self.at >= self.buf.len() {
            return None;
        }
        let item = self.field();
        self.failed = item.is_err();
        Some(item)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use prost::Message as _;

    #[test]
    fn reads_what_prost_writes() {
        let img = crate::proto::foxglove::RawImage {
            timestamp: Some(crate::proto::timestamp(5)),
            frame_id: "cam".into(),
            width: 300,
            height: 2,
            encoding: "mono8".into(),
            step: 300,
            data: vec![7; 600],
        };
        let bytes = img.encode_to_vec();
        let fields: Vec<_> = Fields::new(&bytes)
            .collect::<Result<_, _>>()
            .expect("valid");
        let get = |n: u32| fields.iter().rev().find(|(f, _)| *f == n).map(|(_, v)| *v);
        assert_eq!(get(2).and_then(|v| v.as_u64()), Some(300));
        assert_eq!(get(4), Some(WireValue::Bytes(b"mono8")));
        assert_eq!(get(6), Some(WireValue::Bytes(&[7u8; 600][..])));
        assert!(matches!(get(1), Some(WireValue::Bytes(_))));
    }

    #[test]
    fn rejects_truncation_and_bad_wire_types_without_panicking() {
        let img = crate::proto::foxglove::CompressedImage {
            data: vec![1; 100],
            format: "png".into(),
            ..Default::default()
        };
        let bytes = img.encode_to_vec();
        for cut in 0..bytes.len() {
            let _ = Fields::new(&bytes[..cut]).collect::<Vec<_>>();
        }
        assert!(Fields::new(&bytes[..bytes.len() - 1]).any(|f| f.is_err()));
        assert!(Fields::new(&[0x0b]).any(|f| f.is_err())); // wire type 3 (group)
        let mut overlong = vec![0x08];
        overlong.extend([0xff; 10]);
        overlong.push(0x01);
        assert!(Fields::new(&overlong).any(|f| f.is_err())); // a varint over 10 bytes
        assert!(Fields::new(&[0x12, 0xff, 0xff, 0xff, 0xff, 0x0f]).any(|f| f.is_err()));
        // Arbitrary bytes never panic.
        let mut x = 12345u64;
        for _ in 0..2000 {
            let buf: Vec<u8> = (0..(x % 40) as usize)
                .map(|_| {
                    x = x.wrapping_mul(6364136223846793005).wrapping_add(1);
                    (x >> 56) as u8
                })
                .collect();
            let _ = Fields::new(&buf).count();
        }
    }
}
