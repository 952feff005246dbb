//! Arbitrary bytes as each kind of input message harl decodes (camera frames on to the
//! model's grey input).
#![no_main]

use std::sync::Arc;

use harl::decode::{ChannelDecoder, Role, Schema};
use harl::proto;

/// ROS 2 definitions (as rosbag2 embeds them) of the types the ros2 preset reads.
const HEADER: &str = "================================================================================\nMSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n================================================================================\nMSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n";
const IMAGE: &str = "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\nuint32 step\nuint8[] data\n";
const COMPRESSED: &str = "std_msgs/Header header\nstring format\nuint8[] data\n";
const CAMERA_INFO: &str = "std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\nfloat64[] d\nfloat64[9] k\nfloat64[9] r\nfloat64[12] p\nuint32 binning_x\nuint32 binning_y\nRegionOfInterest roi\n================================================================================\nMSG: sensor_msgs/RegionOfInterest\nuint32 x_offset\nuint32 y_offset\nuint32 height\nuint32 width\nbool do_rectify\n";
const IMU: &str = "std_msgs/Header header\ngeometry_msgs/Quaternion orientation\nfloat64[9] orientation_covariance\ngeometry_msgs/Vector3 angular_velocity\nfloat64[9] angular_velocity_covariance\ngeometry_msgs/Vector3 linear_acceleration\nfloat64[9] linear_acceleration_covariance\n================================================================================\nMSG: geometry_msgs/Quaternion\nfloat64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n================================================================================\nMSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z\n";

fn ros2(name: &str, text: &str) -> Schema {
    Schema {
        name: name.into(),
        encoding: "ros2msg".into(),
        data: Arc::from(format!("{text}{HEADER}").into_bytes()),
    }
}

fn decoders() -> Vec<ChannelDecoder> {
    let config = harl::Config::default();
    let schema = |name: &str, data: &'static [u8]| Schema {
        name: name.into(),
        encoding: "protobuf".into(),
        data: Arc::from(data),
    };
    let raw = schema("foxglove.RawImage", proto::RAW_IMAGE_FDS);
    let compressed = schema("foxglove.CompressedImage", proto::COMPRESSED_IMAGE_FDS);
    let calibration = schema("foxglove.CameraCalibration", proto::CAMERA_CALIBRATION_FDS);
    let label = schema("harl.v1.RewardLabel", proto::REWARD_LABEL_FDS);
    [
        (Role::Semantic, "protobuf", Some(raw.clone())),
        (Role::Camera, "protobuf", Some(raw)),
        (Role::Semantic, "protobuf", Some(compressed.clone())),
        (Role::Camera, "protobuf", Some(compressed)),
        (Role::Calibration, "protobuf", Some(calibration)),
        (Role::Speed, "protobuf", Some(label)),
        (Role::Acceleration, "json", None),
        (Role::Camera, "cdr", Some(ros2("sensor_msgs/msg/Image", IMAGE))),
        (Role::Semantic, "cdr", Some(ros2("sensor_msgs/msg/Image", IMAGE))),
        (Role::Camera, "cdr", Some(ros2("sensor_msgs/msg/CompressedImage", COMPRESSED))),
        (Role::Calibration, "cdr", Some(ros2("sensor_msgs/msg/CameraInfo", CAMERA_INFO))),
        (Role::Acceleration, "cdr", Some(ros2("sensor_msgs/msg/Imu", IMU))),
    ]
    .into_iter()
    .filter_map(|(role, encoding, schema)| ChannelDecoder::new(role, "/fuzz", encoding, schema.as_ref(), &config).ok())
    .collect()
}

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    let data: Arc<[u8]> = Arc::from(data);
    let config = harl::Config::default();
    let _ = harl::label_codec::decode("cdr", &data);
    for d in decoders() {
        // Camera frames go on through what the model stage does to them.
        if let Ok(harl::decode::Decoded::Frame(frame)) = d.decode(0, &data)
            && let Ok(grey) = harl::segment::preprocess::to_grey(&frame.image, config.model.luma)
        {
            let _ = harl::segment::preprocess::normalised_input(&grey, 224, &config.model);
        }
    }
});
