//! The frame encoder: a ResNet18 stem and first stage (the 56x56 feature cube Z_c of
//! METHOD.md section 6), pretrained as an autoencoder and frozen for RL.
//!
//! ```text
//! grey 1x224x224 -> conv7x7/2 + BN + ReLU -> maxpool3/2 -> 2 basic blocks  = Z_c  W x 56 x 56
//! Z_c (x attention gain) -> 1x1 conv to C channels -> max over 7x7 cells = code C x 8 x 8
//! code -> max over 4x4 cells                                            = policy's code C x 2 x 2
//! attention gain (56 x 56)  -> max over 4x4 cells                     = gain grid 14 x 14
//! code -> (upsample, conv3x3, ReLU) x 3 -> upsample, conv3x3 -> 1x224x224 (decoder, training only)
//! ```
//!
//! The code is what the policy reads (with the ego speed appended): a coarse grid, so
//! that where a thing is in the image stays in the features (a pedestrian in the ego's
//! lane and one on the far sidewalk fall in different cells). The decoder rebuilds the
//! frame from the code alone, so training it makes the code, and the cube under it,
//! describe the frame. For RL the cube is boosted by the masks before the 1x1 reduction
//! ([`crate::attention`]); the reduction is linear, so the boost reaches the code
//! cell by cell.
//!
//! The gain grid is the attention itself, pooled: how much each part of the frame was
//! boosted, so where pedestrians, the crossing and vehicles are reaches the policy
//! even though the autoencoder's code spends little of itself on a pedestrian (a few
//! hundred pixels of the frame). Measured on 24,410 simulator frames (README
//! "harl-train"): an MLP probe tells "pedestrian on the road" (F_p = 1) at 0.66
//! balanced accuracy from the code with speed, 0.71 from the speed alone, 0.86 from the
//! gain grid with speed; the channel mean of the boosted cube pooled the same way gave
//! 0.77 (the cube's own activity varies too much across the frame).
//!
//! The width W of the stem and blocks is 64 in ResNet18; the default is 32, which runs
//! the frozen encoder in 15 ms a frame against 40 ms at 64 (burn's CPU backend, 2 cores,
//! README "harl-train"), so that the collision test's 600 episodes stay within reach.

use std::path::Path;

use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{BatchNorm, BatchNormConfig, PaddingConfig2d};
use burn::tensor::activation::relu;
use burn::tensor::module::{interpolate, max_pool2d};
use burn::tensor::ops::{InterpolateMode, InterpolateOptions, MaxPoolOptions};
use burn::tensor::{Device, Tensor, TensorData};

/// The encoder's shape (ENC_DIR/config.toml, `[encoder]`).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EncoderConfig {
    /// Side of the input frame (harl's `model.input_size`).
    pub input: usize,
    /// Channels of the stem and the blocks (ResNet18: 64; default 32).
    pub width: usize,
    /// Channels of the code.
    pub code_channels: usize,
    /// Cells per side of the code's grid.
    pub grid: usize,
    /// Cells per side of the attention's gain grid that follows the code in a feature
    /// row (the gain max-pooled per cell, [`crate::attention::pooled`]); 0 for none.
    #[serde(default = "default_gain_grid")]
    pub gain_grid: usize,
    /// Cells per side of the code as the policy reads it: the code's grid max-pooled
    /// down to this (a divisor of `grid`).
    #[serde(default = "default_feature_grid")]
    pub feature_grid: usize,
}

fn default_feature_grid() -> usize {
    EncoderConfig::default().feature_grid
}

fn default_gain_grid() -> usize {
    EncoderConfig::default().gain_grid
}

impl Default for EncoderConfig {
    fn default() -> Self {
        Self {
            input: 224,
            width: 32,
            code_channels: 8,
            grid: 8,
            gain_grid: 14,
            feature_grid: 2,
        }
    }
}

impl EncoderConfig {
    /// Side of the cube: a quarter of the input.
    pub fn cube(&self) -> usize {
        self.input / 4
    }

    /// Floats of the code.
    pub fn code_dim(&self) -> usize {
        self.code_channels * self.grid * self.grid
    }

    /// Floats of the code as the policy reads it.
    pub fn feature_code_dim(&self) -> usize {
        self.code_channels * self.feature_grid * self.feature_grid
    }

    /// Floats of the gain grid.
    pub fn gain_dim(&self) -> usize {
        self.gain_grid * self.gain_grid
    }

    /// Checks the shape before any work.
    pub fn validate(&self) -> Result<(), String> {
        if self.input == 0 || !self.input.is_multiple_of(4) {
            return Err(format!(
                "encoder input: expected a positive multiple of 4, found {}",
                self.input
            ));
        }
        if self.grid == 0 || !self.cube().is_multiple_of(self.grid) {
            return Err(format!(
                "encoder grid: expected a divisor of the cube side {}, found {}",
                self.cube(),
                self.grid
            ));
        }
        if self.feature_grid == 0 || !self.grid.is_multiple_of(self.feature_grid) {
            return Err(format!(
                "encoder feature_grid: expected a divisor of the code's grid {}, found {}",
                self.grid, self.feature_grid
            ));
        }
        if self.gain_grid != 0 && !self.cube().is_multiple_of(self.gain_grid) {
            return Err(format!(
                "encoder gain_grid: expected 0 or a divisor of the cube side {}, found {}",
                self.cube(),
                self.gain_grid
            ));
        }
        if self.width == 0 || self.code_channels == 0 {
            return Err("encoder width and code_channels: expected at least 1".into());
        }
        Ok(())
    }
}

fn conv(i: usize, o: usize, k: usize, stride: usize, device: &Device) -> Conv2d {
    let p = k / 2;
    Conv2dConfig::new([i, o], [k, k])
        .with_stride([stride, stride])
        .with_padding(PaddingConfig2d::Explicit(p, p, p, p))
        .with_bias(false)
        .init(device)
}

/// A ResNet basic block: two 3x3 convolutions with batch norm and a skip.
#[derive(Module, Debug)]
pub struct Block {
    conv1: Conv2d,
    bn1: BatchNorm,
    conv2: Conv2d,
    bn2: BatchNorm,
}

impl Block {
    fn new(width: usize, device: &Device) -> Self {
        Self {
            conv1: conv(width, width, 3, 1, device),
            bn1: BatchNormConfig::new(width).init(device),
            conv2: conv(width, width, 3, 1, device),
            bn2: BatchNormConfig::new(width).init(device),
        }
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let h = relu(self.bn1.forward(self.conv1.forward(x.clone())));
        relu(self.bn2.forward(self.conv2.forward(h)) + x)
    }
}

/// Encoder and decoder.
#[derive(Module, Debug)]
pub struct AutoEncoder {
    stem: Conv2d,
    stem_bn: BatchNorm,
    blocks: Vec<Block>,
    reduce: Conv2d,
    decoder: Vec<Conv2d>,
}

/// The encoder's layers, read by the ONNX export ([`crate::onnx`]).
pub struct Parts<'a> {
    /// The 7x7 stem convolution.
    pub stem: &'a Conv2d,
    /// Its batch norm.
    pub stem_bn: &'a BatchNorm,
    /// Each basic block's convolutions and batch norms.
    pub blocks: Vec<(&'a Conv2d, &'a BatchNorm, &'a Conv2d, &'a BatchNorm)>,
    /// The 1x1 reduction to the code's channels.
    pub reduce: &'a Conv2d,
}

/// Channels of the decoder's stages.
const DECODER: [usize; 3] = [32, 32, 16];

impl AutoEncoder {
    /// Fresh weights from the device's generator.
    pub fn new(c: &EncoderConfig, device: &Device) -> Self {
        let mut decoder = Vec::new();
        let mut prev = c.code_channels;
        for ch in DECODER.into_iter().chain([1]) {
            let mut conf = Conv2dConfig::new([prev, ch], [3, 3])
                .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1));
            if ch == 1 {
                conf = conf.with_bias(true);
            }
            decoder.push(conf.init(device));
            prev = ch;
        }
        Self {
            stem: conv(1, c.width, 7, 2, device),
            stem_bn: BatchNormConfig::new(c.width).init(device),
            blocks: vec![Block::new(c.width, device), Block::new(c.width, device)],
            reduce: Conv2dConfig::new([c.width, c.code_channels], [1, 1]).init(device),
            decoder,
        }
    }

    /// The layers the frozen encoder runs.
    pub fn parts(&self) -> Parts<'_> {
        Parts {
            stem: &self.stem,
            stem_bn: &self.stem_bn,
            blocks: self
                .blocks
                .iter()
                .map(|b| (&b.conv1, &b.bn1, &b.conv2, &b.bn2))
                .collect(),
            reduce: &self.reduce,
        }
    }

    /// Z_c: [B, 1, S, S] -> [B, W, S/4, S/4].
    pub fn cube(&self, x: Tensor<4>) -> Tensor<4> {
        let h = relu(self.stem_bn.forward(self.stem.forward(x)));
        let mut h = max_pool2d(
            h,
            MaxPoolOptions::new([3, 3])
                .with_stride([2, 2])
                .with_padding([1, 1]),
        );
        for b in &self.blocks {
            h = b.forward(h);
        }
        h
    }

    /// The code of a (boosted) cube: [B, W, S/4, S/4] -> [B, C, G, G].
    pub fn code(&self, cube: Tensor<4>, grid: usize) -> Tensor<4> {
        let [_, _, side, _] = cube.dims();
        let k = side / grid;
        max_pool2d(self.reduce.forward(cube), MaxPoolOptions::new([k, k]))
    }

    /// The frame rebuilt from the code: [B, C, G, G] -> [B, 1, S, S].
    pub fn decode(&self, code: Tensor<4>, side: usize) -> Tensor<4> {
        let sizes = [side / 8, side / 4, side / 2, side];
        let mut h = code;
        let last = self.decoder.len() - 1;
        for (i, (c, size)) in self.decoder.iter().zip(sizes).enumerate() {
            h = interpolate(
                h,
                InterpolateOptions::new(InterpolateMode::Bilinear).with_output_size([size, size]),
            );
            h = c.forward(h);
            if i < last {
                h = relu(h);
            }
        }
        h
    }

    /// Squared reconstruction error of a batch [B, 1, S, S]: the mean, or the mean
    /// weighted by `weights` (same shape) when given.
    pub fn loss(&self, x: Tensor<4>, grid: usize, weights: Option<Tensor<4>>) -> Tensor<1> {
        let [_, _, side, _] = x.dims();
        let r = self.decode(self.code(self.cube(x.clone()), grid), side);
        let e = (r - x).powi_scalar(2);
        match weights {
            None => e.mean(),
            Some(w) => (e * w.clone()).sum() / w.sum(),
        }
    }
}

/// Frames as a [B, 1, S, S] tensor.
pub fn frames(images: &[&[f32]], side: usize, device: &Device) -> Tensor<4> {
    let mut data = Vec::with_capacity(images.len() * side * side);
    for im in images {
        data.extend_from_slice(im);
    }
    Tensor::from_data(TensorData::new(data, [images.len(), 1, side, side]), device)
}

/// Saves the weights as safetensors.
pub fn save(model: &AutoEncoder, path: &Path) -> Result<(), String> {
    use burn::store::{ModuleSnapshot, SafetensorsStore};
    let mut store = SafetensorsStore::from_file(path);
    model
        .save_into(&mut store)
        .map_err(|e| format!("{}: {e}", path.display()))
}

/// Loads weights saved by [`save`] into a model of the same shape.
pub fn load(mut model: AutoEncoder, path: &Path) -> Result<AutoEncoder, String> {
    crate::nets::load_safetensors(&mut model, path, "the weights of an encoder of this shape")?;
    Ok(model)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gain_grid_must_divide_the_cube() {
        let c = EncoderConfig {
            gain_grid: 5,
            ..EncoderConfig::default()
        };
        assert!(c.validate().unwrap_err().contains("gain_grid"));
        let none = EncoderConfig {
            gain_grid: 0,
            ..EncoderConfig::default()
        };
        assert_eq!(none.gain_dim(), 0);
        none.validate().unwrap();
    }
}
