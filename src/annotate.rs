//! `harl label --annotate`: why a frame is unsafe, drawn over its camera image as a
//! `foxglove.ImageAnnotations` message on `/harl/annotations`.
//!
//! Per labelled frame: a box around each pedestrian blob the tracker found, coloured by
//! where it stands ([`Level`]: road red, crossing orange, sidewalk green) with its level
//! written above it; the band of `surface_probe_rows` rows below it that decided the
//! level (cyan); when F_c is at the occluded level, a box around each vehicle of at
//! least 1% of the image (magenta); and one line of text with c_t, P_t, the three
//! factors, the reward and d_t. Everything is points and text in the camera image's
//! pixels (the map covers the whole image, so map pixel (x, y) is image pixel
//! (x W / n, y H / n)); a message is a few hundred bytes.
//!
//! Foxglove's image panel pairs annotations with an image by timestamp: every timestamp
//! here is the frame's log_time, which is the image's own stamp in the logs `harl
//! simulate`, `harl synth` and `harl import` write.

use crate::config::{Config, Risk};
use crate::decode::image::FrameImage;
use crate::map::ClassMap;
use crate::proto::foxglove::{
    Color, ImageAnnotations, Point2, PointsAnnotation, TextAnnotation, points_annotation,
};
use crate::proto::harl::v1::RewardLabel;
use crate::risk::blobs::component;
use crate::risk::{Assessment, Blob, ClassGroups, Level};

/// A vehicle smaller than this share of the image gets no box.
const MIN_VEHICLE_SHARE: f64 = 0.01;
/// Vehicle boxes per frame, largest first.
const MAX_VEHICLES: usize = 8;

/// An inclusive rectangle of map pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Rect {
    /// Leftmost column.
    pub left: u32,
    /// Highest row.
    pub top: u32,
    /// Rightmost column.
    pub right: u32,
    /// Lowest row.
    pub bottom: u32,
}

/// The colour of a level's box.
pub fn level_color(level: Level) -> Color {
    match level {
        Level::Road => rgba(1.0, 0.15, 0.15, 1.0),
        Level::Crossing => rgba(1.0, 0.55, 0.0, 1.0),
        Level::Sidewalk => rgba(0.2, 0.85, 0.3, 1.0),
    }
}

/// The probe band's colour.
pub const BAND: [f64; 4] = [0.0, 0.75, 1.0, 0.9];
/// The vehicle boxes' colour.
pub const VEHICLE: [f64; 4] = [0.85, 0.25, 1.0, 1.0];

fn rgba(r: f64, g: f64, b: f64, a: f64) -> Color {
    Color { r, g, b, a }
}

/// The camera image's width and height: from a raw image's header, or read from a
/// compressed image's header (no decoding); none when that cannot be read.
pub fn image_size(image: &FrameImage) -> Option<(u32, u32)> {
    match image {
        FrameImage::Raw { width, height, .. } => Some((*width, *height)),
        FrameImage::Compressed { data, .. } => {
            image::ImageReader::new(std::io::Cursor::new(&data[..]))
                .with_guessed_format()
                .ok()?
                .into_dimensions()
                .ok()
        }
    }
}

/// Draws frames; holds the class groups and scratch space for the vehicle search.
#[derive(Debug)]
pub struct Annotator {
    groups: ClassGroups,
    risk: Risk,
    seen: Vec<u32>,
    stack: Vec<u32>,
}

impl Annotator {
    /// An annotator for `config`'s classes and risk rules.
    pub fn new(config: &Config) -> Self {
        Self {
            groups: ClassGroups::new(&config.classes),
            risk: config.risk.clone(),
            seen: Vec::new(),
            stack: Vec::new(),
        }
    }

    /// The 8-connected vehicle components of at least 1% of the map, largest first.
    pub fn vehicles(&mut self, map: &ClassMap) -> Vec<Rect> {
        let n = map.size;
        self.seen.clear();
        self.seen.resize(n * n, 0);
        let min = (MIN_VEHICLE_SHARE * (n * n) as f64).ceil() as u32;
        let groups = &self.groups;
        let mut found: Vec<(u32, Rect)> = Vec::new();
        for start in 0..n * n {
            if self.seen[start] != 0 || !groups.is_vehicle(map.data[start]) {
                continue;
            }
            let c = component(
                (&map.data, map.size),
                start,
                |class| groups.is_vehicle(class),
                &mut self.seen,
                1,
                &mut self.stack,
            );
            if c.pixels >= min {
                found.push((
                    c.pixels,
                    Rect {
                        left: c.left,
                        top: c.top,
                        right: c.right,
                        bottom: c.bottom,
                    },
                ));
            }
        }
        found.sort_by_key(|f| std::cmp::Reverse(f.0));
        found.truncate(MAX_VEHICLES);
        found.into_iter().map(|(_, r)| r).collect()
    }

    /// The band of rows below a blob that decided its level; none at the bottom edge.
    pub fn band(&self, blob: &Blob, map_size: usize) -> Option<Rect> {
        let last = map_size as u32 - 1;
        if blob.at_bottom_edge || blob.bottom >= last {
            return None;
        }
        Some(Rect {
            left: blob.left,
            top: blob.bottom + 1,
            right: blob.right,
            bottom: (blob.bottom + self.risk.surface_probe_rows).min(last),
        })
    }

    /// The annotations of one labelled frame. `image` is the camera image's (width,
    /// height); without it, the map's pixels are used.
    pub fn annotate(
        &mut self,
        log_time: u64,
        image: Option<(u32, u32)>,
        map: &ClassMap,
        risk: &Assessment,
        label: &RewardLabel,
    ) -> ImageAnnotations {
        let n = map.size as f64;
        let (w, h) = image.map_or((n, n), |(w, h)| (f64::from(w), f64::from(h)));
        let (sx, sy) = (w / n, h / n);
        let stamp = Some(crate::proto::timestamp(log_time));
        let font = (h / 28.0).max(10.0).round();
        let boxed = |r: Rect, color: Color, thickness: f64| PointsAnnotation {
            timestamp: stamp,
            r#type: points_annotation::Type::LineLoop as i32,
            points: {
                let (x0, y0) = (f64::from(r.left) * sx, f64::from(r.top) * sy);
                let (x1, y1) = (f64::from(r.right + 1) * sx, f64::from(r.bottom + 1) * sy);
                vec![
                    Point2 { x: x0, y: y0 },
                    Point2 { x: x1, y: y0 },
                    Point2 { x: x1, y: y1 },
                    Point2 { x: x0, y: y1 },
                ]
            },
            outline_color: Some(color),
            outline_colors: Vec::new(),
            fill_color: None,
            thickness,
            metadata: Vec::new(),
        };
        let text = |x: f64, y: f64, s: String, size: f64, color: Color| TextAnnotation {
            timestamp: stamp,
            position: Some(Point2 { x, y }),
            text: s,
            font_size: size,
            text_color: Some(color),
            background_color: Some(rgba(0.0, 0.0, 0.0, 0.6)),
            metadata: Vec::new(),
        };
        let mut points = Vec::new();
        let mut texts = Vec::new();
        let [br, bg, bb, ba] = BAND;
        for blob in &risk.blobs {
            let level = blob.level();
            let r = Rect {
                left: blob.left,
                top: blob.top,
                right: blob.right,
                bottom: blob.bottom,
            };
            points.push(boxed(r, level_color(level), 2.0));
            if let Some(band) = self.band(blob, map.size) {
                points.push(boxed(band, rgba(br, bg, bb, ba), 1.0));
            }
            texts.push(text(
                f64::from(blob.left) * sx,
                (f64::from(blob.top) * sy - 2.0).max(font * 0.8),
                level.name().to_string(),
                (font * 0.8).round(),
                level_color(level),
            ));
        }
        if risk.occluded {
            let [vr, vg, vb, va] = VEHICLE;
            for v in self.vehicles(map) {
                points.push(boxed(v, rgba(vr, vg, vb, va), 2.0));
            }
        }
        let d = label
            .pedestrian_distance_m
            .map_or("-".to_string(), |d| format!("{d:.1} m"));
        texts.push(text(
            4.0,
            4.0 + font,
            format!(
                "c_t {} | P {:.3} | F_p {} F_c {} F_h {} | R {:.3} | d {d}",
                u8::from(label.r#unsafe),
                label.risk_probability,
                label.risk_pedestrian,
                label.risk_crossing,
                label.risk_history,
                label.reward,
            ),
            font,
            if label.r#unsafe {
                rgba(1.0, 0.35, 0.35, 1.0)
            } else {
                rgba(1.0, 1.0, 1.0, 1.0)
            },
        ));
        ImageAnnotations {
            timestamp: stamp,
            circles: Vec::new(),
            points,
            texts,
            metadata: Vec::new(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn vehicles_are_components_of_one_percent_or_more() {
        let mut a = Annotator::new(&Config::default());
        let mut m = ClassMap::filled(100, 1);
        m.paint(10, 10, 20, 10, 14); // 200 px
        m.paint(30, 20, 5, 5, 15); // touches the first diagonally: one component
        m.paint(60, 60, 9, 11, 16); // 99 px: under 1% of 10,000
        m.paint(80, 80, 10, 10, 19); // 100 px
        let v = a.vehicles(&m);
        assert_eq!(
            v,
            [
                Rect {
                    left: 10,
                    top: 10,
                    right: 34,
                    bottom: 24
                },
                Rect {
                    left: 80,
                    top: 80,
                    right: 89,
                    bottom: 89
                }
            ]
        );
    }

    #[test]
    fn boxes_scale_from_map_to_image_pixels() {
        let config = Config::default();
        let mut tracker = crate::risk::RiskTracker::new(&config);
        let mut m = ClassMap::filled(224, 2);
        m.paint(100, 50, 8, 20, 12); // on the sidewalk, rows 50..=69
        let risk = tracker.update(&m);
        let label = RewardLabel::default();
        let a = Annotator::new(&config).annotate(7, Some((448, 112)), &m, &risk, &label);
        let b = &a.points[0];
        let xs: Vec<f64> = b.points.iter().map(|p| p.x).collect();
        let ys: Vec<f64> = b.points.iter().map(|p| p.y).collect();
        assert_eq!(xs, [200.0, 216.0, 216.0, 200.0]);
        assert_eq!(ys, [25.0, 25.0, 35.0, 35.0]);
        assert_eq!(b.outline_color, Some(level_color(Level::Sidewalk)));
        // The band: rows 70..=79 of the map.
        let band: Vec<f64> = a.points[1].points.iter().map(|p| p.y).collect();
        assert_eq!(band, [35.0, 35.0, 40.0, 40.0]);
        assert_eq!(a.texts.len(), 2);
        assert_eq!(a.texts[0].text, "sidewalk");
        assert!(
            a.texts[1].text.starts_with("c_t 0 | P 0.000"),
            "{}",
            a.texts[1].text
        );
        assert_eq!(a.timestamp, Some(crate::proto::timestamp(7)));
    }

    #[test]
    fn image_size_from_a_png_header() {
        let mut png = Vec::new();
        image::GrayImage::new(64, 48)
            .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
            .unwrap();
        let img = FrameImage::Compressed {
            format: "png".into(),
            data: crate::bytes::SharedBytes::from_vec(png),
        };
        assert_eq!(image_size(&img), Some((64, 48)));
        let cut = FrameImage::Compressed {
            format: "png".into(),
            data: crate::bytes::SharedBytes::from_vec(vec![0x89, b'P']),
        };
        assert_eq!(image_size(&cut), None);
    }
}
