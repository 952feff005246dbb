//! Protobuf types compiled from `proto/` at build time, and the serialized
//! FileDescriptorSets embedded as schemas in the logs harl writes.

#![allow(missing_docs)]

/// harl's output messages.
pub mod harl {
    /// Version 1 of the output schema.
    pub mod v1 {
        include!(concat!(env!("OUT_DIR"), "/harl.v1.rs"));
    }
}

/// The Foxglove message schemas harl writes.
pub mod foxglove {
    include!(concat!(env!("OUT_DIR"), "/foxglove.rs"));
}

/// FileDescriptorSet of `harl.v1.RewardLabel` (with google/protobuf/timestamp.proto).
pub const REWARD_LABEL_FDS: &[u8] =
    include_bytes!(concat!(env!("OUT_DIR"), "/harl.v1.RewardLabel.fds"));
/// FileDescriptorSet of the simulator's messages (`harl.v1.VehicleSpeed`, `harl.v1.Imu`,
/// `harl.v1.VehicleControl`, `harl.v1.Collision`, `harl.v1.PedestrianDistance`,
/// `harl.v1.Actors`, `harl.v1.Episode`; with google/protobuf/timestamp.proto).
pub const SIM_FDS: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/harl.v1.sim.fds"));
/// FileDescriptorSet of `foxglove.RawImage`.
pub const RAW_IMAGE_FDS: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/foxglove.RawImage.fds"));
/// FileDescriptorSet of `foxglove.CompressedImage`.
pub const COMPRESSED_IMAGE_FDS: &[u8] =
    include_bytes!(concat!(env!("OUT_DIR"), "/foxglove.CompressedImage.fds"));
/// FileDescriptorSet of `foxglove.ImageAnnotations` (and the messages it holds).
pub const IMAGE_ANNOTATIONS_FDS: &[u8] =
    include_bytes!(concat!(env!("OUT_DIR"), "/foxglove.ImageAnnotations.fds"));
/// FileDescriptorSet of `foxglove.CameraCalibration`.
pub const CAMERA_CALIBRATION_FDS: &[u8] =
    include_bytes!(concat!(env!("OUT_DIR"), "/foxglove.CameraCalibration.fds"));

/// A google.protobuf.Timestamp from nanoseconds since the epoch.
pub fn timestamp(ns: u64) -> prost_types::Timestamp {
    prost_types::Timestamp {
        seconds: (ns / 1_000_000_000) as i64,
        nanos: (ns % 1_000_000_000) as i32,
    }
}

/// The calibration of a distortion-free pinhole camera of `size` x `size` pixels with
/// intrinsics `k` (row-major 3x3), as harl's simulated and synthetic logs carry it.
pub fn pinhole_calibration(log_time: u64, size: u32, k: [f64; 9]) -> foxglove::CameraCalibration {
    foxglove::CameraCalibration {
        timestamp: Some(timestamp(log_time)),
        frame_id: "camera".into(),
        width: size,
        height: size,
        distortion_model: "plumb_bob".into(),
        d: vec![0.0; 5],
        k: k.to_vec(),
        r: vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        p: vec![
            k[0], 0.0, k[2], 0.0, 0.0, k[4], k[5], 0.0, 0.0, 0.0, 1.0, 0.0,
        ],
    }
}

/// A square `size` x `size` mono8 image (a semantic map of class ids) from the camera.
pub fn mono8_image(log_time: u64, size: u32, data: Vec<u8>) -> foxglove::RawImage {
    foxglove::RawImage {
        timestamp: Some(timestamp(log_time)),
        frame_id: "camera".into(),
        width: size,
        height: size,
        encoding: "mono8".into(),
        step: size,
        data,
    }
}
