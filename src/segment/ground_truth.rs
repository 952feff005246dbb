//! Ground truth: the semantic map the log itself carries (CARLA's semantic camera, A2D2's
//! label images), matched to the frame by the aligner.

use super::NoMap;
use crate::align::AlignedFrame;
use crate::map::ClassMap;

/// The log's own map of a frame.
pub fn map(frame: &mut AlignedFrame) -> Result<ClassMap, NoMap> {
    frame.map.take().ok_or(NoMap::NoSemanticMessage)
}
