//! `harl calibrate`: the bias on a model's pedestrian logit that makes its unsafe flags
//! best match the ground truth's, measured on logs that carry ground-truth maps, and
//! the model written again with that bias in its last convolution.
//!
//! Why a bias: the unsafe flag turns on pedestrian blobs of at least `min_blob_pixels`
//! (METHOD.md section 3), and far pedestrians are a few pixels tall; a model that gives
//! them a pixel too few misses the blob and with it the frame. Raising the pedestrian
//! logit grows every predicted pedestrian: more unsafe frames found, and more flagged
//! that the truth calls safe. The trade is measured, not guessed.
//!
//! One pass over the logs: every camera frame is aligned as `harl label` aligns it; its
//! ground-truth map feeds one risk tracker, and the model's logits, once per frame,
//! feed one tracker per candidate bias (the map a bias gives is the argmax with the
//! bias added to the pedestrian plane, as `harl label` would take it from the biased
//! model). Frames with both flags count towards agreement (the same flag) and recall
//! (the truth's unsafe frames the model's flag finds). Inference runs on `threads`
//! sessions side by side, a batch of frames at a time (memory: one batch).

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use prost::Message as _;
use tract_onnx::pb::{ModelProto, StringStringEntryProto};

use crate::align::{AlignedFrame, Aligner, Event};
use crate::config::Config;
use crate::decode::{ChannelDecoder, DecodeError, Role};
use crate::error::Error;
use crate::map::ClassMap;
use crate::mcap_io::walk::{self, Record};
use crate::risk::tracker::RiskTracker;
use crate::segment::engine::{self, EngineKind, ModelError, Session};
use crate::segment::model::FrameError;
use crate::segment::preprocess::{class_map, normalised_input, to_grey};

/// The biases tried when none are given: 0 to 3 in steps of 0.25.
pub fn default_biases() -> Vec<f64> {
    (0..=12).map(|i| f64::from(i) * 0.25).collect()
}

/// What to calibrate and how.
#[derive(Debug, Clone)]
pub struct Options {
    /// The float model (harl's model contract).
    pub model: PathBuf,
    /// Logs with ground-truth maps on the configuration's semantic topic.
    pub logs: Vec<PathBuf>,
    /// The model to write, the chosen bias in it.
    pub output: PathBuf,
    /// Candidate biases.
    pub biases: Vec<f64>,
    /// Choose the least bias whose recall reaches this share; `None`: the bias of the
    /// highest agreement.
    pub recall: Option<f64>,
    /// The engine and its library.
    pub engine: EngineKind,
    /// The onnxruntime shared library, if not found by itself.
    pub ort_lib: Option<PathBuf>,
    /// Inference sessions side by side.
    pub threads: usize,
}

/// How the model's flags compare with the truth's at one bias.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Row {
    /// The bias on the pedestrian logit.
    pub bias: f64,
    /// Frames with a flag from both.
    pub frames: u64,
    /// Frames with the same flag.
    pub same: u64,
    /// The truth's unsafe frames.
    pub truth_unsafe: u64,
    /// Of those, the ones the model's flag calls unsafe too.
    pub found: u64,
    /// The model's unsafe frames.
    pub model_unsafe: u64,
    /// Pedestrian pixels in both maps.
    pub ped_both: u64,
    /// Pedestrian pixels in either map.
    pub ped_either: u64,
}

impl Row {
    /// Share of frames with the same unsafe flag.
    pub fn agreement(&self) -> Option<f64> {
        ratio(self.same, self.frames)
    }

    /// Share of the truth's unsafe frames the model finds.
    pub fn recall(&self) -> Option<f64> {
        ratio(self.found, self.truth_unsafe)
    }

    /// Share of the model's unsafe frames that the truth calls unsafe.
    pub fn precision(&self) -> Option<f64> {
        ratio(self.found, self.model_unsafe)
    }

    /// Pixel IoU of the pedestrian class.
    pub fn pedestrian_iou(&self) -> Option<f64> {
        ratio(self.ped_both, self.ped_either)
    }
}

fn ratio(a: u64, b: u64) -> Option<f64> {
    (b > 0).then(|| a as f64 / b as f64)
}

/// What a run found and wrote.
#[derive(Debug, Clone)]
pub struct Summary {
    /// One row per candidate bias, in ascending order.
    pub rows: Vec<Row>,
    /// The chosen row.
    pub chosen: usize,
    /// Whether the chosen row meets `--recall` (always true without it).
    pub meets_recall: bool,
    /// Camera frames without a ground-truth map (the model's trackers still saw them).
    pub without_truth: u64,
    /// The class whose logit was biased.
    pub class: u8,
    /// The bias the input model already had (its `harl.calibration.bias`), added to.
    pub earlier_bias: f64,
    /// Size of the written file.
    pub bytes: usize,
    /// How the engine was chosen.
    pub engine: String,
}

/// Progress: frames done (their total: [`count_frames`]).
pub type Progress<'a> = &'a (dyn Fn(u64) + Sync);

/// The per-pixel numbers a bias's map is made from: the pedestrian logit, and the
/// largest other logit below and above the pedestrian class with its class, so that the
/// biased argmax follows `argmax_map`'s rule (the first class with the largest value).
struct Margins {
    ped: Vec<f32>,
    below: Vec<f32>,
    below_id: Vec<u8>,
    above: Vec<f32>,
    above_id: Vec<u8>,
}

impl Margins {
    fn of(logits: &[f32], classes: usize, ped: usize, plane: usize) -> Self {
        let mut m = Self {
            ped: logits[ped * plane..(ped + 1) * plane].to_vec(),
            below: vec![f32::NEG_INFINITY; plane],
            below_id: vec![0; plane],
            above: vec![f32::NEG_INFINITY; plane],
            above_id: vec![0; plane],
        };
        for c in (0..classes).filter(|&c| c != ped) {
            let p = &logits[c * plane..(c + 1) * plane];
            let (best, id) = if c < ped {
                (&mut m.below, &mut m.below_id)
            } else {
                (&mut m.above, &mut m.above_id)
            };
            for ((b, i), &v) in best.iter_mut().zip(id.iter_mut()).zip(p) {
                if v > *b {
                    *b = v;
                    *i = c as u8;
                }
            }
        }
        m
    }

    /// The class ids with `bias` on the pedestrian logit.
    fn ids(&self, bias: f32, ped: u8) -> Vec<u8> {
        (0..self.ped.len())
            .map(|i| {
                let p = self.ped[i] + bias;
                // Classes below win ties against the pedestrian, classes above lose them.
                if p > self.below[i] && p >= self.above[i] {
                    ped
                } else if self.below[i] >= self.above[i] {
                    self.below_id[i]
                } else {
                    self.above_id[i]
                }
            })
            .collect()
    }
}

/// One aligned frame on its way through: its truth map, and the model's margins.
struct Pending {
    frame: AlignedFrame,
    truth: Option<ClassMap>,
    margins: Option<Result<Margins, FrameError>>,
}

/// The trackers of one log.
struct Trackers {
    truth: RiskTracker,
    model: Vec<RiskTracker>,
}

struct Run<'a> {
    options: &'a Options,
    config: &'a Config,
    class: u8,
    rows: Vec<Row>,
    without_truth: u64,
    done: u64,
    progress: Progress<'a>,
}

impl Run<'_> {
    /// Runs the model on a batch of frames, `threads` sessions side by side.
    fn infer(&self, sessions: &mut [Box<dyn Session>], batch: &mut [Pending]) {
        let size = self.config.model.input_size as usize;
        let classes = self.config.classes.count as usize;
        let config = self.config;
        let class = self.class as usize;
        let per = batch.len().div_ceil(sessions.len().max(1)).max(1);
        std::thread::scope(|s| {
            for (session, part) in sessions.iter_mut().zip(batch.chunks_mut(per)) {
                s.spawn(move || {
                    for p in part {
                        p.margins = Some(margins_of(
                            session.as_mut(),
                            &p.frame,
                            config,
                            size,
                            classes,
                            class,
                        ));
                    }
                });
            }
        });
    }

    /// Counts a batch, in log-time order.
    fn count(
        &mut self,
        trackers: &mut Trackers,
        batch: Vec<Pending>,
        file: &str,
    ) -> Result<(), Error> {
        let map_size = self.config.classes.map_size as usize;
        let size = self.config.model.input_size as usize;
        for p in batch {
            let t = p.frame.frame.log_time;
            let margins = match p.margins {
                Some(Ok(m)) => m,
                Some(Err(FrameError::Image(found))) => {
                    return Err(Error::Decode {
                        file: file.to_string(),
                        source: DecodeError {
                            topic: self.config.topics.camera.clone(),
                            at: format!(" message at log_time {t} ns"),
                            expected: "a decodable camera image".into(),
                            found,
                        },
                    });
                }
                Some(Err(FrameError::Inference(message))) => {
                    return Err(Error::Model(ModelError::new(
                        &self.options.model,
                        format!(
                            "{file}: inference failed on the frame at log_time {t} ns: {message}"
                        ),
                    )));
                }
                None => {
                    return Err(Error::Usage(format!(
                        "internal error: {file}: the frame at log_time {t} ns was not segmented"
                    )));
                }
            };
            let t_s = t as f64 * 1e-9;
            let truth = p.truth.map(|map| {
                trackers.truth.set_focal_px(p.frame.focal_px);
                let flag = trackers.truth.update_at(&map, t_s).unsafe_;
                (map, flag)
            });
            if truth.is_none() {
                self.without_truth += 1;
            }
            for (row, tracker) in self.rows.iter_mut().zip(trackers.model.iter_mut()) {
                let map = class_map(
                    margins.ids(row.bias as f32, self.class),
                    size,
                    size,
                    map_size,
                );
                tracker.set_focal_px(p.frame.focal_px);
                let flag = tracker.update_at(&map, t_s).unsafe_;
                let Some((truth_map, truth_flag)) = &truth else {
                    continue;
                };
                row.frames += 1;
                row.same += u64::from(flag == *truth_flag);
                row.truth_unsafe += u64::from(*truth_flag);
                row.found += u64::from(flag && *truth_flag);
                row.model_unsafe += u64::from(flag);
                for (&a, &b) in truth_map.data.iter().zip(map.data.iter()) {
                    let (a, b) = (a == self.class, b == self.class);
                    row.ped_both += u64::from(a && b);
                    row.ped_either += u64::from(a || b);
                }
            }
            self.done += 1;
            (self.progress)(self.done);
        }
        Ok(())
    }

    /// Takes the frames the aligner released; a full batch goes through the model.
    fn take(
        &mut self,
        aligned: &mut Vec<AlignedFrame>,
        batch: &mut Vec<Pending>,
        trackers: &mut Trackers,
        sessions: &mut [Box<dyn Session>],
        file: &str,
    ) -> Result<(), Error> {
        for mut frame in aligned.drain(..) {
            let truth = crate::segment::ground_truth::map(&mut frame).ok();
            batch.push(Pending {
                frame,
                truth,
                margins: None,
            });
            if batch.len() >= 4 * sessions.len() {
                self.flush(batch, trackers, sessions, file)?;
            }
        }
        Ok(())
    }

    fn flush(
        &mut self,
        batch: &mut Vec<Pending>,
        trackers: &mut Trackers,
        sessions: &mut [Box<dyn Session>],
        file: &str,
    ) -> Result<(), Error> {
        self.infer(sessions, batch);
        self.count(trackers, std::mem::take(batch), file)
    }

    /// One log through the aligner, the model and the trackers.
    fn log(&mut self, log: &Path, sessions: &mut [Box<dyn Session>]) -> Result<(), Error> {
        let file = log.display().to_string();
        let config = self.config;
        let mut decoders: HashMap<u16, ChannelDecoder> = HashMap::new();
        let mut aligner = Aligner::new(config);
        let mut trackers = Trackers {
            truth: RiskTracker::new(config),
            model: self.rows.iter().map(|_| RiskTracker::new(config)).collect(),
        };
        let mut aligned = Vec::new();
        let mut batch: Vec<Pending> = Vec::new();
        let mut semantic_seen = false;
        walk::each(log, &mut |r| {
            match r {
                Record::Channel(chan) => {
                    if let Some(role) = Role::of_topic(&chan.topic, config) {
                        semantic_seen |= role == Role::Semantic;
                        decoders.insert(chan.id, chan.decoder(role, config, &file)?);
                    }
                }
                Record::Message(chan, log_time, data) => {
                    if let Some(d) = decoders.get(&chan.id) {
                        let value = d.decode(log_time, data).map_err(|source| Error::Decode {
                            file: file.clone(),
                            source,
                        })?;
                        let event = Event {
                            log_time,
                            role: d.role,
                            value,
                        };
                        aligner.push(event, &mut aligned);
                        self.take(&mut aligned, &mut batch, &mut trackers, sessions, &file)?;
                    }
                }
                Record::Metadata(..) => {}
            }
            Ok(())
        })?;
        if !semantic_seen {
            return Err(Error::MissingChannel {
                file,
                topic: config.topics.semantic.clone(),
                what: "ground-truth semantic maps",
                hint: " (calibrate on logs that carry the truth: harl simulate, harl import a2d2)",
            });
        }
        aligner.finish(&mut aligned);
        self.take(&mut aligned, &mut batch, &mut trackers, sessions, &file)?;
        if !batch.is_empty() {
            self.flush(&mut batch, &mut trackers, sessions, &file)?;
        }
        Ok(())
    }
}

/// The model's margins for one frame.
fn margins_of(
    session: &mut dyn Session,
    frame: &AlignedFrame,
    config: &Config,
    size: usize,
    classes: usize,
    class: usize,
) -> Result<Margins, FrameError> {
    let grey = to_grey(&frame.frame.image, config.model.luma).map_err(FrameError::Image)?;
    let input = normalised_input(&grey, size, &config.model);
    let plane = size * size;
    let mut out = Err(FrameError::Inference("the model returned no output".into()));
    session
        .run(&input, &mut |logits| {
            out = if logits.len() == classes * plane {
                Ok(Margins::of(logits, classes, class, plane))
            } else {
                Err(FrameError::Inference(format!(
                    "expected {} logits, found {}",
                    classes * plane,
                    logits.len()
                )))
            };
        })
        .map_err(FrameError::Inference)?;
    out
}

/// Refuses a log whose summary lists no semantic channel, before any inference.
fn check_truth(logs: &[PathBuf], config: &Config) -> Result<(), Error> {
    for log in logs {
        let file = log.display().to_string();
        let mut f = std::fs::File::open(log).map_err(|source| Error::Open {
            file: file.clone(),
            source,
        })?;
        if let Ok(Some(summary)) = crate::mcap_io::summary::read_summary(&mut f)
            && !summary.has_topic(&config.topics.semantic)
        {
            return Err(Error::MissingChannel {
                file,
                topic: config.topics.semantic.clone(),
                what: "ground-truth semantic maps",
                hint: " (calibrate on logs that carry the truth: harl simulate, harl import a2d2)",
            });
        }
    }
    Ok(())
}

/// Camera frames the logs' summaries count, when every log has one.
pub fn count_frames(logs: &[PathBuf], topic: &str) -> Option<u64> {
    let mut total = 0;
    for log in logs {
        let mut f = std::fs::File::open(log).ok()?;
        total += crate::mcap_io::summary::read_summary(&mut f)
            .ok()??
            .count_on(topic)?;
    }
    Some(total)
}

/// The index of the row chosen: with `recall`, the least bias that reaches it (else the
/// highest recall); without, the highest agreement (ties: the bias nearest 0).
pub fn choose(rows: &[Row], recall: Option<f64>) -> (usize, bool) {
    let by = |key: &dyn Fn(&Row) -> f64| {
        (0..rows.len())
            .max_by(|&a, &b| {
                key(&rows[a])
                    .total_cmp(&key(&rows[b]))
                    .then(rows[b].bias.abs().total_cmp(&rows[a].bias.abs()))
            })
            .unwrap_or(0)
    };
    match recall {
        Some(want) => {
            match (0..rows.len()).find(|&i| rows[i].recall().is_some_and(|r| r >= want)) {
                Some(i) => (i, true),
                None => (by(&|r| r.recall().unwrap_or(0.0)), false),
            }
        }
        None => (by(&|r| r.agreement().unwrap_or(0.0)), true),
    }
}

const BIAS_KEY: &str = "harl.calibration.bias";

/// `model` with `bias` added to class `class`'s bias in the convolution that makes its
/// output, and the calibration's facts in its metadata.
pub fn with_bias(
    model: &ModelProto,
    class: usize,
    bias: f32,
    facts: &[(String, String)],
) -> Result<ModelProto, String> {
    let mut m = model.clone();
    let graph = m.graph.as_mut().ok_or("expected a graph, found none")?;
    let output = graph
        .output
        .first()
        .ok_or("expected an output, found none")?
        .name
        .clone();
    // Back from the output through Identity nodes to the node that makes it.
    let mut tensor = output;
    let conv = loop {
        let node = graph
            .node
            .iter()
            .find(|n| n.output.contains(&tensor))
            .ok_or_else(|| format!("expected a node making {tensor}, found none"))?;
        match node.op_type.as_str() {
            "Identity" => tensor = node.input.first().cloned().unwrap_or_default(),
            "Conv" => break node.clone(),
            other => {
                return Err(format!(
                    "expected the output to come from a Conv, found {other} (calibrate the float model, then quantize)"
                ));
            }
        }
    };
    let bias_name = conv
        .input
        .get(2)
        .filter(|b| !b.is_empty())
        .ok_or("expected the output's Conv to have a bias, found none")?
        .clone();
    let t = graph
        .initializer
        .iter_mut()
        .find(|t| t.name == bias_name)
        .ok_or_else(|| format!("expected an initializer {bias_name}, found none"))?;
    if t.data_type != tract_onnx::pb::tensor_proto::DataType::Float as i32 {
        return Err(format!(
            "expected a float32 bias {bias_name}, found data type {} (calibrate the float model, then quantize)",
            t.data_type
        ));
    }
    let mut values = crate::quantize::qdq::floats(t)?;
    let v = values.get_mut(class).ok_or_else(|| {
        format!(
            "expected at least {} biases in {bias_name}, found fewer",
            class + 1
        )
    })?;
    *v += bias;
    t.float_data.clear();
    t.raw_data = values.iter().flat_map(|v| v.to_le_bytes()).collect();
    for (key, value) in facts {
        m.metadata_props.retain(|p| p.key != *key);
        m.metadata_props.push(StringStringEntryProto {
            key: key.clone(),
            value: value.clone(),
        });
    }
    Ok(m)
}

/// Measures every candidate bias on the logs, writes the model with the chosen one.
pub fn run(options: &Options, config: &Config, progress: Progress<'_>) -> Result<Summary, Error> {
    let path = options.model.as_path();
    let class = match config.classes.pedestrian.as_slice() {
        [c] => *c,
        other => {
            return Err(Error::Usage(format!(
                "harl calibrate biases one pedestrian class: expected one in [classes] pedestrian, found {}",
                other.len()
            )));
        }
    };
    if options.biases.is_empty() || options.biases.iter().any(|b| !b.is_finite()) {
        return Err(Error::Usage(
            "--biases: expected finite numbers, found none or a non-finite one".into(),
        ));
    }
    check_truth(&options.logs, config)?;
    let mut biases = options.biases.clone();
    biases.sort_by(f64::total_cmp);
    biases.dedup();
    let loaded = engine::load(options.engine, path, config, options.ort_lib.as_deref())?;
    let model = ModelProto::decode(&loaded.file.bytes[..]).map_err(|e| {
        Error::Model(ModelError::new(
            path,
            format!("expected an ONNX model, found {e}"),
        ))
    })?;
    // A model that cannot take the bias is refused before the logs are read.
    with_bias(&model, class as usize, 0.0, &[])
        .map_err(|m| Error::Model(ModelError::new(path, m)))?;
    let earlier_bias = model
        .metadata_props
        .iter()
        .find(|p| p.key == BIAS_KEY)
        .and_then(|p| p.value.parse::<f64>().ok())
        .unwrap_or(0.0);
    let threads = options.threads.max(1);
    let mut sessions = (0..threads)
        .map(|_| loaded.engine.session())
        .collect::<Result<Vec<_>, _>>()?;
    let mut run = Run {
        options,
        config,
        class,
        rows: biases
            .iter()
            .map(|&bias| Row {
                bias,
                ..Row::default()
            })
            .collect(),
        without_truth: 0,
        done: 0,
        progress,
    };
    for log in &options.logs {
        run.log(log, &mut sessions)?;
    }
    let rows = run.rows;
    if rows[0].frames == 0 {
        let files: Vec<String> = options
            .logs
            .iter()
            .map(|l| l.display().to_string())
            .collect();
        return Err(Error::Invalid {
            file: files.join(", "),
            what: format!(
                "expected camera frames with a ground-truth map on {}, found none",
                config.topics.semantic
            ),
        });
    }
    let (chosen, meets_recall) = choose(&rows, options.recall);
    let row = &rows[chosen];
    let pct = |v: Option<f64>| v.map_or("-".into(), |v| format!("{:.4}", v));
    let names: Vec<String> = options
        .logs
        .iter()
        .map(|l| {
            l.file_name().map_or_else(
                || l.display().to_string(),
                |n| n.to_string_lossy().into_owned(),
            )
        })
        .collect();
    let facts = vec![
        (BIAS_KEY.to_string(), format!("{}", earlier_bias + row.bias)),
        ("harl.calibration.class".to_string(), class.to_string()),
        ("harl.calibration.logs".to_string(), names.join(" ")),
        (
            "harl.calibration.frames".to_string(),
            row.frames.to_string(),
        ),
        (
            "harl.calibration.rule".to_string(),
            match options.recall {
                Some(r) => format!("the least bias with recall >= {r}"),
                None => "the highest agreement".to_string(),
            },
        ),
        (
            "harl.calibration.agreement".to_string(),
            pct(row.agreement()),
        ),
        ("harl.calibration.recall".to_string(), pct(row.recall())),
    ];
    let biased = with_bias(&model, class as usize, row.bias as f32, &facts)
        .map_err(|m| Error::Model(ModelError::new(path, m)))?;
    let bytes = biased.encode_to_vec();
    // The written model must still meet the contract.
    crate::segment::tract::TractEngine::load(&options.output, &bytes, config).map_err(|e| {
        Error::Model(ModelError::new(
            path,
            format!("the calibrated model does not load: {}", e.message),
        ))
    })?;
    crate::files::write_atomic(&options.output, &bytes)?;
    Ok(Summary {
        chosen,
        meets_recall,
        without_truth: run.without_truth,
        class,
        earlier_bias,
        bytes: bytes.len(),
        engine: loaded.choice,
        rows,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::segment::preprocess::argmax_map;

    #[test]
    fn a_biased_map_is_the_argmax_of_the_biased_logits() {
        // 5 classes, pedestrian 2, over pixels that tie and cross in every way.
        let (classes, ped, plane) = (5, 2, 64);
        let mut state = 7u64;
        let mut next = || {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1);
            ((state >> 40) % 8) as f32 * 0.5
        };
        let logits: Vec<f32> = (0..classes * plane).map(|_| next()).collect();
        let m = Margins::of(&logits, classes, ped, plane);
        for bias in [-1.0f32, 0.0, 0.5, 1.0, 2.0] {
            let mut biased = logits.clone();
            for v in &mut biased[ped * plane..(ped + 1) * plane] {
                *v += bias;
            }
            let want = argmax_map(&biased, classes, 8, 8, 8);
            assert_eq!(m.ids(bias, ped as u8), want.data.to_vec(), "bias {bias}");
        }
    }

    fn row(bias: f64, same: u64, found: u64) -> Row {
        Row {
            bias,
            frames: 100,
            same,
            truth_unsafe: 50,
            found,
            ..Row::default()
        }
    }

    #[test]
    fn the_rule_picks_agreement_or_the_least_bias_reaching_the_recall() {
        let rows = [
            row(0.0, 88, 40),
            row(0.5, 90, 46),
            row(1.0, 90, 48),
            row(2.0, 80, 50),
        ];
        assert_eq!(choose(&rows, None), (1, true));
        assert_eq!(choose(&rows, Some(0.95)), (2, true));
        assert_eq!(choose(&rows, Some(1.0)), (3, true));
        let short = [row(0.0, 88, 40), row(1.0, 90, 45)];
        assert_eq!(choose(&short, Some(0.95)), (1, false));
    }
}
