//! Reading, checking and converting one frame at a time: the camera png passed through
//! unchanged, the label png turned into class ids. A reader thread runs [`reader`] and
//! hands frames over a bounded channel, so memory holds a few frames at most.

use std::path::Path;
use std::sync::mpsc::SyncSender;

use image::ImageDecoder as _;

use super::sequence::Frame;
use super::{MAX_SIDE, Plan};
use crate::import::classes::{ClassTable, Unknown};
use crate::import::{ImportError, class_map_image, compressed_image};

/// A frame read and converted, ready to write.
pub(super) struct Prepared {
    pub(super) t_ns: u64,
    pub(super) image: Vec<u8>,
    pub(super) semantic: Option<Vec<u8>>,
    pub(super) unknown: Unknown,
}

/// Reads, checks and converts one frame; `pixels` is a reused decode buffer.
fn prepare(
    frame: &Frame,
    plan: &Plan,
    frame_id: &str,
    pixels: &mut Vec<u8>,
    warned_size: &mut bool,
) -> Result<Prepared, ImportError> {
    let png =
        crate::storage::tree::read(&frame.png).map_err(|e| ImportError::read(&frame.png, e))?;
    let header = crate::import::png::check(&png)
        .map_err(|p| ImportError::invalid(&frame.png, "camera frame", p.expected, p.found))?;
    let calib = &plan.calibration;
    if (header.width, header.height) != (calib.width, calib.height) && !*warned_size {
        *warned_size = true;
        tracing::warn!(
            "{}: {}x{}, but {} gives the camera's Resolution as {}x{}: distances from the calibration will be off",
            frame.png.display(),
            header.width,
            header.height,
            calib.file.display(),
            calib.width,
            calib.height
        );
    }
    let mut unknown = Unknown::default();
    let semantic = match &frame.label {
        Some(label) => {
            let ids = class_ids(
                label,
                &plan.classes,
                (header.width, header.height),
                pixels,
                &mut unknown,
            )?;
            Some(class_map_image(
                frame.t_ns,
                frame_id,
                header.width,
                header.height,
                ids,
            ))
        }
        None => None,
    };
    Ok(Prepared {
        t_ns: frame.t_ns,
        image: compressed_image(frame.t_ns, frame_id, png),
        semantic,
        unknown,
    })
}

/// Decodes a label png (8-bit RGB, or RGBA with alpha ignored) to class ids.
fn class_ids(
    label: &Path,
    classes: &ClassTable,
    frame_size: (u32, u32),
    pixels: &mut Vec<u8>,
    unknown: &mut Unknown,
) -> Result<Vec<u8>, ImportError> {
    let bytes = crate::storage::tree::read(label).map_err(|e| ImportError::read(label, e))?;
    crate::import::png::check(&bytes)
        .map_err(|p| ImportError::invalid(label, "label image", p.expected, p.found))?;
    let bad =
        |e: image::ImageError| ImportError::invalid(label, "label image", "a readable png", e);
    let decoder = image::codecs::png::PngDecoder::new(std::io::Cursor::new(&bytes)).map_err(bad)?;
    let (w, h) = decoder.dimensions();
    if (w, h) != frame_size {
        return Err(ImportError::invalid(
            label,
            "label image",
            format!(
                "{}x{}, the size of its camera frame",
                frame_size.0, frame_size.1
            ),
            format!("{w}x{h}"),
        ));
    }
    let channels = match decoder.color_type() {
        image::ColorType::Rgb8 => 3,
        image::ColorType::Rgba8 => 4,
        other => {
            return Err(ImportError::invalid(
                label,
                "label image",
                "8-bit RGB or RGBA colours",
                format!("{other:?}"),
            ));
        }
    };
    if w > MAX_SIDE || h > MAX_SIDE {
        return Err(ImportError::invalid(
            label,
            "label image",
            format!("at most {MAX_SIDE} pixels a side"),
            format!("{w}x{h}"),
        ));
    }
    pixels.resize(w as usize * h as usize * channels, 0);
    decoder.read_image(pixels).map_err(bad)?;
    let mut ids = Vec::new();
    classes.convert(pixels, channels, &mut ids, unknown);
    Ok(ids)
}

pub(super) fn reader(plan: &Plan, frame_id: &str, tx: SyncSender<Result<Prepared, ImportError>>) {
    let mut pixels = Vec::new();
    let mut warned_size = false;
    for frame in &plan.frames {
        let prepared = prepare(frame, plan, frame_id, &mut pixels, &mut warned_size);
        let failed = prepared.is_err();
        if tx.send(prepared).is_err() || failed {
            return;
        }
    }
}
