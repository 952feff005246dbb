//! One frame through the model: decode, grey, resize, normalise, infer, argmax.

use super::engine::Session;
use super::preprocess::{argmax_map, normalised_input, to_grey};
use crate::config::Config;
use crate::decode::FrameImage;
use crate::map::ClassMap;

/// Why a frame could not be segmented.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum FrameError {
    /// The camera image cannot be decoded (bad input).
    Image(String),
    /// The engine failed.
    Inference(String),
}

/// The semantic map the model gives a camera image, at `classes.map_size`.
pub fn segment(
    session: &mut dyn Session,
    image: &FrameImage,
    config: &Config,
) -> Result<ClassMap, FrameError> {
    let grey = to_grey(image, config.model.luma).map_err(FrameError::Image)?;
    let size = config.model.input_size as usize;
    let input = normalised_input(&grey, size, &config.model);
    let classes = config.classes.count as usize;
    let mut map = Err(FrameError::Inference("the model returned no output".into()));
    session
        .run(&input, &mut |logits| {
            map = if logits.len() == classes * size * size {
                Ok(argmax_map(
                    logits,
                    classes,
                    size,
                    size,
                    config.classes.map_size as usize,
                ))
            } else {
                Err(FrameError::Inference(format!(
                    "expected {} logits, found {}",
                    classes * size * size,
                    logits.len()
                )))
            };
        })
        .map_err(FrameError::Inference)?;
    map
}
