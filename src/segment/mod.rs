//! Where each frame's semantic map comes from: the log's own map
//! ([`ground_truth`]), or the ResNet18-UNet run by an inference [`engine::Engine`]
//! (tract, or onnxruntime behind the `onnxruntime` feature) on the camera frame
//! ([`model`], with [`preprocess`] for the input and the argmax).

pub mod engine;
pub mod ground_truth;
pub mod model;
pub mod onnxruntime;
pub mod preprocess;
pub mod tract;

use std::sync::Arc;

/// Why a frame has no map.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NoMap {
    /// The log has no semantic map within the match tolerance of the frame.
    NoSemanticMessage,
}

impl NoMap {
    /// The reason as the run summary reports it.
    pub fn reason(self) -> &'static str {
        match self {
            Self::NoSemanticMessage => "no semantic map within match_tolerance_s",
        }
    }
}

/// A model to segment frames with.
#[derive(Clone)]
pub struct ModelSource {
    /// The loaded, checked engine.
    pub engine: Arc<dyn engine::Engine>,
    /// Inference workers, each with its own session on its own thread.
    pub workers: usize,
    /// Run the model even when the log has semantic maps.
    pub prefer: bool,
    /// sha256 of the model file.
    pub sha256: String,
    /// The model file's name.
    pub file: String,
}

/// Where maps come from.
#[derive(Clone)]
pub enum Source {
    /// The log's own maps only.
    GroundTruth,
    /// The log's maps when it has a semantic channel (unless `prefer`), else the model.
    Model(ModelSource),
}
