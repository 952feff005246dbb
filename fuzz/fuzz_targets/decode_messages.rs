//! Arbitrary bytes as each kind of input message harl decodes.
#![no_main]

use std::sync::Arc;

use harl::decode::{ChannelDecoder, Role, Schema};
use harl::proto;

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
        (Role::Semantic, "protobuf", Some(compressed)),
        (Role::Calibration, "protobuf", Some(calibration)),
        (Role::Speed, "protobuf", Some(label)),
        (Role::Acceleration, "json", None),
    ]
    .into_iter()
    .filter_map(|(role, encoding, schema)| ChannelDecoder::new(role, "/fuzz", encoding, schema.as_ref(), &config).ok())
    .collect()
}

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    let data: Arc<[u8]> = Arc::from(data);
    for d in decoders() {
        let _ = d.decode(0, &data);
    }
});
