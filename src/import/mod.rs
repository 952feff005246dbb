//! Importers: datasets on disk to MCAP logs that `harl label` takes with no
//! configuration (INTERFACE.md's default topics) and that Foxglove opens.
//!
//! - [`a2d2`]: the Audi Autonomous Driving Dataset (`harl import a2d2`);
//! - [`classes`]: label colours onto the taxonomy, from tables in `schemas/`;
//! - [`png`]: a cheap structural check of png files passed through unchanged;
//! - [`LogOut`]: the output log with foxglove schemas and JSON scalar channels.
//!
//! An importer streams: it lists a recording's small per-frame files first, then reads,
//! converts and writes one frame at a time, so memory does not grow with the recording.

pub mod a2d2;
pub mod classes;
pub mod png;

use std::collections::BTreeMap;
use std::io::{Seek, Write};

use prost::Message as _;

use crate::config::Topics;
use crate::error::{Error, ErrorKind};
use crate::proto::{self, foxglove};

/// The datasets `harl import` reads.
#[derive(Debug, Clone, clap::Subcommand)]
pub enum Dataset {
    /// A2D2 (camera_lidar_semantic, camera_lidar, camera_lidar_semantic_bus packages).
    A2d2(a2d2::A2d2Args),
}

/// Why a dataset cannot be imported.
#[derive(Debug, thiserror::Error)]
pub enum ImportError {
    /// The folder holds no recording of the dataset.
    #[error("{dir}: not an {dataset} folder: looked for {looked_for}")]
    NotFound {
        /// The folder given.
        dir: String,
        /// The dataset's name.
        dataset: &'static str,
        /// What was looked for, and where.
        looked_for: String,
    },
    /// A file cannot be read.
    #[error("{file}: cannot read: {source}")]
    Read {
        /// The file.
        file: String,
        /// The I/O error.
        source: std::io::Error,
    },
    /// A file holds something other than expected.
    #[error("{file}: {what}: expected {expected}, found {found}")]
    Invalid {
        /// The file.
        file: String,
        /// The record, key or part of the file.
        what: String,
        /// What was expected.
        expected: String,
        /// What was found.
        found: String,
    },
    /// A file that must accompany another is absent.
    #[error("{file}: missing {what}: expected {expected}")]
    Missing {
        /// The file or folder that needs it.
        file: String,
        /// What is missing.
        what: &'static str,
        /// Where it was looked for, and how to proceed.
        expected: String,
    },
    /// An entry of a class map (`--class-map`, or a built-in table) is invalid.
    #[error("{file}: {entry}: expected {expected}, found {found}")]
    ClassMap {
        /// The class-map file.
        file: String,
        /// The entry, or `file` for the whole document.
        entry: String,
        /// What was expected.
        expected: String,
        /// What was found.
        found: String,
    },
    /// Bad flags.
    #[error("{0}")]
    Usage(String),
    /// Writing the log failed, or another failure of the labeller's library.
    #[error(transparent)]
    Harl(#[from] Error),
}

impl ImportError {
    /// The kind of failure: flags and class maps are usage errors, the rest bad input.
    pub fn kind(&self) -> ErrorKind {
        match self {
            Self::Usage(_) | Self::ClassMap { .. } => ErrorKind::Usage,
            Self::Harl(e) => e.kind(),
            _ => ErrorKind::BadInput,
        }
    }

    fn invalid(
        file: &std::path::Path,
        what: impl Into<String>,
        expected: impl Into<String>,
        found: impl std::fmt::Display,
    ) -> Self {
        Self::Invalid {
            file: file.display().to_string(),
            what: what.into(),
            expected: expected.into(),
            found: found.to_string(),
        }
    }

    /// A failed read; when a store is behind it, exit 75 (unavailable) or 2 (refused)
    /// instead of bad input.
    fn read(file: &std::path::Path, source: std::io::Error) -> Self {
        let file = file.display().to_string();
        if crate::storage::is_store_failure(&source) {
            return Self::Harl(Error::Unavailable {
                file,
                message: source.to_string(),
            });
        }
        if crate::storage::is_store_refusal(&source) {
            return Self::Usage(source.to_string());
        }
        Self::Read { file, source }
    }
}

/// The channels of an imported log.
#[derive(Debug, Clone, Copy)]
pub struct Channels {
    /// `/camera/image`, foxglove.CompressedImage.
    pub camera: u16,
    /// `/camera/calibration`, foxglove.CameraCalibration.
    pub calibration: u16,
    /// `/camera/semantic`, foxglove.RawImage mono8 (when the recording has labels).
    pub semantic: Option<u16>,
    /// `/vehicle/speed`, `/imu` and `/vehicle/control` (when it has bus signals).
    pub bus: Option<BusChannels>,
}

/// The JSON channels of the vehicle bus.
#[derive(Debug, Clone, Copy)]
pub struct BusChannels {
    /// `{"speed_mps": ..}` and the source value.
    pub speed: u16,
    /// `{"linear_acceleration": {"x": ..}}`.
    pub imu: u16,
    /// `{"action": ..}` and the pedal and brake it came from.
    pub control: u16,
}

/// An output log under construction: the mcap writer, harl's default topics and a
/// running message sequence number.
pub struct LogOut<W: Write + Seek> {
    writer: mcap::Writer<W>,
    /// The channel ids.
    pub channels: Channels,
    sequence: u32,
    file: String,
}

fn json_schema(properties: &str) -> Vec<u8> {
    format!(r#"{{"type":"object","properties":{{{properties}}}}}"#).into_bytes()
}

impl<W: Write + Seek> LogOut<W> {
    /// Starts the log and adds the channels; `file` names the output in errors.
    pub fn new(
        out: W,
        options: mcap::WriteOptions,
        file: &str,
        semantic: bool,
        bus: bool,
    ) -> Result<Self, Error> {
        let fail = write_error(file);
        let topics = Topics::default();
        let mut w = options.create(out).map_err(&fail)?;
        let meta = BTreeMap::new();
        let image = w
            .add_schema(
                "foxglove.CompressedImage",
                "protobuf",
                proto::COMPRESSED_IMAGE_FDS,
            )
            .map_err(&fail)?;
        let calib = w
            .add_schema(
                "foxglove.CameraCalibration",
                "protobuf",
                proto::CAMERA_CALIBRATION_FDS,
            )
            .map_err(&fail)?;
        let camera = w
            .add_channel(image, &topics.camera, "protobuf", &meta)
            .map_err(&fail)?;
        let calibration = w
            .add_channel(calib, &topics.calibration, "protobuf", &meta)
            .map_err(&fail)?;
        let semantic = if semantic {
            let raw = w
                .add_schema("foxglove.RawImage", "protobuf", proto::RAW_IMAGE_FDS)
                .map_err(&fail)?;
            Some(
                w.add_channel(raw, &topics.semantic, "protobuf", &meta)
                    .map_err(&fail)?,
            )
        } else {
            None
        };
        let bus = if bus {
            let number = r#"{"type":"number"}"#;
            let speed = w
                .add_schema(
                    "Speed",
                    "jsonschema",
                    &json_schema(&format!(
                        r#""speed_mps":{number},"vehicle_speed_kmh":{number}"#
                    )),
                )
                .map_err(&fail)?;
            let imu = w
                .add_schema(
                    "Imu",
                    "jsonschema",
                    &json_schema(&format!(
                        r#""linear_acceleration":{{"type":"object","properties":{{"x":{number}}}}}"#
                    )),
                )
                .map_err(&fail)?;
            let control = w
                .add_schema(
                    "Control",
                    "jsonschema",
                    &json_schema(&format!(
                        r#""action":{number},"accelerator_pedal_pct":{number},"brake_pressure_bar":{number}"#
                    )),
                )
                .map_err(&fail)?;
            Some(BusChannels {
                speed: w
                    .add_channel(speed, &topics.speed, "json", &meta)
                    .map_err(&fail)?,
                imu: w
                    .add_channel(imu, &topics.acceleration, "json", &meta)
                    .map_err(&fail)?,
                control: w
                    .add_channel(control, &topics.action, "json", &meta)
                    .map_err(&fail)?,
            })
        } else {
            None
        };
        Ok(Self {
            writer: w,
            channels: Channels {
                camera,
                calibration,
                semantic,
                bus,
            },
            sequence: 0,
            file: file.to_string(),
        })
    }

    /// Writes one message; log_time and publish_time are both `t_ns`.
    pub fn put(&mut self, channel_id: u16, t_ns: u64, data: &[u8]) -> Result<(), Error> {
        self.sequence = self.sequence.wrapping_add(1);
        self.writer
            .write_to_known_channel(
                &mcap::records::MessageHeader {
                    channel_id,
                    sequence: self.sequence,
                    log_time: t_ns,
                    publish_time: t_ns,
                },
                data,
            )
            .map_err(write_error(&self.file))
    }

    /// Writes a metadata record and finishes the log.
    pub fn finish(mut self, name: &str, metadata: BTreeMap<String, String>) -> Result<W, Error> {
        let fail = write_error(&self.file);
        self.writer
            .write_metadata(&mcap::records::Metadata {
                name: name.to_string(),
                metadata,
            })
            .map_err(&fail)?;
        self.writer.finish().map_err(&fail)?;
        Ok(self.writer.into_inner())
    }
}

/// An encoded foxglove.CompressedImage holding `png` unchanged.
pub fn compressed_image(t_ns: u64, frame_id: &str, png: Vec<u8>) -> Vec<u8> {
    foxglove::CompressedImage {
        timestamp: Some(proto::timestamp(t_ns)),
        frame_id: frame_id.to_string(),
        data: png,
        format: "png".into(),
    }
    .encode_to_vec()
}

/// An encoded foxglove.RawImage mono8 of class ids, `width` bytes a row.
pub fn class_map_image(
    t_ns: u64,
    frame_id: &str,
    width: u32,
    height: u32,
    ids: Vec<u8>,
) -> Vec<u8> {
    foxglove::RawImage {
        timestamp: Some(proto::timestamp(t_ns)),
        frame_id: frame_id.to_string(),
        width,
        height,
        encoding: "mono8".into(),
        step: width,
        data: ids,
    }
    .encode_to_vec()
}

fn write_error(file: &str) -> impl Fn(mcap::McapError) -> Error + '_ {
    move |e| Error::Write {
        file: file.to_string(),
        message: e.to_string(),
    }
}
