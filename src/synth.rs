//! Synthetic logs with INTERFACE.md's default topics, for trying harl and for the
//! benchmark: 10 Hz png camera frames with mono8 ground-truth maps of a road scene
//! (sidewalks, a zebra crossing, a parked van, a pedestrian walking out), 50 Hz speed and
//! 100 Hz acceleration as JSON, 10 Hz actions, and one calibration (or the same as a ROS 2
//! recording, [`Format::Ros2`]). Deterministic for a
//! seed. The scenario simulator (`harl simulate`) renders real geometry; this only has to
//! look like a log.

use std::io::{BufWriter, Seek, Write};
use std::path::Path;

use prost::Message as _;

use crate::error::Error;
use crate::proto::{self, foxglove};

const SIZE: usize = 224;
const FRAME_NS: u64 = 100_000_000;
const START_NS: u64 = 1_700_000_000_000_000_000;
/// Frames in one pass of the scene (20 s).
const EPISODE: u64 = 200;

/// A small deterministic generator (64-bit LCG, upper bits).
struct Lcg(u64);

impl Lcg {
    fn next(&mut self) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
}

fn fill(map: &mut [u8], x0: usize, y0: usize, w: usize, h: usize, class: u8) {
    for y in y0.min(SIZE)..(y0 + h).min(SIZE) {
        map[y * SIZE + x0.min(SIZE)..y * SIZE + (x0 + w).min(SIZE)].fill(class);
    }
}

/// The semantic map of frame `i` of the scene; `shift` varies the pedestrian's path.
pub fn scene(i: u64, shift: usize) -> Vec<u8> {
    let mut map = vec![11u8; SIZE * SIZE]; // sky
    fill(&mut map, 0, 70, SIZE, 40, 3); // buildings
    fill(&mut map, 0, 110, SIZE, 114, 1); // road
    fill(&mut map, 0, 110, 50, 114, 2); // left sidewalk
    fill(&mut map, 174, 110, 50, 114, 2); // right sidewalk
    for y in (120..SIZE).step_by(12) {
        fill(&mut map, 110, y, 4, 6, 24); // centre line
    }
    let phase = i % EPISODE;
    if (60..150).contains(&phase) {
        fill(&mut map, 50, 150, 124, 8, 27); // zebra crossing
    }
    if (80..140).contains(&phase) {
        fill(&mut map, 130, 95, 60, 60, 15); // parked van: 3600 px, over 5%
    }
    let grow = (phase % 40) as usize / 4;
    match phase {
        20..=59 => fill(&mut map, 190 + shift % 10, 120, 6, 18 + grow, 12), // on the sidewalk
        100..=129 => fill(&mut map, 80 + shift % 20 + grow, 130, 7, 22 + grow, 12), // on the road
        _ => {}
    }
    map
}

/// A grey camera image roughly matching a map: each class its own shade.
fn grey(map: &[u8]) -> Vec<u8> {
    map.iter()
        .map(|&c| 40u8.wrapping_add(c.wrapping_mul(37)))
        .collect()
}

fn png(pixels: &[u8]) -> Result<Vec<u8>, Error> {
    let mut out = Vec::new();
    image::codecs::png::PngEncoder::new(&mut out)
        .write_image(
            pixels,
            SIZE as u32,
            SIZE as u32,
            image::ExtendedColorType::L8,
        )
        .map_err(|e| Error::Usage(format!("png encoding failed: {e}")))?;
    Ok(out)
}

use image::ImageEncoder as _;

/// How a synthetic log's messages are encoded.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum Format {
    /// INTERFACE.md's default topics: foxglove protobuf images, JSON scalars.
    #[default]
    Foxglove,
    /// A ROS 2 recording with the ros2 preset's topics (`harl config --preset ros2`):
    /// sensor_msgs CompressedImage, Image, CameraInfo and Imu, nav_msgs Odometry,
    /// std_msgs Float64, all CDR with their `ros2msg` definitions.
    Ros2,
}

/// Writes a synthetic log of `frames` camera frames to `out`.
pub fn write_log<W: Write + Seek>(out: W, frames: u64, seed: u64) -> Result<W, Error> {
    write_log_with(out, frames, seed, true)
}

/// Like [`write_log`]; without `semantic` the log has no semantic channel (as a fleet's
/// recording, for `harl label --model`).
pub fn write_log_with<W: Write + Seek>(
    out: W,
    frames: u64,
    seed: u64,
    semantic: bool,
) -> Result<W, Error> {
    write_log_as(out, frames, seed, semantic, Format::Foxglove)
}

/// The log's channels, by role.
struct Channels {
    camera: u16,
    semantic: Option<u16>,
    calibration: u16,
    speed: u16,
    imu: u16,
    control: u16,
}

fn channels<W: Write + Seek>(
    w: &mut mcap::Writer<W>,
    semantic: bool,
    format: Format,
) -> Result<Channels, mcap::McapError> {
    let meta = Default::default();
    if format == Format::Ros2 {
        use crate::ros2_types as ros2;
        let mut add = |ty: &ros2::MsgType, topic: &str| {
            let schema = w.add_schema(ty.name, "ros2msg", ty.schema().as_bytes())?;
            w.add_channel(schema, topic, "cdr", &meta)
        };
        return Ok(Channels {
            camera: add(&ros2::COMPRESSED_IMAGE, "/camera/image_raw")?,
            semantic: if semantic {
                Some(add(&ros2::IMAGE, "/camera/semantic")?)
            } else {
                None
            },
            calibration: add(&ros2::CAMERA_INFO, "/camera/camera_info")?,
            speed: add(&ros2::ODOMETRY, "/odom")?,
            imu: add(&ros2::IMU, "/imu/data")?,
            control: add(&ros2::FLOAT64, "/vehicle/control")?,
        });
    }
    let image_schema = w.add_schema(
        "foxglove.CompressedImage",
        "protobuf",
        proto::COMPRESSED_IMAGE_FDS,
    )?;
    let raw_schema = w.add_schema("foxglove.RawImage", "protobuf", proto::RAW_IMAGE_FDS)?;
    let calib_schema = w.add_schema(
        "foxglove.CameraCalibration",
        "protobuf",
        proto::CAMERA_CALIBRATION_FDS,
    )?;
    let json_schema = |field: &str| {
        format!(r#"{{"type":"object","properties":{{"{field}":{{"type":"number"}}}}}}"#)
            .into_bytes()
    };
    let speed_schema = w.add_schema("Speed", "jsonschema", &json_schema("speed_mps"))?;
    let imu_schema = br#"{"type":"object","properties":{"linear_acceleration":{"type":"object","properties":{"x":{"type":"number"}}}}}"#;
    let imu_schema = w.add_schema("Imu", "jsonschema", imu_schema)?;
    let control_schema = w.add_schema("Control", "jsonschema", &json_schema("action"))?;
    Ok(Channels {
        camera: w.add_channel(image_schema, "/camera/image", "protobuf", &meta)?,
        semantic: if semantic {
            Some(w.add_channel(raw_schema, "/camera/semantic", "protobuf", &meta)?)
        } else {
            None
        },
        calibration: w.add_channel(calib_schema, "/camera/calibration", "protobuf", &meta)?,
        speed: w.add_channel(speed_schema, "/vehicle/speed", "json", &meta)?,
        imu: w.add_channel(imu_schema, "/imu", "json", &meta)?,
        control: w.add_channel(control_schema, "/vehicle/control", "json", &meta)?,
    })
}

/// Like [`write_log_with`], in `format`: the same scene, times and values.
pub fn write_log_as<W: Write + Seek>(
    out: W,
    frames: u64,
    seed: u64,
    semantic: bool,
    format: Format,
) -> Result<W, Error> {
    use crate::ros2_types as ros2;
    let fail = |e: mcap::McapError| Error::Write {
        file: "synthetic log".into(),
        message: e.to_string(),
    };
    let mut w = mcap::WriteOptions::new().create(out).map_err(fail)?;
    let ch = channels(&mut w, semantic, format).map_err(fail)?;
    let ros = format == Format::Ros2;

    let mut rng = Lcg(seed ^ 0x9e37_79b9_7f4a_7c15);
    let shift = (rng.next() * 1000.0) as usize;
    // A few distinct camera images, cycled: encoding every frame would make generation,
    // not labelling, the slow part.
    let pngs: Vec<Vec<u8>> = (0..8)
        .map(|k| png(&grey(&scene(k * EPISODE / 8 + 5, shift))))
        .collect::<Result<_, _>>()?;
    let mut sequence = 0u32;
    let mut put = |w: &mut mcap::Writer<W>, channel_id: u16, t: u64, data: &[u8]| {
        sequence += 1;
        w.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id,
                sequence,
                log_time: t,
                publish_time: t,
            },
            data,
        )
    };
    let k = [112.0, 0.0, 112.0, 0.0, 112.0, 112.0, 0.0, 0.0, 1.0];
    let calib = if ros {
        ros2::camera_info(START_NS, SIZE as u32, SIZE as u32, k)
    } else {
        proto::pinhole_calibration(START_NS, SIZE as u32, k).encode_to_vec()
    };
    put(&mut w, ch.calibration, START_NS, &calib).map_err(fail)?;
    let speed_at = |t: f64| 8.0 + 2.0 * (t / 5.0).sin();
    // Values rounded as the JSON text rounds them, so both formats carry the same.
    let round = |x: f64, digits: i32| {
        let p = 10f64.powi(digits);
        (x * p).round() / p
    };
    for i in 0..frames {
        let t = START_NS + i * FRAME_NS;
        let png = &pngs[(i as usize / 25) % pngs.len()];
        let image = if ros {
            ros2::compressed_image(t, "png", png)
        } else {
            foxglove::CompressedImage {
                timestamp: Some(proto::timestamp(t)),
                frame_id: "camera".into(),
                data: png.clone(),
                format: "png".into(),
            }
            .encode_to_vec()
        };
        put(&mut w, ch.camera, t, &image).map_err(fail)?;
        if let Some(channel) = ch.semantic {
            let map = scene(i, shift);
            let bytes = if ros {
                ros2::image(t, SIZE as u32, SIZE as u32, "mono8", SIZE as u32, &map)
            } else {
                proto::mono8_image(t, SIZE as u32, map).encode_to_vec()
            };
            put(&mut w, channel, t, &bytes).map_err(fail)?;
        }
        let action = round((rng.next() - 0.5) * 0.4, 3);
        let bytes = if ros {
            ros2::float64(action)
        } else {
            format!(r#"{{"action":{action:.3}}}"#).into_bytes()
        };
        put(&mut w, ch.control, t, &bytes).map_err(fail)?;
        for k in 0..5u64 {
            let ts = t + k * FRAME_NS / 5;
            let v = round(speed_at(ts as f64 / 1e9 - START_NS as f64 / 1e9), 4);
            let bytes = if ros {
                ros2::odometry(ts, v)
            } else {
                format!(r#"{{"speed_mps":{v:.4}}}"#).into_bytes()
            };
            put(&mut w, ch.speed, ts, &bytes).map_err(fail)?;
        }
        for k in 0..10u64 {
            let ts = t + k * FRAME_NS / 10;
            let s = ts as f64 / 1e9 - START_NS as f64 / 1e9;
            let a = round(0.4 * (s / 5.0).cos() + (rng.next() - 0.5) * 0.1, 4);
            let bytes = if ros {
                ros2::imu(ts, [a, 0.0, 9.81])
            } else {
                format!(r#"{{"linear_acceleration":{{"x":{a:.4},"y":0.0,"z":9.81}}}}"#).into_bytes()
            };
            put(&mut w, ch.imu, ts, &bytes).map_err(fail)?;
        }
    }
    w.finish().map_err(fail)?;
    Ok(w.into_inner())
}

/// Writes a synthetic log to `path` (atomically).
pub fn write_file(path: &Path, frames: u64, seed: u64, semantic: bool) -> Result<(), Error> {
    write_file_as(path, frames, seed, semantic, Format::Foxglove)
}

/// [`write_file`] in `format`.
pub fn write_file_as(
    path: &Path,
    frames: u64,
    seed: u64,
    semantic: bool,
    format: Format,
) -> Result<(), Error> {
    let (guard, file) = crate::files::AtomicFile::create(path)?;
    let out = write_log_as(BufWriter::new(file), frames, seed, semantic, format)?;
    let file = out.into_inner().map_err(|e| Error::Write {
        file: path.display().to_string(),
        message: e.error().to_string(),
    })?;
    guard.commit(file)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scene_phases_hold_the_classes_the_rules_need() {
        let has = |m: &[u8], c: u8| m.iter().filter(|&&x| x == c).count();
        assert_eq!(has(&scene(0, 0), 12), 0);
        assert!(has(&scene(30, 0), 12) >= 12);
        assert!(has(&scene(70, 0), 27) >= 50);
        assert!(has(&scene(100, 0), 15) as f64 >= 0.05 * (SIZE * SIZE) as f64);
    }
}
