//! The training run: held-out episodes, the shuffle buffer, the paper's recipe,
//! validation, checkpoints, and the export at the end.
//!
//! The run's files sit beside the model, in `UNET.train/` for `--out UNET.onnx`:
//! `metrics.jsonl` (a line every `log_every` steps with the losses; a line after each
//! validation with pixel accuracy, mean IoU and the IoU of every class present),
//! `checkpoint/` (weights, Adam's state, the step and the sampler's state, replaced
//! whole each time) and, last, `summary.json`. The model itself is written only at the
//! end, to a temporary name renamed into place, so `--out` holds a finished model or
//! nothing.
//!
//! Reading: one pass counts each episode's frames (nothing decoded), the split holds
//! `heldout` of the episodes out (at least one when there are two), and validation
//! keeps at most `val_frames` frames spread evenly over them, decoded once. Training
//! frames stream from the other episodes on a reader thread, pass after pass, into a
//! shuffle buffer of `buffer` frames with `refresh` fresh frames swapped in each step.

use std::io::{BufReader, Write};
use std::ops::ControlFlow;
use std::path::{Path, PathBuf};
use std::time::Instant;

use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams};
use burn::tensor::{Device, Tensor, TensorData};
use harl::Config;
use harl::sim::rng::Rng;

use super::augment::{Augment, FocusOn, Window};
use super::frames::{FrameCounts, FrameReader, Sample};
use super::loss::{Confusion, host_loss};
use super::unet::{Unet, UnetConfig};
use super::{CLASS_NAMES, export};
use crate::algo::{load_module, load_optimizer, save_module, save_optimizer};
use crate::feed::Shuffled;
use crate::fit::{
    FitError, commit_checkpoint, fresh_checkpoint, recover_checkpoint, split, write_atomic,
};

/// What `harl-train segment` was asked.
#[derive(Debug, Clone)]
pub struct SegmentOptions {
    /// The network's width (classes and input size come from harl's configuration).
    pub width: f64,
    /// The fewest channels of a decoder block.
    pub decoder_min: usize,
    /// The last decoder block also takes the input frame.
    pub input_skip: bool,
    /// Gradient steps.
    pub steps: u64,
    /// Frames per step.
    pub batch_size: usize,
    /// Adam's initial learning rate, divided by 10 after each third of the run.
    pub learning_rate: f64,
    /// Weight of the Dice term beside the cross-entropy.
    pub dice_weight: f64,
    /// Seed of the initialisation, the split, the sampling and the augmentation.
    pub seed: u64,
    /// Frames the shuffle buffer holds.
    pub buffer: usize,
    /// Fresh frames swapped into the buffer each step.
    pub refresh: usize,
    /// The augmentation (`Augment::OFF` for none).
    pub augment: Augment,
    /// Side of the square a training sample is cut from, a multiple of 32 (`None`:
    /// the whole frame).
    pub crop: Option<usize>,
    /// Share of the crops centred on a pedestrian pixel (when the frame has one).
    pub focus: f64,
    /// How that pixel is drawn.
    pub focus_on: FocusOn,
    /// Share of episodes held out for validation.
    pub heldout: f64,
    /// Most validation frames.
    pub val_frames: usize,
    /// A validation every this many steps (and at the end).
    pub val_every: u64,
    /// A loss line every this many steps.
    pub log_every: u64,
    /// A checkpoint every this many steps (and at the end or when stopped).
    pub checkpoint_every: u64,
    /// Continue from the run's checkpoint.
    pub resume: bool,
    /// UNET.onnx.
    pub out: PathBuf,
}

impl Default for SegmentOptions {
    fn default() -> Self {
        Self {
            width: UnetConfig::default().width,
            decoder_min: UnetConfig::default().decoder_min,
            input_skip: false,
            steps: 3000,
            batch_size: 8,
            learning_rate: 1e-3,
            dice_weight: 1.0,
            seed: 0,
            buffer: 512,
            refresh: 8,
            augment: Augment::default(),
            crop: None,
            focus: 0.0,
            focus_on: FocusOn::Pixels,
            heldout: 0.1,
            val_frames: 200,
            val_every: 500,
            log_every: 25,
            checkpoint_every: 250,
            resume: false,
            out: PathBuf::from("unet.onnx"),
        }
    }
}

impl SegmentOptions {
    /// The run's directory: `UNET.train` beside `UNET.onnx`.
    pub fn run_dir(&self) -> PathBuf {
        self.out.with_extension("train")
    }

    /// Checks the numbers before any work.
    pub fn validate(&self) -> Result<(), String> {
        if self.steps == 0 || self.batch_size == 0 || self.buffer < self.batch_size {
            return Err(
                "--steps, --batch-size: expected at least 1, and a buffer of at least a batch"
                    .into(),
            );
        }
        if !(self.learning_rate > 0.0 && self.learning_rate.is_finite()) {
            return Err(format!(
                "--learning-rate: expected a positive rate, found {}",
                self.learning_rate
            ));
        }
        if !(self.dice_weight >= 0.0 && self.dice_weight.is_finite()) {
            return Err(format!(
                "--dice-weight: expected a finite weight of at least 0, found {}",
                self.dice_weight
            ));
        }
        if let Some(crop) = self.crop
            && (crop < 32 || !crop.is_multiple_of(32))
        {
            return Err(format!(
                "--crop: expected a multiple of 32 of at least 32, found {crop}"
            ));
        }
        if !(0.0..=1.0).contains(&self.focus) {
            return Err(format!(
                "--focus: expected a share in [0, 1], found {}",
                self.focus
            ));
        }
        if !(0.0..1.0).contains(&self.heldout) {
            return Err(format!(
                "--heldout: expected a share in [0, 1), found {}",
                self.heldout
            ));
        }
        if self.val_every == 0 || self.log_every == 0 || self.checkpoint_every == 0 {
            return Err("--val-every, --log-every, --checkpoint-every: expected at least 1".into());
        }
        if self.out.extension().is_some_and(|e| e == "train") {
            return Err(format!(
                "--out {}: expected a model file name such as unet.onnx",
                self.out.display()
            ));
        }
        Ok(())
    }
}

/// What a finished run reports (also `summary.json`).
#[derive(Debug, Clone, serde::Serialize)]
pub struct SegmentSummary {
    /// The model written.
    pub out: String,
    /// The network.
    pub unet: UnetConfig,
    /// Parameters of the exported model (batch norms folded).
    pub parameters: usize,
    /// Steps trained in all (across resumes).
    pub steps: u64,
    /// Frames with a map in the logs, and in the held-out episodes.
    pub frames: u64,
    /// See `frames`.
    pub heldout_frames: u64,
    /// Episodes in the logs, and held out.
    pub episodes: usize,
    /// See `episodes`.
    pub heldout_episodes: usize,
    /// Frames used for validation.
    pub val_frames: usize,
    /// Training samples (frames, or crops with `--crop`) per second over this
    /// invocation's steps (reading included).
    pub frames_per_s: f64,
    /// Wall time of the whole run, s (across resumes).
    pub wall_s: f64,
    /// Loss (cross-entropy + weighted Dice) of the first and the last logged stretch.
    pub first_loss: f64,
    /// See `first_loss`.
    pub last_loss: f64,
    /// The last validation: pixel accuracy, mean IoU, IoU per class present.
    pub validation: Option<serde_json::Value>,
}

/// The sampler's and the run's position, saved with a checkpoint.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
struct State {
    step: u64,
    rng: u64,
    metrics_lines: u64,
    wall_s: f64,
    first_loss: Option<f64>,
    /// Sums of the loss terms since the last metrics line, and their count.
    pending: [f64; 3],
    pending_steps: u64,
    width: f64,
    #[serde(default)]
    decoder_min: usize,
    #[serde(default)]
    input_skip: bool,
    seed: u64,
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> FitError + '_ {
    move |e| FitError::Io(format!("{}: {e}", path.display()))
}

fn open(log: &Path) -> Result<BufReader<std::fs::File>, String> {
    std::fs::File::open(log)
        .map(BufReader::new)
        .map_err(|e| format!("{}: cannot open: {e}", log.display()))
}

/// Counts every log's frames per episode; the first episode of each log.
fn count(logs: &[PathBuf], config: &Config) -> Result<(FrameCounts, Vec<u64>), String> {
    let mut reader = FrameReader::new(config);
    let mut firsts = Vec::with_capacity(logs.len());
    for log in logs {
        firsts.push(reader.counts.per_episode.len() as u64);
        reader.read_log(open(log)?, &log.display().to_string(), &mut |_| Ok(true))?;
    }
    Ok((reader.counts, firsts))
}

/// Validation frames: every k-th frame of the held-out episodes, at most `most`.
fn validation_set(
    logs: &[PathBuf],
    firsts: &[u64],
    counts: &FrameCounts,
    heldout: &[bool],
    most: usize,
    config: &Config,
) -> Result<Vec<Sample>, String> {
    let total: u64 = (0..heldout.len())
        .filter(|&e| heldout[e])
        .map(|e| counts.per_episode[e])
        .sum();
    if total == 0 || most == 0 {
        return Ok(Vec::new());
    }
    let every = total.div_ceil(most as u64);
    let mut seen = 0u64;
    let mut out = Vec::new();
    for (i, log) in logs.iter().enumerate() {
        let first = firsts[i] as usize;
        let last = firsts.get(i + 1).map_or(heldout.len(), |&n| n as usize);
        if !heldout[first..last].iter().any(|&h| h) {
            continue;
        }
        let mut reader = FrameReader::new(config);
        reader.counts.per_episode.resize(first, 0);
        reader.read_log(open(log)?, &log.display().to_string(), &mut |pair| {
            if heldout[pair.episode as usize] {
                if seen.is_multiple_of(every) && out.len() < most {
                    out.push(pair.decode()?);
                }
                seen += 1;
            }
            Ok(true)
        })?;
    }
    Ok(out)
}

/// One pass over the training episodes' frames: each to `send`.
fn pass(
    logs: Vec<PathBuf>,
    config: Config,
    heldout: Vec<bool>,
) -> impl FnMut(&mut dyn FnMut(Sample) -> bool) -> Result<(), FitError> + Send + 'static {
    move |send| {
        let mut reader = FrameReader::new(&config);
        for log in &logs {
            let mut listening = true;
            let source = open(log).map_err(FitError::Input)?;
            reader
                .read_log(source, &log.display().to_string(), &mut |pair| {
                    if heldout.get(pair.episode as usize).copied().unwrap_or(false) {
                        return Ok(true);
                    }
                    listening = send(pair.decode()?);
                    Ok(listening)
                })
                .map_err(FitError::Input)?;
            if !listening {
                break;
            }
        }
        Ok(())
    }
}

/// The learning rate at `step` (1-based) of `steps`: the paper's step schedule.
pub fn learning_rate(initial: f64, step: u64, steps: u64) -> f64 {
    let third = (step.saturating_sub(1) * 3 / steps.max(1)).min(2);
    initial / 10f64.powi(third as i32)
}

/// The argmax maps of `images` (each `side * side`) under the model in inference
/// mode, batches of `batch`.
pub fn predict(
    model: &Unet,
    images: &[&[f32]],
    side: usize,
    batch: usize,
    classes: usize,
) -> Vec<Vec<u8>> {
    let device = Device::flex();
    let mut out = Vec::with_capacity(images.len());
    for chunk in images.chunks(batch.max(1)) {
        let mut data = Vec::with_capacity(chunk.len() * side * side);
        for im in chunk {
            data.extend_from_slice(im);
        }
        let x =
            Tensor::<4>::from_data(TensorData::new(data, [chunk.len(), 1, side, side]), &device);
        let logits: Vec<f32> = model
            .forward(x)
            .into_data()
            .try_to_vec::<f32>()
            .unwrap_or_default();
        let plane = side * side;
        for b in 0..chunk.len() {
            let z = &logits[b * classes * plane..][..classes * plane];
            let mut best = vec![f32::NEG_INFINITY; plane];
            let mut map = vec![0u8; plane];
            for (k, zk) in z.chunks_exact(plane).enumerate() {
                for ((m, bst), &v) in map.iter_mut().zip(best.iter_mut()).zip(zk) {
                    if v > *bst {
                        *bst = v;
                        *m = k as u8;
                    }
                }
            }
            out.push(map);
        }
    }
    out
}

/// Scores `model` on `samples`: a JSON object of pixel accuracy, mean IoU over the
/// classes present and the IoU of each class present, by name.
pub fn score(
    model: &Unet,
    samples: &[Sample],
    side: usize,
    classes: usize,
) -> (Confusion, serde_json::Value) {
    let images: Vec<&[f32]> = samples.iter().map(|s| &s.image[..]).collect();
    let predicted = predict(model, &images, side, 8, classes);
    let mut confusion = Confusion::new(classes);
    for (s, p) in samples.iter().zip(&predicted) {
        confusion.add(&s.map, p);
    }
    let json = confusion_json(&confusion);
    (confusion, json)
}

/// The scores of a confusion as JSON.
pub fn confusion_json(c: &Confusion) -> serde_json::Value {
    let iou = c.iou();
    let mut per = serde_json::Map::new();
    for (k, v) in iou.iter().enumerate() {
        if c.truth_pixels(k) > 0
            && let Some(v) = v
        {
            per.insert(class_name(k), serde_json::json!(v));
        }
    }
    serde_json::json!({
        "pixel_accuracy": c.pixel_accuracy(),
        "mean_iou": c.mean_iou(),
        "iou": per,
    })
}

/// A class's name in harl's table (METHOD.md section 2), or its id.
pub fn class_name(k: usize) -> String {
    CLASS_NAMES
        .get(k)
        .map_or_else(|| format!("class {k}"), |s| (*s).to_string())
}

/// Trains (or resumes) and writes the model. `progress` hears of each step; breaking
/// stops the run after a checkpoint ([`FitError::Interrupted`]). A fresh run that
/// fails before its first checkpoint leaves nothing behind.
pub fn train(
    logs: &[PathBuf],
    config: &Config,
    options: &SegmentOptions,
    progress: &mut dyn FnMut(Progress) -> ControlFlow<()>,
) -> Result<SegmentSummary, FitError> {
    let dir = options.run_dir();
    let existed = dir.exists();
    let result = run(logs, config, options, progress);
    if result.is_err() && !existed && !dir.join("checkpoint").join("state.json").exists() {
        let _ = std::fs::remove_dir_all(&dir);
    }
    result
}

fn run(
    logs: &[PathBuf],
    config: &Config,
    options: &SegmentOptions,
    progress: &mut dyn FnMut(Progress) -> ControlFlow<()>,
) -> Result<SegmentSummary, FitError> {
    options.validate().map_err(FitError::Usage)?;
    let unet = UnetConfig {
        width: options.width,
        decoder_min: options.decoder_min,
        input_skip: options.input_skip,
        classes: config.classes.count as usize,
        input: config.model.input_size as usize,
    };
    unet.validate().map_err(FitError::Usage)?;
    if let Some(crop) = options.crop
        && crop > unet.input
    {
        return Err(FitError::Usage(format!(
            "--crop: expected at most the input size {}, found {crop}",
            unet.input
        )));
    }
    let (out, dir) = (&options.out, options.run_dir());
    let ckpt = dir.join("checkpoint");
    if options.resume {
        if !recover_checkpoint(&ckpt)? {
            return Err(FitError::Usage(format!(
                "--resume: {} holds no checkpoint",
                dir.display()
            )));
        }
    } else if out.exists() || dir.exists() {
        return Err(FitError::Usage(format!(
            "{}: a model or a run is there already: choose another --out, or --resume",
            if out.exists() { out } else { &dir }.display()
        )));
    }
    progress(Progress::Reading).is_continue();
    let (counts, firsts) = count(logs, config).map_err(FitError::Input)?;
    if counts.pairs() == 0 {
        return Err(FitError::Input(format!(
            "{}: expected camera frames with ground-truth maps ({} and {} at the same log time), found none",
            logs.iter()
                .map(|p| p.display().to_string())
                .collect::<Vec<_>>()
                .join(", "),
            config.topics.camera,
            config.topics.semantic
        )));
    }
    let episodes = counts.per_episode.len();
    let heldout = split(episodes as u32, options.seed, options.heldout, None).heldout;
    let heldout_frames: u64 = (0..episodes)
        .filter(|&e| heldout[e])
        .map(|e| counts.per_episode[e])
        .sum();
    if heldout_frames == counts.pairs() {
        return Err(FitError::Input(
            "every frame is in a held-out episode: lower --heldout".into(),
        ));
    }
    let val = validation_set(logs, &firsts, &counts, &heldout, options.val_frames, config)
        .map_err(FitError::Input)?;

    let ad = Device::flex().autodiff();
    let mut model = Unet::seeded(&unet, options.seed, &ad);
    let mut opt = AdamConfig::new().with_epsilon(1e-8).init();
    let mut state = State {
        step: 0,
        rng: Rng::stream(options.seed, 5).state(),
        metrics_lines: 0,
        wall_s: 0.0,
        first_loss: None,
        pending: [0.0; 3],
        pending_steps: 0,
        width: options.width,
        decoder_min: options.decoder_min,
        input_skip: options.input_skip,
        seed: options.seed,
    };
    let metrics_path = dir.join("metrics.jsonl");
    if options.resume {
        let text = std::fs::read_to_string(ckpt.join("state.json")).map_err(io_err(&ckpt))?;
        state = serde_json::from_str(&text)
            .map_err(|e| FitError::Usage(format!("{}: {e}", ckpt.join("state.json").display())))?;
        if state.width != options.width
            || state.decoder_min != options.decoder_min
            || state.input_skip != options.input_skip
            || state.seed != options.seed
        {
            let skip = |on: bool| if on { "an input skip" } else { "no input skip" };
            return Err(FitError::Usage(format!(
                "--resume: the run in {} has width {}, decoder-min {}, {} and seed {}, not {}, {}, {} and {}",
                dir.display(),
                state.width,
                state.decoder_min,
                skip(state.input_skip),
                state.seed,
                options.width,
                options.decoder_min,
                skip(options.input_skip),
                options.seed
            )));
        }
        if state.step >= options.steps {
            return Err(FitError::Usage(format!(
                "--resume: the run in {} is at step {} already: ask for more --steps",
                dir.display(),
                state.step
            )));
        }
        model = load_module(model, &ckpt.join("unet.bpk")).map_err(FitError::Usage)?;
        opt = load_optimizer(opt, &ckpt.join("adam.bpk")).map_err(FitError::Usage)?;
        truncate_lines(&metrics_path, state.metrics_lines)?;
    } else {
        std::fs::create_dir_all(&dir).map_err(io_err(&dir))?;
        std::fs::write(&metrics_path, b"").map_err(io_err(&metrics_path))?;
    }
    let mut metrics = std::fs::OpenOptions::new()
        .append(true)
        .open(&metrics_path)
        .map_err(io_err(&metrics_path))?;
    let line = |metrics: &mut std::fs::File, state: &mut State, v: serde_json::Value| {
        state.metrics_lines += 1;
        writeln!(metrics, "{v}").map_err(io_err(&metrics_path))
    };

    let mut feed = Shuffled::fill(
        "segment-frames",
        32,
        options.buffer,
        pass(logs.to_vec(), config.clone(), heldout.clone()),
        || FitError::Input("no training frames outside the held-out episodes".into()),
        &mut |n| {
            if n.is_multiple_of(16) {
                progress(Progress::Filling(n)).is_continue();
            }
        },
    )?;

    let (side, classes) = (unet.input, unet.classes);
    let crop = options.crop.unwrap_or(side);
    let plane = crop * crop;
    let focus_classes = &config.classes.pedestrian;
    let norm = (config.model.mean, config.model.std);
    let mut rng = Rng::new(state.rng);
    let [mut sum, mut ce_sum, mut dice_sum] = state.pending;
    let mut since = state.pending_steps;
    let mut last_loss = state.first_loss.unwrap_or(f64::NAN);
    let mut validation = None;
    let first_step = state.step;
    let run_started = Instant::now();
    let wall_before = state.wall_s;
    let mut stopped = false;
    if state.step == 0 && !val.is_empty() {
        // The untrained network's scores: what training is measured against.
        progress(Progress::Validating).is_continue();
        let (_, scores) = score(&model.valid(), &val, side, classes);
        line(
            &mut metrics,
            &mut state,
            serde_json::json!({"step": 0, "validation": scores}),
        )?;
    }
    while state.step < options.steps {
        state.step += 1;
        let step = state.step;
        feed.refresh(options.refresh, &mut rng)?;
        let (mut images, mut maps) = (
            Vec::with_capacity(options.batch_size * plane),
            Vec::with_capacity(options.batch_size * plane),
        );
        for _ in 0..options.batch_size {
            let s = feed.pick(&mut rng);
            let window = Window::draw(
                &mut rng,
                &s.map,
                side,
                crop,
                (options.focus, options.focus_on),
                focus_classes,
            );
            options.augment.apply(
                &mut rng,
                &s.image,
                &s.map,
                side,
                window,
                norm,
                &mut images,
                &mut maps,
            );
        }
        let b = options.batch_size;
        let x = Tensor::<4>::from_data(TensorData::new(images, [b, 1, crop, crop]), &ad);
        let logits = model.forward(x);
        let values: Vec<f32> = logits
            .clone()
            .detach()
            .into_data()
            .try_to_vec::<f32>()
            .map_err(|e| FitError::Io(format!("the logits: {e:?}")))?;
        let map_refs: Vec<&[u8]> = maps.chunks_exact(plane).collect();
        let l = host_loss(&values, &map_refs, classes, plane, options.dice_weight);
        let total = l.cross_entropy + options.dice_weight * l.dice;
        if !total.is_finite() {
            return Err(FitError::Io(format!(
                "the loss is {total} at step {step}: lower --learning-rate"
            )));
        }
        let g = Tensor::<4>::from_data(TensorData::new(l.grad, [b, classes, crop, crop]), &ad);
        let surrogate = (logits * g).sum();
        let grads = GradientsParams::from_grads(surrogate.backward(), &model);
        let lr = learning_rate(options.learning_rate, step, options.steps);
        model = opt.step(lr, model, grads);
        sum += total;
        ce_sum += l.cross_entropy;
        dice_sum += l.dice;
        since += 1;
        let done = step == options.steps;
        if progress(Progress::Step(step, options.steps)).is_break() {
            stopped = true;
        }
        if step.is_multiple_of(options.log_every) || done {
            let mean = sum / since as f64;
            state.first_loss.get_or_insert(mean);
            last_loss = mean;
            let v = serde_json::json!({
                "step": step,
                "loss": mean,
                "cross_entropy": ce_sum / since as f64,
                "dice": dice_sum / since as f64,
                "learning_rate": lr,
                "frames_read": feed.read(),
                "wall_s": wall_before + run_started.elapsed().as_secs_f64(),
            });
            line(&mut metrics, &mut state, v)?;
            (sum, since, ce_sum, dice_sum) = (0.0, 0, 0.0, 0.0);
        }
        if !val.is_empty() && (step.is_multiple_of(options.val_every) || done) {
            progress(Progress::Validating).is_continue();
            let (_, scores) = score(&model.valid(), &val, side, classes);
            let v = serde_json::json!({"step": step, "validation": scores.clone()});
            line(&mut metrics, &mut state, v)?;
            validation = Some(scores);
        }
        if step.is_multiple_of(options.checkpoint_every) || done || stopped {
            state.rng = rng.state();
            (state.pending, state.pending_steps) = ([sum, ce_sum, dice_sum], since);
            state.wall_s = wall_before + run_started.elapsed().as_secs_f64();
            save_checkpoint(&model, &opt, &state, &ckpt)?;
        }
        if stopped {
            break;
        }
    }
    drop(feed);
    if stopped {
        return Err(FitError::Interrupted(state.step));
    }
    let trained = model.valid();
    let wall_s = wall_before + run_started.elapsed().as_secs_f64();
    let steps_now = state.step - first_step;
    let metadata = vec![
        ("harl.model".to_string(), "resnet18-unet".to_string()),
        ("harl.unet.width".to_string(), options.width.to_string()),
        (
            "harl.unet.decoder_min".to_string(),
            options.decoder_min.to_string(),
        ),
        (
            "harl.unet.input_skip".to_string(),
            options.input_skip.to_string(),
        ),
        ("harl.unet.classes".to_string(), classes.to_string()),
        ("harl.training.steps".to_string(), state.step.to_string()),
        ("harl.training.seed".to_string(), options.seed.to_string()),
        ("harl.training.crop".to_string(), crop.to_string()),
        ("harl.training.focus".to_string(), options.focus.to_string()),
        (
            "harl.training.focus_on".to_string(),
            options.focus_on.name().to_string(),
        ),
        (
            "harl.training.data".to_string(),
            logs.iter()
                .map(|p| p.display().to_string())
                .collect::<Vec<_>>()
                .join(" "),
        ),
    ];
    let bytes = export::export(&trained, &unet, metadata);
    let parameters = super::exported_parameters(&bytes);
    let summary = SegmentSummary {
        out: out.display().to_string(),
        unet: unet.clone(),
        parameters,
        steps: state.step,
        frames: counts.pairs(),
        heldout_frames,
        episodes,
        heldout_episodes: heldout.iter().filter(|&&h| h).count(),
        val_frames: val.len(),
        frames_per_s: (steps_now as usize * options.batch_size) as f64
            / run_started.elapsed().as_secs_f64().max(1e-9),
        wall_s,
        first_loss: state.first_loss.unwrap_or(last_loss),
        last_loss,
        validation,
    };
    let json = serde_json::to_vec_pretty(&summary).map_err(|e| FitError::Io(e.to_string()))?;
    write_atomic(&dir.join("summary.json"), &json)?;
    let tmp = out.with_extension("onnx.tmp");
    std::fs::write(&tmp, &bytes).map_err(io_err(&tmp))?;
    std::fs::rename(&tmp, out).map_err(io_err(out))?;
    Ok(summary)
}

/// What the run is doing, for a progress bar.
#[derive(Debug, Clone, Copy)]
pub enum Progress {
    /// Counting the logs' frames and decoding the validation frames.
    Reading,
    /// Frames in the shuffle buffer so far.
    Filling(usize),
    /// Step done, of all.
    Step(u64, u64),
    /// Scoring the validation frames.
    Validating,
}

fn truncate_lines(path: &Path, lines: u64) -> Result<(), FitError> {
    let text = std::fs::read_to_string(path).map_err(io_err(path))?;
    let kept: String = text.split_inclusive('\n').take(lines as usize).collect();
    std::fs::write(path, kept).map_err(io_err(path))
}

fn save_checkpoint(
    model: &Unet,
    opt: &burn::optim::ModuleOptimizer,
    state: &State,
    dir: &Path,
) -> Result<(), FitError> {
    let tmp = fresh_checkpoint(dir)?;
    // From the inference copy: saving the autodiff module drops batch norm's running
    // statistics (burn 0.22); the inference copy keeps them and loads back into an
    // autodiff module whole.
    save_module(&model.valid(), &tmp.join("unet.bpk")).map_err(FitError::Io)?;
    save_optimizer(opt, &tmp.join("adam.bpk")).map_err(FitError::Io)?;
    let json = serde_json::to_vec_pretty(state).map_err(|e| FitError::Io(e.to_string()))?;
    commit_checkpoint(&tmp, &json, dir)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_learning_rate_falls_tenfold_at_each_third() {
        let lr: Vec<f64> = [1, 100, 101, 200, 201, 300]
            .iter()
            .map(|&s| learning_rate(1e-3, s, 300))
            .collect();
        let want = [1e-3, 1e-3, 1e-4, 1e-4, 1e-5, 1e-5];
        for (a, b) in lr.iter().zip(want) {
            assert!((a - b).abs() < 1e-12, "{lr:?}");
        }
    }
}
