//! Camera frame to model input: decode (png, jpeg, mono8, rgb8, bgr8), grey by luma
//! weights (ITU-R BT.601 by default), bilinear resize to the model's input size with
//! half-pixel centres, x / 255, then (x - mean) / std. And model output to map: the
//! per-pixel argmax, and softmax probabilities for the trainer's attention masks.

use crate::config::Model;
use crate::decode::FrameImage;
use crate::map::ClassMap;

/// A grey image, row-major, one byte a pixel.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Grey {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// `width * height` luma values.
    pub data: Vec<u8>,
}

/// Luma of one pixel with weights summing to 1, rounded to the nearest integer.
fn luma(r: u8, g: u8, b: u8, w: [f64; 3]) -> u8 {
    (w[0] * f64::from(r) + w[1] * f64::from(g) + w[2] * f64::from(b))
        .round()
        .clamp(0.0, 255.0) as u8
}

/// Decodes a camera frame to grey.
pub fn to_grey(image: &FrameImage, weights: [f64; 3]) -> Result<Grey, String> {
    match image {
        FrameImage::Raw {
            width,
            height,
            encoding,
            step,
            data,
        } => {
            let (w, h, step) = (*width as usize, *height as usize, *step as usize);
            let mut out = Vec::with_capacity(w * h);
            for y in 0..h {
                let row = &data[y * step..];
                match encoding.as_str() {
                    "rgb8" => out.extend(
                        row[..w * 3]
                            .chunks_exact(3)
                            .map(|p| luma(p[0], p[1], p[2], weights)),
                    ),
                    "bgr8" => out.extend(
                        row[..w * 3]
                            .chunks_exact(3)
                            .map(|p| luma(p[2], p[1], p[0], weights)),
                    ),
                    _ => out.extend_from_slice(&row[..w]),
                }
            }
            Ok(Grey {
                width: w,
                height: h,
                data: out,
            })
        }
        FrameImage::Compressed { format, data } => {
            let format = if format == "png" {
                image::ImageFormat::Png
            } else {
                image::ImageFormat::Jpeg
            };
            let decoded =
                image::load_from_memory_with_format(data, format).map_err(|e| e.to_string())?;
            let (w, h) = (decoded.width() as usize, decoded.height() as usize);
            let data = match decoded {
                image::DynamicImage::ImageLuma8(g) => g.into_raw(),
                other => {
                    let rgb = other.to_rgb8();
                    rgb.as_raw()
                        .chunks_exact(3)
                        .map(|p| luma(p[0], p[1], p[2], weights))
                        .collect()
                }
            };
            Ok(Grey {
                width: w,
                height: h,
                data,
            })
        }
    }
}

/// Bilinear resize to `size` x `size` with half-pixel centres (source coordinate
/// (x + 0.5) * scale - 0.5, clamped at the edges), normalised to (x / 255 - mean) / std.
pub fn normalised_input(grey: &Grey, size: usize, model: &Model) -> Vec<f32> {
    let (sw, sh) = (grey.width, grey.height);
    let taps = |src: usize| -> Vec<(usize, usize, f32)> {
        let scale = src as f32 / size as f32;
        (0..size)
            .map(|d| {
                let s = ((d as f32 + 0.5) * scale - 0.5).max(0.0);
                let i0 = (s.floor() as usize).min(src - 1);
                let i1 = (i0 + 1).min(src - 1);
                (i0, i1, s - i0 as f32)
            })
            .collect()
    };
    let xs = taps(sw);
    let ys = taps(sh);
    let (mean, inv_std) = (model.mean as f32, (1.0 / model.std) as f32);
    let mut out = Vec::with_capacity(size * size);
    for &(y0, y1, fy) in &ys {
        let r0 = &grey.data[y0 * sw..(y0 + 1) * sw];
        let r1 = &grey.data[y1 * sw..(y1 + 1) * sw];
        for &(x0, x1, fx) in &xs {
            let top = f32::from(r0[x0]) * (1.0 - fx) + f32::from(r0[x1]) * fx;
            let bottom = f32::from(r1[x0]) * (1.0 - fx) + f32::from(r1[x1]) * fx;
            let v = (top * (1.0 - fy) + bottom * fy) / 255.0;
            out.push((v - mean) * inv_std);
        }
    }
    out
}

/// The per-pixel argmax of `classes` planes of `h` x `w` logits, brought to `map_size`.
pub fn argmax_map(logits: &[f32], classes: usize, h: usize, w: usize, map_size: usize) -> ClassMap {
    // Tiles of pixels with branch-free selects, so the class loop vectorises; the
    // first class with the largest logit wins (as a strict `>` scan from class 0).
    const TILE: usize = 64;
    let plane = h * w;
    let mut ids = vec![0u8; plane];
    for start in (0..plane).step_by(TILE) {
        let n = TILE.min(plane - start);
        let mut best = [0.0f32; TILE];
        let mut idx = [0u32; TILE];
        best[..n].copy_from_slice(&logits[start..start + n]);
        for c in 1..classes {
            let p = &logits[c * plane + start..c * plane + start + n];
            for ((b, i), &v) in best.iter_mut().zip(idx.iter_mut()).zip(p) {
                let gt = v > *b;
                *b = if gt { v } else { *b };
                *i = if gt { c as u32 } else { *i };
            }
        }
        for (o, &i) in ids[start..start + n].iter_mut().zip(&idx) {
            *o = i as u8;
        }
    }
    class_map(ids, h, w, map_size)
}

/// The map of `h` x `w` class ids, brought to `map_size` (taken as it is when it is
/// that size already).
pub fn class_map(ids: Vec<u8>, h: usize, w: usize, map_size: usize) -> ClassMap {
    if w == map_size && h == map_size {
        return ClassMap {
            size: map_size,
            data: crate::bytes::SharedBytes::from_vec(ids),
        };
    }
    ClassMap::resized(w, h, w, &ids, map_size)
}

/// Softmax over the class planes, pixel by pixel: probabilities for attention masks.
pub fn probabilities(logits: &[f32], classes: usize, plane: usize) -> Vec<f32> {
    let mut out = vec![0.0f32; logits.len()];
    for i in 0..plane {
        let max = (0..classes)
            .map(|c| logits[c * plane + i])
            .fold(f32::NEG_INFINITY, f32::max);
        let mut sum = 0.0;
        for c in 0..classes {
            let e = (logits[c * plane + i] - max).exp();
            out[c * plane + i] = e;
            sum += e;
        }
        for c in 0..classes {
            out[c * plane + i] /= sum;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::decode::image::SharedBytes;

    #[test]
    fn bt601_luma_of_rgb_and_bgr() {
        let w = Model::default().luma;
        let rgb = FrameImage::Raw {
            width: 2,
            height: 1,
            encoding: "rgb8".into(),
            step: 6,
            data: SharedBytes::from_vec(vec![255, 0, 0, 0, 0, 255]),
        };
        assert_eq!(to_grey(&rgb, w).expect("grey").data, vec![76, 29]);
        let bgr = FrameImage::Raw {
            width: 2,
            height: 1,
            encoding: "bgr8".into(),
            step: 6,
            data: SharedBytes::from_vec(vec![0, 0, 255, 255, 0, 0]),
        };
        assert_eq!(to_grey(&bgr, w).expect("grey").data, vec![76, 29]);
    }

    #[test]
    fn bilinear_resize_and_normalisation() {
        let m = Model::default();
        // A constant image stays constant: (128/255 - 0.449) / 0.226.
        let g = Grey {
            width: 10,
            height: 7,
            data: vec![128; 70],
        };
        let x = normalised_input(&g, 4, &m);
        let expected = (128.0 / 255.0 - 0.449) / 0.226;
        assert!(x.iter().all(|v| (v - expected).abs() < 1e-5));
        // Doubling a 2x1 ramp: half-pixel centres give 0, 0.25, 0.75, 1 of the step.
        let g = Grey {
            width: 2,
            height: 1,
            data: vec![0, 255],
        };
        let plain = Model {
            mean: 0.0,
            std: 1.0,
            ..Model::default()
        };
        let x = normalised_input(&g, 4, &plain);
        let row: Vec<f32> = x[..4].iter().map(|v| (v * 100.0).round() / 100.0).collect();
        assert_eq!(row, vec![0.0, 0.25, 0.75, 1.0]);
    }

    #[test]
    fn argmax_and_probabilities() {
        // 2 classes over 2 pixels: pixel 0 -> class 1, pixel 1 -> class 0.
        let logits = [0.0, 3.0, 1.0, -1.0];
        let map = argmax_map(&logits, 2, 1, 2, 2);
        assert_eq!(&map.data[..2], &[1, 0]);
        let p = probabilities(&logits, 2, 2);
        assert!((p[0] + p[2] - 1.0).abs() < 1e-6 && (p[1] + p[3] - 1.0).abs() < 1e-6);
        assert!(p[2] > p[0] && p[1] > p[3]);
    }

    #[test]
    fn argmax_over_tiles_takes_the_first_of_equal_logits() {
        // 12x12 = 144 pixels: two full tiles and a part; values from a small set, so
        // many pixels tie between classes.
        let (classes, side) = (5usize, 12usize);
        let plane = side * side;
        let logits: Vec<f32> = (0..classes * plane)
            .map(|i| (((i as u64 * 2_654_435_761) >> 9) % 4) as f32 - 1.5)
            .collect();
        let map = argmax_map(&logits, classes, side, side, side);
        for i in 0..plane {
            let v = |c: usize| logits[c * plane + i];
            let max = (0..classes).map(v).fold(f32::NEG_INFINITY, f32::max);
            let first = (0..classes).find(|&c| v(c) == max).unwrap();
            assert_eq!(map.data[i] as usize, first, "pixel {i}");
        }
        assert!(map.data.iter().any(|&c| c > 0) && map.data.contains(&0));
    }
}
