//! The segmentation seam: a [`Segmenter`] turns an aligned frame into its semantic map.
//! [`ground_truth::GroundTruth`] uses the log's own map; model engines (the UNet through
//! tract or onnxruntime) implement the same trait.

pub mod ground_truth;

use crate::align::AlignedFrame;
use crate::map::ClassMap;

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

/// A model or ground-truth source of semantic maps.
pub trait Segmenter: Send {
    /// The map of one frame, or why there is none. Errors are fatal for the run.
    fn segment(
        &mut self,
        frame: &mut AlignedFrame,
    ) -> Result<Result<ClassMap, NoMap>, crate::Error>;
}
