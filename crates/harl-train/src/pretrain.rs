//! `harl-train encoder`: the autoencoder trained on the logs' frames (reconstruction
//! loss), written as ENC_DIR/encoder.safetensors, config.toml and metrics.jsonl.
//!
//! Frames stream from the logs on a reader thread (through a bounded channel) into a
//! shuffle buffer of at most [`PretrainOptions::buffer`] frames; each step replaces
//! [`PretrainOptions::refresh`] frames of the buffer with fresh ones and trains on a
//! batch drawn from it,
//! so memory stays bounded whatever the data's size. A dataset smaller than the buffer
//! is held whole after the first pass and read once.

use std::io::{BufReader, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams};
use burn::tensor::Device;
use harl::sim::rng::Rng;

use crate::dataset::{DatasetOptions, DatasetReader};
use crate::encoder::{self, AutoEncoder, EncoderConfig};
use crate::features::{ENCODER_FORMAT, EncoderFile};
use crate::feed::Shuffled;
use crate::fit::{FitError, write_atomic};
use crate::nets::scalar;

/// What `harl-train encoder` was asked.
#[derive(Debug, Clone)]
pub struct PretrainOptions {
    /// The network's shape.
    pub config: EncoderConfig,
    /// Gradient steps.
    pub steps: u64,
    /// Frames per step.
    pub batch_size: usize,
    /// Adam's learning rate.
    pub learning_rate: f64,
    /// Seed of the initialisation and the sampling.
    pub seed: u64,
    /// Frames the shuffle buffer holds.
    pub buffer: usize,
    /// Fresh frames swapped into the buffer each step (reading a frame costs about a
    /// millisecond, a step about a second: the default passes over 32,000 frames in
    /// 1000 steps, so every log of a 100-episode dataset is seen).
    pub refresh: usize,
    /// Extra weight of the pixels of the attention's classes in the reconstruction
    /// loss: a pixel weighs `1 + object_weight * (w_ped Z_ped + w_cross Z_cross + w_veh
    /// Z_veh)` (METHOD.md section 6 weights, the frame's map); 0 for a plain mean.
    pub object_weight: f64,
    /// A metrics line every this many steps.
    pub log_every: u64,
    /// ENC_DIR.
    pub out: PathBuf,
}

impl Default for PretrainOptions {
    fn default() -> Self {
        Self {
            config: EncoderConfig::default(),
            steps: 1000,
            batch_size: 8,
            learning_rate: 1e-3,
            seed: 0,
            buffer: 1024,
            refresh: 32,
            object_weight: 0.0,
            log_every: 50,
            out: PathBuf::from("encoder"),
        }
    }
}

/// What a finished pretraining reports.
#[derive(Debug, Clone, serde::Serialize)]
pub struct PretrainSummary {
    /// Steps trained.
    pub steps: u64,
    /// Frames read from the logs.
    pub frames_read: u64,
    /// Mean reconstruction loss of the first and the last logged stretch.
    pub first_loss: f64,
    /// See `first_loss`.
    pub last_loss: f64,
    /// Wall time, s.
    pub wall_s: f64,
}

/// A frame and its map.
type Sample = (Arc<[f32]>, Arc<[u8]>);

/// Per-pixel loss weights of one frame (`side * side`) from its `size * size` map.
fn pixel_weights(map: &[u8], size: usize, side: usize, weight: &[f32; 256], out: &mut Vec<f32>) {
    for y in 0..side {
        let row = &map[(y * size / side) * size..][..size];
        out.extend((0..side).map(|x| 1.0 + weight[row[x * size / side] as usize]));
    }
}

/// One pass over the logs: each labelled frame and its map to `send`.
fn pass(
    logs: Vec<PathBuf>,
    options: DatasetOptions,
) -> impl FnMut(&mut dyn FnMut(Sample) -> bool) -> Result<(), FitError> + Send + 'static {
    move |send| {
        let mut reader = DatasetReader::new(&options);
        for log in &logs {
            let name = log.display().to_string();
            let file = std::fs::File::open(log)
                .map_err(|e| FitError::Input(format!("{name}: cannot open: {e}")))?;
            let mut listening = true;
            reader
                .read_log(BufReader::new(file), &name, &mut |t| {
                    if listening {
                        listening = send((t.obs.image.clone(), t.obs.map.clone()));
                    }
                })
                .map_err(|e| FitError::Input(e.to_string()))?;
            if !listening {
                break;
            }
        }
        Ok(())
    }
}

/// Trains the autoencoder on the logs' frames and writes ENC_DIR.
pub fn pretrain(
    logs: &[PathBuf],
    dataset: &DatasetOptions,
    options: &PretrainOptions,
    progress: &mut dyn FnMut(u64),
) -> Result<PretrainSummary, FitError> {
    let c = &options.config;
    c.validate().map_err(FitError::Usage)?;
    if options.steps == 0 || options.batch_size == 0 || options.buffer < options.batch_size {
        return Err(FitError::Usage(
            "--steps, --batch-size: expected at least 1, and a buffer of at least a batch".into(),
        ));
    }
    if !(options.object_weight >= 0.0 && options.object_weight.is_finite()) {
        return Err(FitError::Usage(format!(
            "--object-weight: expected a finite weight of at least 0, found {}",
            options.object_weight
        )));
    }
    if c.input != dataset.config.model.input_size as usize {
        return Err(FitError::Usage(format!(
            "encoder input {} differs from model.input_size {}",
            c.input, dataset.config.model.input_size
        )));
    }
    let out = &options.out;
    if out.join("config.toml").exists() {
        return Err(FitError::Usage(format!(
            "{}: an encoder is there already: choose another --out",
            out.display()
        )));
    }
    let started = Instant::now();
    let mut feed = Shuffled::fill(
        "frames",
        64,
        options.buffer,
        pass(logs.to_vec(), dataset.clone()),
        || {
            FitError::Input(format!(
                "{}: expected labelled camera frames, found none",
                logs.iter()
                    .map(|p| p.display().to_string())
                    .collect::<Vec<_>>()
                    .join(", ")
            ))
        },
        &mut |_| (),
    )?;

    let device = Device::flex();
    device.seed(options.seed);
    let ad = device.clone().autodiff();
    let mut model = AutoEncoder::new(c, &ad);
    let mut opt = AdamConfig::new().with_epsilon(1e-8).init();
    let mut rng = Rng::stream(options.seed, 4);
    std::fs::create_dir_all(out).map_err(|e| FitError::Io(format!("{}: {e}", out.display())))?;
    let metrics_path = out.join("metrics.jsonl");
    let mut metrics = std::fs::File::create(&metrics_path)
        .map_err(|e| FitError::Io(format!("{}: {e}", metrics_path.display())))?;
    let (mut sum, mut since) = (0.0, 0u64);
    let (mut first_loss, mut last_loss) = (None, 0.0);
    let fresh = options.refresh.max(1);
    let map_size = dataset.config.classes.map_size as usize;
    let mut class_weight = [0f32; 256];
    let (classes, w) = (&dataset.config.classes, &dataset.config.attention);
    for (ids, wk) in [
        (&classes.pedestrian, w.w_ped),
        (&classes.crossing, w.w_cross),
        (&classes.vehicle, w.w_veh),
    ] {
        for &id in ids {
            class_weight[id as usize] += (options.object_weight * wk) as f32;
        }
    }
    for step in 1..=options.steps {
        feed.refresh(fresh, &mut rng)?;
        let picks: Vec<&Sample> = (0..options.batch_size)
            .map(|_| feed.pick(&mut rng))
            .collect();
        let images: Vec<&[f32]> = picks.iter().map(|p| &p.0[..]).collect();
        let x = encoder::frames(&images, c.input, &ad);
        let weights = (options.object_weight > 0.0).then(|| {
            let mut w = Vec::with_capacity(picks.len() * c.input * c.input);
            for p in &picks {
                pixel_weights(&p.1, map_size, c.input, &class_weight, &mut w);
            }
            let w: Vec<&[f32]> = w.chunks_exact(c.input * c.input).collect();
            encoder::frames(&w, c.input, &ad)
        });
        let loss = model.loss(x, c.grid, weights);
        let grads = GradientsParams::from_grads(loss.backward(), &model);
        model = opt.step(options.learning_rate, model, grads);
        sum += scalar(loss.detach().without_autodiff());
        since += 1;
        progress(step);
        if step.is_multiple_of(options.log_every) || step == options.steps {
            let mean = sum / since as f64;
            first_loss.get_or_insert(mean);
            last_loss = mean;
            let line = serde_json::json!({
                "step": step,
                "reconstruction_loss": mean,
                "frames_read": feed.read(),
                "wall_s": started.elapsed().as_secs_f64(),
            });
            writeln!(metrics, "{line}")
                .map_err(|e| FitError::Io(format!("{}: {e}", metrics_path.display())))?;
            (sum, since) = (0.0, 0);
        }
    }
    let frames_read = feed.read();
    drop(feed);
    let summary = PretrainSummary {
        steps: options.steps,
        frames_read,
        first_loss: first_loss.unwrap_or(last_loss),
        last_loss,
        wall_s: started.elapsed().as_secs_f64(),
    };
    let weights = out.join("encoder.safetensors");
    let tmp = out.join("encoder.safetensors.tmp");
    encoder::save(&model.valid(), &tmp).map_err(FitError::Io)?;
    std::fs::rename(&tmp, &weights)
        .map_err(|e| FitError::Io(format!("{}: {e}", weights.display())))?;
    let file = EncoderFile {
        format: ENCODER_FORMAT,
        version: env!("CARGO_PKG_VERSION").to_string(),
        encoder: c.clone(),
        training: serde_json::json!({
            "data": logs.iter().map(|p| p.display().to_string()).collect::<Vec<_>>(),
            "steps": options.steps,
            "batch_size": options.batch_size,
            "learning_rate": options.learning_rate,
            "seed": options.seed,
            "object_weight": options.object_weight,
            "frames_read": frames_read,
            "last_loss": last_loss,
        }),
    };
    let text = toml::to_string(&file).map_err(|e| FitError::Io(e.to_string()))?;
    write_atomic(&out.join("config.toml"), text.as_bytes())?;
    Ok(summary)
}

/// True when `dir` holds a finished encoder.
pub fn exists(dir: &Path) -> bool {
    dir.join("config.toml").exists() && dir.join("encoder.safetensors").exists()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pixel_weights_follow_the_map_at_the_frames_size() {
        // A 4x4 map read for a 2x2 frame: each frame pixel takes the map's top-left
        // pixel of its 2x2 block.
        let mut weight = [0f32; 256];
        weight[12] = 20.0;
        weight[27] = 15.0;
        #[rustfmt::skip]
        let map = [
            12, 0, 27, 27,
            0,  0, 27, 27,
            0, 12,  0,  0,
            0,  0,  0, 12,
        ];
        let mut out = Vec::new();
        pixel_weights(&map, 4, 2, &weight, &mut out);
        assert_eq!(out, vec![21.0, 16.0, 1.0, 1.0]);
    }
}
