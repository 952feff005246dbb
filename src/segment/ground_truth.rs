//! Ground truth: the semantic map the log itself carries (CARLA's semantic camera, A2D2's
//! label images), matched to the frame by the aligner.

use super::{NoMap, Segmenter};
use crate::align::AlignedFrame;
use crate::map::ClassMap;

/// Uses the log's own semantic map.
#[derive(Debug, Default)]
pub struct GroundTruth;

impl Segmenter for GroundTruth {
    fn segment(
        &mut self,
        frame: &mut AlignedFrame,
    ) -> Result<Result<ClassMap, NoMap>, crate::Error> {
        Ok(frame.map.take().ok_or(NoMap::NoSemanticMessage))
    }
}
