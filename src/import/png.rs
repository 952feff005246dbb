//! A structural check of a png file that harl passes through without decoding (camera
//! frames go into the log as they are): the signature, an IHDR first, every chunk
//! inside the file, at least one IDAT, and an IEND at the very end. This catches a
//! truncated, empty or non-png file for the cost of walking the chunk headers; damage
//! inside the compressed pixel data is found only by a decoder (`harl label --model`).
//! Chunk CRCs are not checked.

/// The png signature.
const SIGNATURE: [u8; 8] = [0x89, b'P', b'N', b'G', b'\r', b'\n', 0x1a, b'\n'];

/// What the IHDR chunk says.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Header {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Bits per sample.
    pub bit_depth: u8,
    /// 0 grey, 2 RGB, 3 palette, 4 grey + alpha, 6 RGBA.
    pub colour_type: u8,
}

/// What is wrong with a png file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Problem {
    /// What was expected.
    pub expected: &'static str,
    /// What was found.
    pub found: String,
}

fn problem(expected: &'static str, found: impl Into<String>) -> Problem {
    Problem {
        expected,
        found: found.into(),
    }
}

fn be32(b: &[u8]) -> u32 {
    u32::from_be_bytes([b[0], b[1], b[2], b[3]])
}

/// Checks `bytes` is a whole png file and returns its header.
pub fn check(bytes: &[u8]) -> Result<Header, Problem> {
    if bytes.len() < SIGNATURE.len() || bytes[..8] != SIGNATURE {
        let shown = bytes.len().min(8);
        return Err(problem(
            "a png file (signature 89 50 4e 47 0d 0a 1a 0a)",
            if bytes.is_empty() {
                "an empty file".to_string()
            } else {
                format!("{:02x?} ({} bytes)", &bytes[..shown], bytes.len())
            },
        ));
    }
    let mut at = SIGNATURE.len();
    let mut header = None;
    let mut idat = false;
    loop {
        // length (4), type (4), data (length), crc (4)
        if bytes.len() - at < 12 {
            return Err(problem(
                "a whole png file ending in an IEND chunk",
                format!("a file cut off at byte {} of a chunk header", bytes.len()),
            ));
        }
        let length = be32(&bytes[at..]) as usize;
        let kind = &bytes[at + 4..at + 8];
        let end = at
            .checked_add(12)
            .and_then(|v| v.checked_add(length))
            .filter(|&v| v <= bytes.len())
            .ok_or_else(|| {
                problem(
                    "a whole png file ending in an IEND chunk",
                    format!(
                        "chunk {} at byte {at}, {length} bytes long, running past the end of the file ({} bytes)",
                        String::from_utf8_lossy(kind),
                        bytes.len()
                    ),
                )
            })?;
        let data = &bytes[at + 8..at + 8 + length];
        match kind {
            b"IHDR" if header.is_none() && at == SIGNATURE.len() && length == 13 => {
                header = Some(Header {
                    width: be32(data),
                    height: be32(&data[4..]),
                    bit_depth: data[8],
                    colour_type: data[9],
                });
            }
            _ if header.is_none() => {
                return Err(problem(
                    "an IHDR chunk of 13 bytes first",
                    format!("{} of {length} bytes", String::from_utf8_lossy(kind)),
                ));
            }
            b"IDAT" => idat = true,
            b"IEND" => {
                if !idat {
                    return Err(problem("image data (IDAT) before IEND", "none"));
                }
                if end != bytes.len() {
                    return Err(problem(
                        "IEND at the end of the file",
                        format!("{} bytes after it", bytes.len() - end),
                    ));
                }
                break;
            }
            _ => {}
        }
        at = end;
    }
    let header = header.ok_or_else(|| problem("an IHDR chunk", "none"))?;
    if header.width == 0 || header.height == 0 {
        return Err(problem(
            "a non-empty image",
            format!("{}x{}", header.width, header.height),
        ));
    }
    Ok(header)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn chunk(kind: &[u8; 4], data: &[u8]) -> Vec<u8> {
        let mut out = (data.len() as u32).to_be_bytes().to_vec();
        out.extend_from_slice(kind);
        out.extend_from_slice(data);
        out.extend_from_slice(&[0; 4]); // crc: not checked
        out
    }

    fn file(width: u32, height: u32) -> Vec<u8> {
        let mut ihdr = width.to_be_bytes().to_vec();
        ihdr.extend_from_slice(&height.to_be_bytes());
        ihdr.extend_from_slice(&[8, 2, 0, 0, 0]);
        let mut out = SIGNATURE.to_vec();
        out.extend(chunk(b"IHDR", &ihdr));
        out.extend(chunk(b"IDAT", &[1, 2, 3]));
        out.extend(chunk(b"IEND", &[]));
        out
    }

    #[test]
    fn whole_file_gives_its_header() {
        let h = check(&file(192, 120)).expect("valid");
        assert_eq!(
            (h.width, h.height, h.bit_depth, h.colour_type),
            (192, 120, 8, 2)
        );
    }

    #[test]
    fn real_encoder_output_passes() {
        use image::ImageEncoder as _;
        let mut out = Vec::new();
        image::codecs::png::PngEncoder::new(&mut out)
            .write_image(&[0u8; 4 * 3 * 3], 4, 3, image::ExtendedColorType::Rgb8)
            .expect("encode");
        assert_eq!(check(&out).map(|h| (h.width, h.height)), Ok((4, 3)));
    }

    #[test]
    fn truncation_anywhere_is_found() {
        let whole = file(4, 4);
        for cut in 0..whole.len() {
            assert!(check(&whole[..cut]).is_err(), "cut at {cut} passed");
        }
    }

    #[test]
    fn not_a_png_and_trailing_bytes_are_named() {
        let e = check(b"GIF89a....").unwrap_err();
        assert!(e.expected.contains("signature"), "{e:?}");
        let mut long = file(4, 4);
        long.extend_from_slice(b"junk");
        assert_eq!(check(&long).unwrap_err().found, "4 bytes after it");
        assert_eq!(check(&[]).unwrap_err().found, "an empty file");
    }

    #[test]
    fn ihdr_must_come_first_and_idat_before_iend() {
        let mut out = SIGNATURE.to_vec();
        out.extend(chunk(b"IDAT", &[1]));
        assert!(check(&out).unwrap_err().expected.contains("IHDR"));
        let mut ihdr = 4u32.to_be_bytes().to_vec();
        ihdr.extend_from_slice(&4u32.to_be_bytes());
        ihdr.extend_from_slice(&[8, 2, 0, 0, 0]);
        let mut out = SIGNATURE.to_vec();
        out.extend(chunk(b"IHDR", &ihdr));
        out.extend(chunk(b"IEND", &[]));
        assert!(check(&out).unwrap_err().expected.contains("IDAT"));
    }

    #[test]
    fn zero_size_is_refused() {
        assert!(check(&file(0, 5)).is_err());
    }
}
