//! Images: foxglove.CompressedImage (png, jpeg) and foxglove.RawImage (mono8, rgb8, bgr8),
//! recognised by their fields so that look-alike schemas work too; semantic maps from a
//! mono8 RawImage or a grey png, one class id per pixel.

use std::sync::Arc;

use prost_reflect::{Kind, MessageDescriptor};

use super::DecodeError;
use super::wire::{Fields, WireValue};
use crate::map::ClassMap;

/// Largest image side accepted.
const MAX_SIDE: u32 = 16_384;

pub use crate::bytes::SharedBytes;

/// An image as the log holds it.
#[derive(Debug, Clone, PartialEq)]
pub enum FrameImage {
    /// Compressed bytes and their format (`png`, `jpeg`).
    Compressed {
        /// `png` or `jpeg`.
        format: String,
        /// The compressed image.
        data: SharedBytes,
    },
    /// Uncompressed pixels, checked against the header.
    Raw {
        /// Width in pixels.
        width: u32,
        /// Height in pixels.
        height: u32,
        /// `mono8`, `rgb8` or `bgr8`.
        encoding: String,
        /// Bytes per row.
        step: u32,
        /// At least `step * (height - 1) + width * channels` bytes.
        data: SharedBytes,
    },
}

/// A camera frame: its time and image.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraFrame {
    /// The frame's log_time, ns.
    pub log_time: u64,
    /// The image.
    pub image: FrameImage,
}

/// Field numbers of an image message, from the log's schema.
#[derive(Debug, Clone, Copy)]
enum Layout {
    /// data + format.
    Compressed { data: u32, format: u32 },
    /// width, height, encoding, step, data.
    Raw {
        width: u32,
        height: u32,
        encoding: u32,
        step: Option<u32>,
        data: u32,
    },
}

/// Decodes image messages of one channel, reading the wire format directly.
#[derive(Debug, Clone)]
pub struct ImageDecoder {
    name: String,
    layout: Layout,
}

fn number_of(
    topic: &str,
    desc: &MessageDescriptor,
    name: &str,
    want: fn(&Kind) -> bool,
    what: &str,
) -> Result<u32, DecodeError> {
    let field = desc.get_field_by_name(name).ok_or_else(|| {
        DecodeError::channel(
            topic,
            format!("a field `{name}` in `{}`", desc.full_name()),
            "no such field",
        )
    })?;
    if field.is_list() || !want(&field.kind()) {
        return Err(DecodeError::channel(
            topic,
            format!("field `{name}` of `{}` to be {what}", desc.full_name()),
            format!("{:?}", field.kind()),
        ));
    }
    Ok(field.number())
}

fn is_bytes(k: &Kind) -> bool {
    matches!(k, Kind::Bytes)
}
fn is_string(k: &Kind) -> bool {
    matches!(k, Kind::String)
}
fn is_unsigned(k: &Kind) -> bool {
    matches!(
        k,
        Kind::Uint32 | Kind::Fixed32 | Kind::Uint64 | Kind::Fixed64 | Kind::Int32 | Kind::Int64
    )
}

impl ImageDecoder {
    /// Recognises the message type by its fields.
    pub fn new(topic: &str, desc: MessageDescriptor) -> Result<Self, DecodeError> {
        let has = |name: &str| desc.get_field_by_name(name).is_some();
        let layout = if has("width") && has("height") && has("encoding") && has("data") {
            Layout::Raw {
                width: number_of(topic, &desc, "width", is_unsigned, "an integer")?,
                height: number_of(topic, &desc, "height", is_unsigned, "an integer")?,
                encoding: number_of(topic, &desc, "encoding", is_string, "a string")?,
                step: if has("step") {
                    Some(number_of(topic, &desc, "step", is_unsigned, "an integer")?)
                } else {
                    None
                },
                data: number_of(topic, &desc, "data", is_bytes, "bytes")?,
            }
        } else if has("format") && has("data") {
            Layout::Compressed {
                data: number_of(topic, &desc, "data", is_bytes, "bytes")?,
                format: number_of(topic, &desc, "format", is_string, "a string")?,
            }
        } else {
            return Err(DecodeError::channel(
                topic,
                "foxglove.CompressedImage or foxglove.RawImage",
                format!("`{}`", desc.full_name()),
            ));
        };
        Ok(Self {
            name: desc.full_name().to_string(),
            layout,
        })
    }

    /// The last value of each wanted field (protobuf: the last one wins).
    fn fields<'a, const N: usize>(
        &self,
        topic: &str,
        log_time: u64,
        data: &'a [u8],
        numbers: [u32; N],
    ) -> Result<[Option<WireValue<'a>>; N], DecodeError> {
        let mut out = [None; N];
        for field in Fields::new(data) {
            let (number, value) = field.map_err(|e| {
                DecodeError::message(topic, log_time, format!("a `{}`", self.name), e.to_string())
            })?;
            if let Some(i) = numbers.iter().position(|&n| n == number) {
                out[i] = Some(value);
            }
        }
        Ok(out)
    }

    /// Decodes one image message and checks its size against its header.
    pub fn decode(
        &self,
        topic: &str,
        log_time: u64,
        data: &Arc<[u8]>,
    ) -> Result<FrameImage, DecodeError> {
        let text = |v: Option<WireValue<'_>>, field: &str| -> Result<String, DecodeError> {
            match v {
                None => Ok(String::new()),
                Some(WireValue::Bytes(b)) => {
                    std::str::from_utf8(b).map(str::to_string).map_err(|_| {
                        DecodeError::message(
                            topic,
                            log_time,
                            format!("`{field}` to be UTF-8"),
                            "invalid UTF-8",
                        )
                    })
                }
                Some(_) => Err(DecodeError::message(
                    topic,
                    log_time,
                    format!("`{field}` to be a string"),
                    "another wire type",
                )),
            }
        };
        let blob = |v: Option<WireValue<'_>>| -> Result<SharedBytes, DecodeError> {
            match v {
                None => Ok(SharedBytes::default()),
                Some(WireValue::Bytes(b)) => Ok(SharedBytes::of(data, b)),
                Some(_) => Err(DecodeError::message(
                    topic,
                    log_time,
                    "`data` to be bytes",
                    "another wire type",
                )),
            }
        };
        match self.layout {
            Layout::Compressed { data: d, format: f } => {
                let [d, f] = self.fields(topic, log_time, data, [d, f])?;
                compressed(topic, log_time, &text(f, "format")?, blob(d)?)
            }
            Layout::Raw {
                width,
                height,
                encoding,
                step,
                data: d,
            } => {
                let [w, h, e, s, d] = self.fields(
                    topic,
                    log_time,
                    data,
                    [width, height, encoding, step.unwrap_or(0), d],
                )?;
                let int = |v: Option<WireValue<'_>>| v.and_then(|v| v.as_u64()).unwrap_or(0);
                raw(
                    topic,
                    log_time,
                    [int(w), int(h), int(s)],
                    text(e, "encoding")?,
                    blob(d)?,
                )
            }
        }
    }
}

/// A compressed image of `format` (`png`, `jpeg`, `image/png`...; any case).
pub(super) fn compressed(
    topic: &str,
    log_time: u64,
    format: &str,
    data: SharedBytes,
) -> Result<FrameImage, DecodeError> {
    let format = format.to_ascii_lowercase();
    let format = match format.trim_start_matches("image/") {
        "png" => "png",
        "jpeg" | "jpg" => "jpeg",
        other => {
            return Err(DecodeError::message(
                topic,
                log_time,
                "image format png or jpeg",
                format!("`{other}`"),
            ));
        }
    };
    Ok(FrameImage::Compressed {
        format: format.to_string(),
        data,
    })
}

/// An uncompressed image, checked against its header: `[width, height, step]` (step 0:
/// rows packed).
pub(super) fn raw(
    topic: &str,
    log_time: u64,
    [width, height, step]: [u64; 3],
    encoding: String,
    pixels: SharedBytes,
) -> Result<FrameImage, DecodeError> {
    let channels = match encoding.as_str() {
        "mono8" | "8UC1" => 1,
        "rgb8" | "bgr8" => 3,
        other => {
            return Err(DecodeError::message(
                topic,
                log_time,
                "encoding mono8, rgb8 or bgr8",
                format!("`{other}`"),
            ));
        }
    };
    let side = u64::from(MAX_SIDE);
    if width == 0 || height == 0 || width > side || height > side {
        return Err(DecodeError::message(
            topic,
            log_time,
            format!("an image of 1 to {MAX_SIDE} pixels a side"),
            format!("{width}x{height}"),
        ));
    }
    let row = width * channels;
    let step = if step == 0 { row } else { step };
    let needed = step.saturating_mul(height - 1).saturating_add(row);
    if step < row || step > u64::from(u32::MAX) || (pixels.len() as u64) < needed {
        return Err(DecodeError::message(
            topic,
            log_time,
            format!("{needed} bytes for a {width}x{height} {encoding} image with step {step}"),
            format!("{} bytes", pixels.len()),
        ));
    }
    Ok(FrameImage::Raw {
        width: width as u32,
        height: height as u32,
        encoding,
        step: step as u32,
        data: pixels,
    })
}

/// The class-id map of a semantic image, brought to `size` x `size`.
pub fn class_map(
    topic: &str,
    log_time: u64,
    image: &FrameImage,
    size: usize,
) -> Result<ClassMap, DecodeError> {
    match image {
        FrameImage::Raw {
            width,
            height,
            encoding,
            step,
            data,
        } => {
            if encoding != "mono8" && encoding != "8UC1" {
                return Err(DecodeError::message(
                    topic,
                    log_time,
                    "a mono8 map of class ids",
                    format!("`{encoding}`"),
                ));
            }
            Ok(ClassMap::resized_shared(
                *width as usize,
                *height as usize,
                *step as usize,
                data,
                size,
            ))
        }
        FrameImage::Compressed { format, data } => {
            if format != "png" {
                return Err(DecodeError::message(
                    topic,
                    log_time,
                    "a png map of class ids",
                    format!("`{format}`"),
                ));
            }
            let decoded = image::load_from_memory_with_format(data, image::ImageFormat::Png)
                .map_err(|e| DecodeError::message(topic, log_time, "a valid png", e.to_string()))?;
            let color = decoded.color();
            let grey = match decoded {
                image::DynamicImage::ImageLuma8(g) => g,
                _ => {
                    return Err(DecodeError::message(
                        topic,
                        log_time,
                        "an 8-bit grey png of class ids",
                        format!("{color:?}"),
                    ));
                }
            };
            let (w, h) = grey.dimensions();
            Ok(ClassMap::resized(
                w as usize,
                h as usize,
                w as usize,
                grey.as_raw(),
                size,
            ))
        }
    }
}
