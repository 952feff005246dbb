//! Arbitrary bytes as each kind of input message harl decodes (camera frames on to the
//! model's grey input).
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
        (Role::Semantic, "protobuf", Some(compressed.clone())),
        (Role::Camera, "protobuf", Some(compressed)),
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
    let config = harl::Config::default();
    for d in decoders() {
        // Camera frames go on through what the model stage does to them.
        if let Ok(harl::decode::Decoded::Frame(frame)) = d.decode(0, &data)
            && let Ok(grey) = harl::segment::preprocess::to_grey(&frame.image, config.model.luma)
        {
            let _ = harl::segment::preprocess::normalised_input(&grey, 224, &config.model);
        }
    }
});
