//! `harl-train segment`: the ResNet18-UNet trained on the logs' ground-truth maps, the
//! paper's way (cross-entropy plus Dice, Adam at 1e-3 divided by 10 at each third of
//! the run, seeded augmentation), and exported to ONNX under harl's model contract.
//!
//! - [`frames`]: camera frames paired with their maps, streamed out of logs;
//! - [`augment`]: brightness, contrast, shift;
//! - [`unet`]: the network in burn;
//! - [`loss`]: the loss with its gradient, and the scores (IoU, pixel accuracy);
//! - [`train`]: the run (held-out episodes, shuffle buffer, checkpoints, metrics);
//! - [`export`]: the ONNX graph.

pub mod augment;
pub mod export;
pub mod frames;
pub mod loss;
pub mod train;
pub mod unet;

/// The default class table's names, ids 0..27 (METHOD.md section 2).
pub const CLASS_NAMES: [&str; 28] = [
    "Unlabeled",
    "Road",
    "Sidewalk",
    "Building",
    "Wall",
    "Fence",
    "Pole",
    "TrafficLight",
    "TrafficSign",
    "Vegetation",
    "Terrain",
    "Sky",
    "Pedestrian",
    "Rider",
    "Car",
    "Truck",
    "Bus",
    "Train",
    "Motorcycle",
    "Bicycle",
    "Static",
    "Dynamic",
    "Other",
    "Water",
    "RoadLine",
    "Ground",
    "Bridge",
    "ZebraCrossing",
];

/// Floats in the initializers of an ONNX model (0 for bytes that are not one).
pub fn exported_parameters(onnx: &[u8]) -> usize {
    use prost::Message;
    tract_onnx::pb::ModelProto::decode(onnx)
        .ok()
        .and_then(|m| m.graph)
        .map_or(0, |g| {
            g.initializer.iter().map(|t| t.float_data.len()).sum()
        })
}
