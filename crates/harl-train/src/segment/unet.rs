//! The ResNet18-UNet of METHOD.md and `tools/make_unet.py`, in burn, for training.
//!
//! ```text
//! grey [B, 1, S, S]
//!   -> conv7x7/2 BN ReLU                                   = f1  c(64)  S/2
//!   -> maxpool3/2 -> 2 basic blocks                        = f2  c(64)  S/4
//!   -> 2 basic blocks (the first /2)                       = f3  c(128) S/8
//!   -> 2 basic blocks (the first /2)                       = f4  c(256) S/16
//!   -> 2 basic blocks (the first /2)                       = f5  c(512) S/32
//! decoder, five times: nearest x2, concat the encoder feature of that size (f4, f3, f2,
//! f1, none), (conv3x3 BN ReLU) x 2 to c(256), c(128), c(64), c(32), c(16) channels
//!   -> conv3x3 to the class logits [B, K, S, S]
//! ```
//!
//! With `input_skip` the last decoder block also takes the grey input itself (a skip at
//! full resolution, which the paper's network has none of): the finest encoder feature
//! is at S/2, where a pedestrian two pixels wide is one, and the pixels that decide
//! whether a far pedestrian is a blob of 12 (README, "The shipped model") are at S.
//!
//! `c(n) = max(1, round(n * width))`: width 1 is the paper's network (about 14.3 M
//! parameters), the same topology as the seeded models of `tools/make_unet.py`. A narrow
//! network keeps at least `decoder_min` channels in each decoder block (16 by default,
//! what width 1 has in its last block): scaled down with the rest, the last blocks of a
//! width-0.25 network have 4 and 8 channels at full and half resolution, too few to
//! tell 28 classes apart at the pixel (measured: pedestrians and the crossing were
//! still not found after 600 steps, README "Segmentation"). The decoder's convolutions
//! carry batch norm (folded away on export, [`super::export`]).

use crate::{conv, norm};
use burn::module::{Module, ModuleMapper, Param};
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{BatchNorm, BatchNormConfig, PaddingConfig2d};
use burn::tensor::activation::relu;
use burn::tensor::module::{interpolate, max_pool2d};
use burn::tensor::ops::{InterpolateMode, InterpolateOptions, MaxPoolOptions};
use burn::tensor::{Device, Tensor, TensorData};
use harl::sim::rng::Rng;

/// The network's shape (written to the model's metadata and the checkpoint).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct UnetConfig {
    /// Scale of every channel count (1.0: ResNet18's 64-128-256-512).
    pub width: f64,
    /// The fewest channels of a decoder block.
    #[serde(default)]
    pub decoder_min: usize,
    /// The last decoder block also takes the input frame.
    #[serde(default)]
    pub input_skip: bool,
    /// Output classes (harl's table: 28).
    pub classes: usize,
    /// Side of the square input (harl's `model.input_size`, a multiple of 32).
    pub input: usize,
}

impl Default for UnetConfig {
    fn default() -> Self {
        Self {
            width: 0.25,
            decoder_min: 16,
            input_skip: false,
            classes: 28,
            input: 224,
        }
    }
}

/// Encoder channels of ResNet18's stem and four stages, decoder channels of the five
/// up blocks.
const ENCODER: [usize; 4] = [64, 128, 256, 512];
const DECODER: [usize; 5] = [256, 128, 64, 32, 16];

impl UnetConfig {
    /// A channel count scaled by the width.
    pub fn channels(&self, n: usize) -> usize {
        ((n as f64 * self.width).round() as usize).max(1)
    }

    /// Channels of a decoder block scaled from `n`.
    pub fn decoder_channels(&self, n: usize) -> usize {
        self.channels(n).max(self.decoder_min)
    }

    /// Checks the shape before any work.
    pub fn validate(&self) -> Result<(), String> {
        if !(self.width > 0.0 && self.width <= 4.0) {
            return Err(format!(
                "--width: expected a scale in (0, 4], found {}",
                self.width
            ));
        }
        if self.input == 0 || !self.input.is_multiple_of(32) {
            return Err(format!(
                "model.input_size: the UNet expects a positive multiple of 32, found {}",
                self.input
            ));
        }
        if self.classes < 2 || self.classes > 256 {
            return Err(format!(
                "classes.count: expected 2 to 256 classes, found {}",
                self.classes
            ));
        }
        Ok(())
    }
}

fn conv(i: usize, o: usize, k: usize, stride: usize, bias: bool, device: &Device) -> Conv2d {
    let p = k / 2;
    Conv2dConfig::new([i, o], [k, k])
        .with_stride([stride, stride])
        .with_padding(PaddingConfig2d::Explicit(p, p, p, p))
        .with_bias(bias)
        .init(device)
}

/// A convolution without bias followed by batch norm.
#[derive(Module, Debug)]
pub struct ConvBn {
    /// The convolution.
    pub conv: Conv2d,
    /// Its batch norm.
    pub bn: BatchNorm,
}

impl ConvBn {
    fn new(i: usize, o: usize, k: usize, stride: usize, device: &Device) -> Self {
        Self {
            conv: conv(i, o, k, stride, false, device),
            bn: BatchNormConfig::new(o).init(device),
        }
    }

    /// The convolution, the batch norm and, when `relu`, a ReLU.
    fn forward(&self, x: Tensor<4>, relu: bool) -> Tensor<4> {
        norm::forward(&self.bn, conv::forward(&self.conv, x), relu)
    }
}

/// A ResNet basic block; `down` is the 1x1 projection of the skip where the shape
/// changes.
#[derive(Module, Debug)]
pub struct Basic {
    /// First 3x3 (carries the stride).
    pub c1: ConvBn,
    /// Second 3x3.
    pub c2: ConvBn,
    /// The skip's projection.
    pub down: Option<ConvBn>,
}

impl Basic {
    fn new(i: usize, o: usize, stride: usize, device: &Device) -> Self {
        Self {
            c1: ConvBn::new(i, o, 3, stride, device),
            c2: ConvBn::new(o, o, 3, 1, device),
            down: (stride != 1 || i != o).then(|| ConvBn::new(i, o, 1, stride, device)),
        }
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let h = self.c1.forward(x.clone(), true);
        let h = self.c2.forward(h, false);
        let skip = match &self.down {
            Some(d) => d.forward(x, false),
            None => x,
        };
        relu(h + skip)
    }
}

/// A decoder block: two 3x3 convolutions with batch norm and ReLU.
#[derive(Module, Debug)]
pub struct Up {
    /// First 3x3 (takes the upsampled input and the skip).
    pub c1: ConvBn,
    /// Second 3x3.
    pub c2: ConvBn,
}

/// The network.
#[derive(Module, Debug)]
pub struct Unet {
    /// The 7x7 stem.
    pub stem: ConvBn,
    /// Eight basic blocks, two a stage.
    pub blocks: Vec<Basic>,
    /// Five decoder blocks.
    pub ups: Vec<Up>,
    /// The 3x3 convolution to the logits (with bias).
    pub head: Conv2d,
}

impl Unet {
    /// Fresh weights from the device's generator.
    pub fn new(c: &UnetConfig, device: &Device) -> Self {
        let enc: Vec<usize> = ENCODER.iter().map(|&n| c.channels(n)).collect();
        let stem_ch = c.channels(64);
        let mut blocks = Vec::new();
        let mut cin = stem_ch;
        for (i, &cout) in enc.iter().enumerate() {
            blocks.push(Basic::new(cin, cout, if i == 0 { 1 } else { 2 }, device));
            blocks.push(Basic::new(cout, cout, 1, device));
            cin = cout;
        }
        let skips = [enc[2], enc[1], enc[0], stem_ch, usize::from(c.input_skip)];
        let mut ups = Vec::new();
        let mut cy = enc[3];
        for (cs, n) in skips.into_iter().zip(DECODER) {
            let cout = c.decoder_channels(n);
            ups.push(Up {
                c1: ConvBn::new(cy + cs, cout, 3, 1, device),
                c2: ConvBn::new(cout, cout, 3, 1, device),
            });
            cy = cout;
        }
        Self {
            stem: ConvBn::new(1, stem_ch, 7, 2, device),
            blocks,
            ups,
            head: conv(cy, c.classes, 3, 1, true, device),
        }
    }

    /// Fresh weights drawn from `seed` alone (not the device's shared generator, so
    /// that runs in parallel threads of one process start alike): every convolution's
    /// weights uniform in +-1/sqrt(fan_in) (burn's default bound), the head's bias
    /// zero, batch norms at identity. Built on `device` (autodiff or not).
    pub fn seeded(c: &UnetConfig, seed: u64, device: &Device) -> Self {
        let plain = Device::flex();
        let mut init = Init {
            rng: Rng::stream(seed, 6),
            device: plain.clone(),
        };
        let mut model = Self::new(c, &plain).map(&mut init);
        if let Some(bias) = &model.head.bias {
            let zeros = Tensor::<1>::zeros([c.classes], &plain);
            model.head.bias = Some(Param::initialized(bias.id, zeros));
        }
        Self::new(c, device).load_record(model.into_record())
    }

    /// Whether the last decoder block takes the frame (`UnetConfig::input_skip`): its
    /// input has one channel more than the block before it gives.
    pub fn takes_frame(&self) -> bool {
        match self.ups.as_slice() {
            [.., before, last] => {
                let [_, cin, _, _] = last.c1.conv.weight.dims();
                let [cout, _, _, _] = before.c2.conv.weight.dims();
                cin == cout + 1
            }
            _ => false,
        }
    }

    /// Logits [B, K, S, S] of frames [B, 1, S, S].
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let frame = self.takes_frame().then(|| x.clone());
        let f1 = self.stem.forward(x, true);
        let mut h = max_pool2d(
            f1.clone(),
            MaxPoolOptions::new([3, 3])
                .with_stride([2, 2])
                .with_padding([1, 1]),
        );
        let mut features = Vec::with_capacity(4);
        for pair in self.blocks.chunks(2) {
            for b in pair {
                h = b.forward(h);
            }
            features.push(h.clone());
        }
        // Skips from the deepest but one: f4, f3, f2, then the stem's f1, then none.
        let f5 = features.pop().expect("four stages");
        let mut skips: Vec<Option<Tensor<4>>> = features.into_iter().rev().map(Some).collect();
        skips.push(Some(f1));
        skips.push(frame);
        let mut y = f5;
        for (up, skip) in self.ups.iter().zip(skips) {
            let [_, _, h, w] = y.dims();
            y = interpolate(
                y,
                InterpolateOptions::new(InterpolateMode::Nearest).with_output_size([h * 2, w * 2]),
            );
            if let Some(s) = skip {
                y = Tensor::cat(vec![y, s], 1);
            }
            y = up.c1.forward(y, true);
            y = up.c2.forward(y, true);
        }
        conv::forward(&self.head, y)
    }
}

/// Draws every convolution's weights (the 4-D parameters) from a seeded generator.
struct Init {
    rng: Rng,
    device: Device,
}

impl ModuleMapper for Init {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        if D != 4 {
            return param;
        }
        let (rng, device) = (&mut self.rng, &self.device);
        param.map(|t| {
            let dims = t.dims();
            let fan_in: usize = dims[1..].iter().product();
            let bound = 1.0 / (fan_in.max(1) as f64).sqrt();
            let n: usize = dims.iter().product();
            let values: Vec<f32> = (0..n).map(|_| rng.range(-bound, bound) as f32).collect();
            Tensor::from_data(TensorData::new(values, dims), device)
        })
    }
}

/// Parameters of a network of shape `c`.
pub fn parameter_count(c: &UnetConfig) -> usize {
    Unet::new(c, &Device::flex()).num_params()
}
