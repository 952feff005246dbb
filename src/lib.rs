//! # harl: Human-Aligned Reward Labelling
//!
//! harl turns unlabelled driving recordings (MCAP logs) into offline-RL training data
//! for autonomous emergency braking at occluded pedestrian crossings. For every camera
//! frame it decides an adaptive safety flag from the frame's semantic map and writes a
//! reward label back into the log.
//!
//! The stages, in the order data flows through them:
//! - [`mcap_io`]: the streaming [`mcap_io::RecordReader`] and the copy-through
//!   [`mcap_io::LogWriter`];
//! - [`decode`]: images, semantic maps and scalars by field path, from the schemas the log
//!   embeds (protobuf, JSON, ROS 2 CDR);
//! - [`align`]: the [`align::Aligner`] matching every channel to camera frames by log_time;
//! - [`segment`]: where maps come from: the log's own, or the UNet through an
//!   inference [`segment::engine::Engine`] (tract, or onnxruntime);
//! - [`risk`]: the [`risk::RiskTracker`] deciding c_t;
//! - [`distance`] and [`reward`]: pure functions of METHOD.md sections 4 and 5;
//! - [`label_codec`]: the label channel as protobuf or as a ROS 2 message (CDR);
//! - [`pipeline`]: the tokio stages joined by bounded channels, over byte streams;
//! - [`files`]: paths, `-`, and atomic output files;
//! - [`import`]: datasets on disk (A2D2) to logs `harl label` takes;
//! - [`sim`]: the occluded-crossing simulator ([`sim::Sim`]) that writes logs to label.
//!
//! Configuration is data ([`config::Config`]); errors carry the file, the record or
//! topic, and what was expected ([`Error`]).

#![deny(missing_docs)]

pub mod align;
pub mod annotate;
pub mod batch;
pub mod bench;
pub mod bytes;
pub mod calibrate;
pub mod compare;
pub mod config;
pub mod decode;
pub mod distance;
pub mod error;
pub mod files;
pub mod import;
pub mod inspect;
pub mod label_codec;
pub mod map;
pub mod mcap_io;
pub mod pipeline;
pub mod proto;
pub mod quality;
pub mod quantize;
pub mod report;
pub mod reward;
pub mod risk;
pub mod ros2_types;
pub mod segment;
pub mod serve;
pub mod signal;
pub mod sim;
pub mod storage;
pub mod synth;
pub mod watch;

pub use config::Config;
pub use error::{Error, ErrorKind};
