//! `harl quantize`: a float UNet made a static QDQ int8 model, calibrated on the camera
//! frames of logs.
//!
//! The frames go through harl's own preprocessing (so calibration sees what labelling
//! will), spread evenly over the logs ([`calibration_frames`]). The float model runs in
//! tract with every activation to calibrate as an extra output, one single-threaded state
//! per thread: a first pass takes each activation's range, a second (for `percentile`
//! and `entropy`) its histogram ([`calibrate`]). [`qdq`] writes the quantized graph. The
//! result is checked against harl's model contract and its maps against the float
//! model's on a share of the calibration frames before the file is written (atomically:
//! a failed run leaves nothing).

pub mod bench;
pub mod calibrate;
pub mod qdq;

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

use prost::Message;
use tract_onnx::prelude::*;

use crate::config::Config;
use crate::decode::{ChannelDecoder, Decoded, Role};
use crate::error::Error;
use crate::mcap_io::walk::{self, Record};
use crate::segment::engine::{ModelError, read_model};
use crate::segment::preprocess::{argmax_map, normalised_input, to_grey};
use crate::segment::tract::first_line;
use calibrate::{Histogram, Method, QParams, Range};

/// What to quantize and how.
#[derive(Debug, Clone)]
pub struct Options {
    /// The float model.
    pub model: PathBuf,
    /// Logs whose camera frames calibrate it.
    pub calibrate: Vec<PathBuf>,
    /// The int8 model to write.
    pub output: PathBuf,
    /// How activation ranges are chosen.
    pub method: Method,
    /// The quantile for [`Method::Percentile`], in percent.
    pub percentile: f64,
    /// Calibration frames, spread evenly over the logs.
    pub frames: usize,
    /// Threads (one tract state each).
    pub threads: usize,
    /// Activations left float (mixed precision).
    pub keep_float: Vec<String>,
    /// The weights' int8 levels.
    pub weights: qdq::WeightRange,
}

/// What a run did.
#[derive(Debug, Clone)]
pub struct Summary {
    /// Calibration frames used.
    pub frames: usize,
    /// Convolutions made int8.
    pub convolutions: usize,
    /// Activations quantized.
    pub activations: usize,
    /// Share of pixels whose class the int8 model gives as the float model does, on
    /// the checked calibration frames.
    pub agreement: f64,
    /// Frames that agreement was measured on.
    pub checked: usize,
    /// Size of the written file.
    pub bytes: usize,
}

/// Progress of a stage: its name, items done, items in all.
pub type Progress<'a> = &'a (dyn Fn(&str, usize, usize) + Sync);

fn model_err(path: &Path, m: impl Into<String>) -> Error {
    Error::Model(ModelError::new(path, m))
}

/// The camera frames on the configuration's camera topic of `logs`, `want` of them
/// (or all when there are fewer) spread evenly over all the logs' frames in order,
/// preprocessed for the model. The logs are read twice: once to count, once to decode.
pub fn calibration_frames(
    logs: &[PathBuf],
    want: usize,
    config: &Config,
) -> Result<Vec<Vec<f32>>, Error> {
    let camera = config.topics.camera.clone();
    let mut counts = Vec::with_capacity(logs.len());
    for log in logs {
        let mut n = 0usize;
        walk::each(log, &mut |r| {
            if let Record::Message(chan, _, _) = r
                && chan.topic == camera
            {
                n += 1;
            }
            Ok(())
        })?;
        counts.push(n);
    }
    let total: usize = counts.iter().sum();
    if total == 0 {
        let files: Vec<String> = logs.iter().map(|l| l.display().to_string()).collect();
        return Err(Error::Invalid {
            file: files.join(", "),
            what: format!("expected camera frames on {camera} to calibrate with, found none"),
        });
    }
    // Frame i of the `want` is frame floor(i * total / want) of them all.
    let want = want.clamp(1, total);
    let size = config.model.input_size as usize;
    let mut frames = Vec::new();
    let mut index = 0usize;
    for log in logs {
        let file = log.display().to_string();
        let mut decoder: Option<ChannelDecoder> = None;
        walk::each(log, &mut |r| {
            match r {
                Record::Channel(chan) if chan.topic == camera => {
                    decoder = Some(chan.decoder(Role::Camera, config, &file)?);
                }
                Record::Message(chan, log_time, data) if chan.topic == camera => {
                    let take = frames.len() < want && index == frames.len() * total / want;
                    index += 1;
                    if let (true, Some(d)) = (take, decoder.as_ref()) {
                        let decoded = d.decode(log_time, data).map_err(|source| Error::Decode {
                            file: file.clone(),
                            source,
                        })?;
                        if let Decoded::Frame(frame) = decoded {
                            let grey = to_grey(&frame.image, config.model.luma).map_err(|m| {
                                Error::Invalid {
                                    file: file.clone(),
                                    what: format!(
                                        "{camera} message at log_time {log_time} ns: expected a camera image, found {m}"
                                    ),
                                }
                            })?;
                            frames.push(normalised_input(&grey, size, &config.model));
                        }
                    }
                }
                _ => {}
            }
            Ok(())
        })?;
    }
    Ok(frames)
}

/// The float model as a tract plan whose outputs are `tensors`.
fn probe_plan(
    path: &Path,
    bytes: &[u8],
    tensors: &[String],
    size: usize,
) -> Result<Arc<TypedSimplePlan>, Error> {
    let model = tract_onnx::onnx()
        .model_for_read(&mut &bytes[..])
        .and_then(|m| m.with_outputs_by_name(tensors))
        .and_then(|m| m.with_input_fact(0, f32::fact([1, 1, size, size]).into()))
        .and_then(|m| m.into_optimized())
        .and_then(|m| m.into_runnable())
        .map_err(|e| {
            model_err(
                path,
                format!("cannot run the model for calibration: {}", first_line(e)),
            )
        })?;
    Ok(model)
}

/// Shares `frames` out over `threads` threads. Each thread opens its own worker state
/// with `open` (engine states are not shared) and folds its frames into its own `T`
/// with `step`; the folds are returned. `progress` hears `stage` after every frame.
fn share_frames<S, T: Send>(
    frames: &[Vec<f32>],
    threads: usize,
    stage: &str,
    progress: Progress<'_>,
    open: impl Fn() -> Result<(S, T), String> + Sync,
    step: impl Fn(&mut S, &mut T, &[f32]) -> Result<(), String> + Sync,
) -> Result<Vec<T>, String> {
    let done = AtomicUsize::new(0);
    let next = AtomicUsize::new(0);
    progress(stage, 0, frames.len());
    std::thread::scope(|scope| {
        let handles: Vec<_> = (0..threads.max(1))
            .map(|_| {
                let (done, next, open, step) = (&done, &next, &open, &step);
                scope.spawn(move || -> Result<T, String> {
                    let (mut state, mut acc) = open()?;
                    while let Some(frame) = frames.get(next.fetch_add(1, Ordering::Relaxed)) {
                        step(&mut state, &mut acc, frame)?;
                        let d = done.fetch_add(1, Ordering::Relaxed) + 1;
                        progress(stage, d, frames.len());
                    }
                    Ok(acc)
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().map_err(|_| format!("a {stage} thread panicked"))?)
            .collect()
    })
}

/// The probe plan and the frames it runs on.
struct Probe<'a> {
    plan: &'a Arc<TypedSimplePlan>,
    frames: &'a [Vec<f32>],
    size: usize,
    threads: usize,
    progress: Progress<'a>,
}

/// Runs the probe plan on every frame and hands `f` its outputs; each thread folds into
/// its own `T`, and the folds are returned.
fn over_frames<T: Send>(
    probe: &Probe<'_>,
    stage: &str,
    init: impl Fn() -> T + Sync,
    f: impl Fn(&mut T, &[&[f32]]) + Sync,
) -> Result<Vec<T>, String> {
    let size = probe.size;
    share_frames(
        probe.frames,
        probe.threads,
        stage,
        probe.progress,
        || {
            Ok((
                TypedSimpleState::new(probe.plan).map_err(first_line)?,
                init(),
            ))
        },
        |state, acc, frame| {
            let input = Tensor::from_shape(&[1, 1, size, size], frame).map_err(first_line)?;
            let out = state.run(tvec!(input.into())).map_err(first_line)?;
            let slices = out
                .iter()
                .map(|t| {
                    t.try_as_plain_ram()
                        .and_then(|p| p.as_slice::<f32>())
                        .map_err(first_line)
                })
                .collect::<Result<Vec<_>, _>>()?;
            f(acc, &slices);
            Ok(())
        },
    )
}

/// The threads' folds merged into the first.
fn merged<T>(parts: Vec<Vec<T>>, merge: impl Fn(&mut T, &T)) -> Vec<T> {
    let mut it = parts.into_iter();
    let mut first = it.next().unwrap_or_default();
    for part in it {
        for (a, b) in first.iter_mut().zip(&part) {
            merge(a, b);
        }
    }
    first
}

/// Calibrates and writes the int8 model.
pub fn run(options: &Options, config: &Config, progress: Progress<'_>) -> Result<Summary, Error> {
    let path = options.model.as_path();
    let file = read_model(path)?;
    // The float model must meet the contract before anything else is done; it is kept
    // for the check of the written model's maps.
    let float = crate::segment::tract::TractEngine::load(path, &file.bytes, config)?;
    let model = tract_onnx::pb::ModelProto::decode(&file.bytes[..])
        .map_err(|e| model_err(path, format!("expected an ONNX model, found {e}")))?;
    let keep: std::collections::HashSet<String> = options.keep_float.iter().cloned().collect();
    let plan = qdq::plan(&model, &keep).map_err(|m| model_err(path, m))?;
    let tensors = plan.calibrated();
    let size = config.model.input_size as usize;
    let frames = calibration_frames(&options.calibrate, options.frames, config)?;
    let probe = probe_plan(path, &file.bytes, &tensors, size)?;
    let failed = |m: String| model_err(path, format!("calibration failed: {m}"));
    let threads = options.threads.max(1);
    let run = Probe {
        plan: &probe,
        frames: &frames,
        size,
        threads,
        progress,
    };
    // The logits: only values that can decide an argmax are worth levels, so their
    // range starts at the runner-up logit's low quantile, not at the least likely class.
    // Its statistics sit after the tensors', in slot `n`.
    let (classes, n) = (config.classes.count as usize, tensors.len());
    let logits = tensors.iter().position(|t| plan.is_output(t));
    let each = |outs: &[&[f32]], f: &mut dyn FnMut(usize, &[f32])| {
        for (i, o) in outs.iter().enumerate() {
            f(i, o);
        }
        if let Some(i) = logits {
            f(n, &runner_up(outs[i], classes));
        }
    };
    let ranges = over_frames(
        &run,
        "ranges",
        || vec![Range::default(); n + 1],
        |acc, outs| each(outs, &mut |i, v| acc[i].add(v)),
    )
    .map_err(failed)?;
    let range = merged(ranges, Range::merge);
    let hists: Option<Vec<Histogram>> = if options.method.needs_histogram() {
        let abs = options.method == Method::Entropy;
        let parts = over_frames(
            &run,
            "histograms",
            || {
                let mut h: Vec<Histogram> =
                    range[..n].iter().map(|r| Histogram::new(r, abs)).collect();
                h.push(Histogram::new(&range[n], false));
                h
            },
            |acc, outs| each(outs, &mut |i, v| acc[i].add(v)),
        )
        .map_err(failed)?;
        Some(merged(parts, Histogram::merge))
    } else {
        None
    };
    let mut params = HashMap::new();
    for (i, t) in tensors.iter().enumerate() {
        let (mut lo, hi) = calibrate::choose(
            options.method,
            &range[i],
            hists.as_ref().map(|h| &h[i]),
            options.percentile,
        );
        if logits == Some(i) {
            let by = match options.method {
                Method::Minmax => Method::Minmax,
                _ => Method::Percentile,
            };
            let (floor, _) = calibrate::choose(
                by,
                &range[n],
                hists.as_ref().map(|h| &h[n]),
                options.percentile,
            );
            lo = lo.max(floor.min(hi));
        }
        params.insert(t.clone(), QParams::of_range(lo, hi));
    }
    let mut metadata = BTreeMap::new();
    metadata.insert("harl.quantize.method".into(), options.method.name().into());
    if options.method == Method::Percentile {
        metadata.insert(
            "harl.quantize.percentile".into(),
            options.percentile.to_string(),
        );
    }
    metadata.insert("harl.quantize.frames".into(), frames.len().to_string());
    metadata.insert(
        "harl.quantize.weights".into(),
        options.weights.name().into(),
    );
    if !options.keep_float.is_empty() {
        metadata.insert(
            "harl.quantize.keep_float".into(),
            options.keep_float.join(" "),
        );
    }
    metadata.insert("harl.quantize.source_sha256".into(), file.sha256.clone());
    metadata.insert(
        "harl.quantize.calibrate".into(),
        options
            .calibrate
            .iter()
            .map(|p| p.display().to_string())
            .collect::<Vec<_>>()
            .join(" "),
    );
    metadata.insert(
        "harl.quantize.scheme".into(),
        "QDQ: activations uint8 per tensor, Conv weights int8 symmetric per output channel, biases int32".into(),
    );
    let quantized = qdq::rewrite(&model, &plan, &params, options.weights, &metadata)
        .map_err(|m| model_err(path, m))?;
    let bytes = quantized.encode_to_vec();
    // The written model must meet the contract too, and label as the float one does.
    let out_path = options.output.as_path();
    let int8 = crate::segment::tract::TractEngine::load(out_path, &bytes, config).map_err(|e| {
        model_err(
            path,
            format!("the quantized model does not load: {}", e.message),
        )
    })?;
    let checked: Vec<Vec<f32>> = frames
        .iter()
        .step_by(frames.len().div_ceil(32).max(1))
        .cloned()
        .collect();
    let agreement =
        agreement(&float, &int8, &checked, config, threads, progress).map_err(failed)?;
    crate::files::write_atomic(out_path, &bytes)?;
    Ok(Summary {
        frames: frames.len(),
        convolutions: plan.convolutions(),
        activations: plan.activations.len(),
        agreement,
        checked: checked.len(),
        bytes: bytes.len(),
    })
}

/// The second-largest of `classes` values at each pixel of [classes, pixels] logits.
fn runner_up(logits: &[f32], classes: usize) -> Vec<f32> {
    let plane = logits.len() / classes.max(1);
    let mut top = vec![f32::NEG_INFINITY; plane];
    let mut second = vec![f32::NEG_INFINITY; plane];
    for c in logits.chunks_exact(plane.max(1)).take(classes) {
        for ((t, s), &v) in top.iter_mut().zip(second.iter_mut()).zip(c) {
            if v > *t {
                *s = *t;
                *t = v;
            } else if v > *s {
                *s = v;
            }
        }
    }
    second
}

/// Share of pixels of `frames` whose class (argmax) `a` and `b` give alike.
pub fn agreement(
    a: &dyn crate::segment::engine::Engine,
    b: &dyn crate::segment::engine::Engine,
    frames: &[Vec<f32>],
    config: &Config,
    threads: usize,
    progress: Progress<'_>,
) -> Result<f64, String> {
    let classes = config.classes.count as usize;
    let size = config.model.input_size as usize;
    let map_size = config.classes.map_size as usize;
    let counts = share_frames(
        frames,
        threads,
        "check",
        progress,
        || {
            let sa = a.session().map_err(|e| e.message)?;
            let sb = b.session().map_err(|e| e.message)?;
            Ok(((sa, sb), (0u64, 0u64)))
        },
        |(sa, sb), (same, all), frame| {
            let ma = argmax_map(&sa.logits(frame)?, classes, size, size, map_size);
            let mb = argmax_map(&sb.logits(frame)?, classes, size, size, map_size);
            *same += ma
                .data
                .iter()
                .zip(mb.data.iter())
                .filter(|(x, y)| x == y)
                .count() as u64;
            *all += ma.data.len() as u64;
            Ok(())
        },
    )?;
    let (same, all) = counts.iter().fold((0, 0), |(s, a), (x, y)| (s + x, a + y));
    Ok(if all == 0 {
        1.0
    } else {
        same as f64 / all as f64
    })
}
