//! Images: foxglove.CompressedImage (png, jpeg) and foxglove.RawImage (mono8, rgb8, bgr8),
//! recognised by their fields so that look-alike schemas work too; semantic maps from a
//! mono8 RawImage or a grey png, one class id per pixel.

use prost::bytes::Bytes;
use prost_reflect::{DynamicMessage, MessageDescriptor, Value};

use super::DecodeError;
use super::scalar::ProtoFields;
use crate::map::ClassMap;

/// Largest image side accepted.
const MAX_SIDE: u32 = 16_384;

/// An image as the log holds it.
#[derive(Debug, Clone, PartialEq)]
pub enum FrameImage {
    /// Compressed bytes and their format (`png`, `jpeg`).
    Compressed {
        /// `png` or `jpeg`.
        format: String,
        /// The compressed image.
        data: Bytes,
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
        data: Bytes,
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

/// Decodes image messages of one channel.
pub enum ImageDecoder {
    /// data + format.
    Compressed(ProtoFields),
    /// width, height, encoding, step, data.
    Raw(ProtoFields),
}

impl ImageDecoder {
    /// Recognises the message type by its fields.
    pub fn new(topic: &str, desc: MessageDescriptor) -> Result<Self, DecodeError> {
        let has = |name: &str| desc.get_field_by_name(name).is_some();
        if has("width") && has("height") && has("encoding") && has("data") {
            let fields = ProtoFields::new(
                topic,
                desc,
                &["width", "height", "encoding", "step", "data"],
            )?;
            Ok(Self::Raw(fields))
        } else if has("format") && has("data") {
            Ok(Self::Compressed(ProtoFields::new(
                topic,
                desc,
                &["format", "data"],
            )?))
        } else {
            Err(DecodeError::channel(
                topic,
                "foxglove.CompressedImage or foxglove.RawImage",
                format!("`{}`", desc.full_name()),
            ))
        }
    }

    /// Decodes one image message and checks its size against its header.
    pub fn decode(
        &self,
        topic: &str,
        log_time: u64,
        data: &[u8],
    ) -> Result<FrameImage, DecodeError> {
        match self {
            Self::Compressed(f) => {
                let msg = f.decode(topic, log_time, data)?;
                let format = string(&msg, &f.fields[0]).to_ascii_lowercase();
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
                    data: bytes(&msg, &f.fields[1]),
                })
            }
            Self::Raw(f) => {
                let msg = f.decode(topic, log_time, data)?;
                let number =
                    |i: usize| super::scalar::number(&msg, &f.fields[i]).unwrap_or(0.0) as u32;
                let (width, height, step) = (number(0), number(1), number(3));
                let encoding = string(&msg, &f.fields[2]);
                let pixels = bytes(&msg, &f.fields[4]);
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
                if width == 0 || height == 0 || width > MAX_SIDE || height > MAX_SIDE {
                    return Err(DecodeError::message(
                        topic,
                        log_time,
                        format!("an image of 1 to {MAX_SIDE} pixels a side"),
                        format!("{width}x{height}"),
                    ));
                }
                let row = width * channels;
                let step = if step == 0 { row } else { step };
                let needed = u64::from(step) * u64::from(height - 1) + u64::from(row);
                if step < row || (pixels.len() as u64) < needed {
                    return Err(DecodeError::message(
                        topic,
                        log_time,
                        format!(
                            "{needed} bytes for a {width}x{height} {encoding} image with step {step}"
                        ),
                        format!("{} bytes", pixels.len()),
                    ));
                }
                Ok(FrameImage::Raw {
                    width,
                    height,
                    encoding,
                    step,
                    data: pixels,
                })
            }
        }
    }
}

fn string(msg: &DynamicMessage, field: &prost_reflect::FieldDescriptor) -> String {
    match msg.get_field(field).as_ref() {
        Value::String(s) => s.clone(),
        _ => String::new(),
    }
}

fn bytes(msg: &DynamicMessage, field: &prost_reflect::FieldDescriptor) -> Bytes {
    match msg.get_field(field).as_ref() {
        Value::Bytes(b) => b.clone(),
        _ => Bytes::new(),
    }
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
            Ok(ClassMap::resized(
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
