//! `harl compare LABELLED.mcap --human FILE...`: harl's unsafe flag c_t against human
//! safe / unsafe judgments of the same frames.
//!
//! harl is the prediction and each annotator the reference: tp both unsafe, fp harl
//! only, fn the human only, tn neither. Per annotator, over the frames it judged:
//! precision, recall, F1, accuracy and Cohen's kappa; across the annotators, over the
//! frames every one of them judged, Fleiss' kappa (and the same with harl as one more
//! rater). Intervals are percentiles of a seeded block bootstrap: frames seconds apart
//! are not independent, so whole runs of `block_frames` consecutive labelled frames are
//! resampled together.
//!
//! Human files ([`read_human`]): CSV with a header naming `unsafe` and either
//! `log_time_ns` (the camera frame's log_time) or `frame` (its index among the log's
//! labelled frames, from 0, in log_time order); other columns are ignored. Or the same as
//! a JSON list of objects. `unsafe` is 0 or 1 (or false / true).
//!
//! The log is read once as a stream; what is kept is the human judgments (a bool per
//! judged frame), counts per block, and the frames where the raters disagree.

use std::collections::HashMap;
use std::path::Path;

use serde::Serialize;

use crate::config::Config;
use crate::error::Error;
use crate::sim::rng::Rng;

/// How an annotator's file names frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum Key {
    /// By the camera frame's log_time, ns.
    #[serde(rename = "log_time_ns")]
    LogTime,
    /// By the frame's index among the labelled frames.
    #[serde(rename = "frame")]
    Frame,
}

/// One annotator's judgments.
#[derive(Debug, Clone)]
pub struct Human {
    /// The file they came from, as given.
    pub file: String,
    /// What the keys are.
    pub key: Key,
    /// Key to unsafe.
    pub labels: HashMap<u64, bool>,
}

fn invalid(file: &str, what: String) -> Error {
    Error::Invalid {
        file: file.to_string(),
        what,
    }
}

fn parse_unsafe(file: &str, at: &str, v: &str) -> Result<bool, Error> {
    match v.trim() {
        "0" | "false" => Ok(false),
        "1" | "true" => Ok(true),
        other => Err(invalid(
            file,
            format!("{at}: expected `unsafe` 0 or 1, found `{other}`"),
        )),
    }
}

fn insert(h: &mut Human, at: &str, key: u64, unsafe_: bool) -> Result<(), Error> {
    if h.labels.insert(key, unsafe_).is_some() {
        let name = match h.key {
            Key::LogTime => "log_time_ns",
            Key::Frame => "frame",
        };
        return Err(invalid(
            &h.file,
            format!("{at}: expected one judgment per frame, found a second one for {name} {key}"),
        ));
    }
    Ok(())
}

/// Reads an annotator's file: JSON when it ends in `.json` or starts with `[`, else CSV.
pub fn read_human(path: &Path) -> Result<Human, Error> {
    let file = path.display().to_string();
    let text = std::fs::read_to_string(path).map_err(|source| Error::Open {
        file: file.clone(),
        source,
    })?;
    let text = text.strip_prefix('\u{feff}').unwrap_or(&text);
    let json = path.extension().is_some_and(|e| e == "json") || text.trim_start().starts_with('[');
    let human = if json {
        read_json(&file, text)?
    } else {
        read_csv(&file, text)?
    };
    if human.labels.is_empty() {
        return Err(invalid(
            &file,
            "expected at least one judged frame, found none".into(),
        ));
    }
    Ok(human)
}

fn read_csv(file: &str, text: &str) -> Result<Human, Error> {
    let mut reader = csv::ReaderBuilder::new()
        .trim(csv::Trim::All)
        .from_reader(text.as_bytes());
    let header = reader
        .headers()
        .map_err(|e| invalid(file, format!("line 1: expected a CSV header, found {e}")))?
        .clone();
    let col = |name: &str| header.iter().position(|h| h == name);
    let unsafe_col = col("unsafe");
    let (key, key_col) = match (col("log_time_ns"), col("frame")) {
        (Some(i), None) => (Key::LogTime, i),
        (None, Some(i)) => (Key::Frame, i),
        _ => {
            return Err(invalid(
                file,
                format!(
                    "line 1: expected a header with `unsafe` and one of `log_time_ns`, `frame`, found `{}`",
                    header.iter().collect::<Vec<_>>().join(",")
                ),
            ));
        }
    };
    let Some(unsafe_col) = unsafe_col else {
        return Err(invalid(
            file,
            format!(
                "line 1: expected a header with `unsafe` and one of `log_time_ns`, `frame`, found `{}`",
                header.iter().collect::<Vec<_>>().join(",")
            ),
        ));
    };
    let mut h = Human {
        file: file.to_string(),
        key,
        labels: HashMap::new(),
    };
    for record in reader.records() {
        let record = record.map_err(|e| invalid(file, format!("expected CSV rows, found {e}")))?;
        let line = record.position().map_or(0, |p| p.line());
        let at = format!("line {line}");
        let (Some(k), Some(u)) = (record.get(key_col), record.get(unsafe_col)) else {
            return Err(invalid(
                file,
                format!(
                    "{at}: expected {} fields, found {}",
                    header.len(),
                    record.len()
                ),
            ));
        };
        let k: u64 = k.parse().map_err(|_| {
            invalid(
                file,
                format!("{at}: expected a non-negative integer key, found `{k}`"),
            )
        })?;
        let u = parse_unsafe(file, &at, u)?;
        insert(&mut h, &at, k, u)?;
    }
    Ok(h)
}

fn read_json(file: &str, text: &str) -> Result<Human, Error> {
    let rows: Vec<serde_json::Map<String, serde_json::Value>> = serde_json::from_str(text)
        .map_err(|e| {
            invalid(
                file,
                format!("expected a JSON list of objects with `unsafe` and `log_time_ns` or `frame`, found {e}"),
            )
        })?;
    let mut h: Option<Human> = None;
    for (i, row) in rows.iter().enumerate() {
        let at = format!("item {i}");
        let key = match (row.get("log_time_ns"), row.get("frame")) {
            (Some(v), None) => (Key::LogTime, v),
            (None, Some(v)) => (Key::Frame, v),
            _ => {
                return Err(invalid(
                    file,
                    format!("{at}: expected one of `log_time_ns`, `frame`"),
                ));
            }
        };
        let k = key.1.as_u64().ok_or_else(|| {
            invalid(
                file,
                format!("{at}: expected a non-negative integer key, found {}", key.1),
            )
        })?;
        let u = match row.get("unsafe") {
            Some(serde_json::Value::Bool(b)) => *b,
            Some(serde_json::Value::Number(n)) if n.as_u64() == Some(0) => false,
            Some(serde_json::Value::Number(n)) if n.as_u64() == Some(1) => true,
            other => {
                return Err(invalid(
                    file,
                    format!(
                        "{at}: expected `unsafe` 0 or 1, found {}",
                        other.map_or("nothing".to_string(), |v| v.to_string())
                    ),
                ));
            }
        };
        let h = h.get_or_insert_with(|| Human {
            file: file.to_string(),
            key: key.0,
            labels: HashMap::new(),
        });
        if h.key != key.0 {
            return Err(invalid(
                file,
                format!("{at}: expected every item keyed as the first one, found another key"),
            ));
        }
        insert(h, &at, k, u)?;
    }
    Ok(h.unwrap_or(Human {
        file: file.to_string(),
        key: Key::LogTime,
        labels: HashMap::new(),
    }))
}

/// A confusion matrix, harl against one reference.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct Confusion {
    /// Both unsafe.
    pub tp: u64,
    /// harl unsafe, the reference safe.
    pub fp: u64,
    /// harl safe, the reference unsafe.
    #[serde(rename = "fn")]
    pub fn_: u64,
    /// Both safe.
    pub tn: u64,
}

fn ratio(a: u64, b: u64) -> Option<f64> {
    (b > 0).then(|| a as f64 / b as f64)
}

impl Confusion {
    fn add(&mut self, harl: bool, human: bool) {
        match (harl, human) {
            (true, true) => self.tp += 1,
            (true, false) => self.fp += 1,
            (false, true) => self.fn_ += 1,
            (false, false) => self.tn += 1,
        }
    }

    fn plus(&mut self, o: &Self) {
        self.tp += o.tp;
        self.fp += o.fp;
        self.fn_ += o.fn_;
        self.tn += o.tn;
    }

    /// Judged frames.
    pub fn frames(&self) -> u64 {
        self.tp + self.fp + self.fn_ + self.tn
    }

    /// tp / (tp + fp).
    pub fn precision(&self) -> Option<f64> {
        ratio(self.tp, self.tp + self.fp)
    }

    /// tp / (tp + fn).
    pub fn recall(&self) -> Option<f64> {
        ratio(self.tp, self.tp + self.fn_)
    }

    /// 2 tp / (2 tp + fp + fn).
    pub fn f1(&self) -> Option<f64> {
        ratio(2 * self.tp, 2 * self.tp + self.fp + self.fn_)
    }

    /// (tp + tn) / frames.
    pub fn accuracy(&self) -> Option<f64> {
        ratio(self.tp + self.tn, self.frames())
    }

    /// Cohen's kappa: (p_o - p_e) / (1 - p_e), p_e from the two raters' marginals;
    /// none when p_e is 1 (both raters gave one answer throughout).
    pub fn cohen_kappa(&self) -> Option<f64> {
        let n = self.frames() as f64;
        if n == 0.0 {
            return None;
        }
        let po = (self.tp + self.tn) as f64 / n;
        let harl_unsafe = (self.tp + self.fp) as f64 / n;
        let human_unsafe = (self.tp + self.fn_) as f64 / n;
        let pe = harl_unsafe * human_unsafe + (1.0 - harl_unsafe) * (1.0 - human_unsafe);
        (pe < 1.0).then(|| (po - pe) / (1.0 - pe))
    }
}

/// The sums Fleiss' kappa needs over frames each judged by the same number of raters.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Fleiss {
    /// Raters per frame.
    pub raters: u64,
    /// Frames.
    pub frames: u64,
    /// Sum over frames of (unsafe votes)^2 + (safe votes)^2.
    pub sum_sq: u64,
    /// Unsafe votes over all frames.
    pub unsafe_votes: u64,
}

impl Fleiss {
    fn add(&mut self, unsafe_votes: u64) {
        let safe = self.raters - unsafe_votes;
        self.frames += 1;
        self.sum_sq += unsafe_votes * unsafe_votes + safe * safe;
        self.unsafe_votes += unsafe_votes;
    }

    fn plus(&mut self, o: &Self) {
        self.frames += o.frames;
        self.sum_sq += o.sum_sq;
        self.unsafe_votes += o.unsafe_votes;
    }

    /// Fleiss' kappa: (P - P_e) / (1 - P_e), P the mean agreement per frame,
    /// P_e = p_unsafe^2 + p_safe^2; none with fewer than 2 raters or frames, or P_e = 1.
    pub fn kappa(&self) -> Option<f64> {
        let (n, frames) = (self.raters as f64, self.frames as f64);
        if self.raters < 2 || self.frames == 0 {
            return None;
        }
        let p_bar = (self.sum_sq as f64 - frames * n) / (frames * n * (n - 1.0));
        let p1 = self.unsafe_votes as f64 / (frames * n);
        let pe = p1 * p1 + (1.0 - p1) * (1.0 - p1);
        (pe < 1.0).then(|| (p_bar - pe) / (1.0 - pe))
    }
}

/// Counts of one block of consecutive labelled frames.
#[derive(Debug, Clone, Default)]
struct Block {
    per: Vec<Confusion>,
    humans: Fleiss,
    with_harl: Fleiss,
}

impl Block {
    fn new(annotators: usize) -> Self {
        Self {
            per: vec![Confusion::default(); annotators],
            humans: Fleiss {
                raters: annotators as u64,
                ..Fleiss::default()
            },
            with_harl: Fleiss {
                raters: annotators as u64 + 1,
                ..Fleiss::default()
            },
        }
    }

    fn plus(&mut self, o: &Self) {
        for (a, b) in self.per.iter_mut().zip(&o.per) {
            a.plus(b);
        }
        self.humans.plus(&o.humans);
        self.with_harl.plus(&o.with_harl);
    }

    fn is_empty(&self) -> bool {
        self.per.iter().all(|c| c.frames() == 0)
    }
}

/// A frame where the raters do not all agree.
#[derive(Debug, Clone, Serialize)]
pub struct Disagreement {
    /// Index among the labelled frames.
    pub frame: u64,
    /// The camera frame's log_time, ns.
    pub log_time_ns: u64,
    /// harl's c_t.
    pub harl: bool,
    /// Each annotator's judgment, in the order given (none: not judged).
    pub human: Vec<Option<bool>>,
    /// P_t.
    pub risk_probability: f64,
    /// F_p.
    pub risk_pedestrian: f64,
    /// F_c.
    pub risk_crossing: f64,
    /// F_h.
    pub risk_history: f64,
    /// d_t, m, when a pedestrian was in view.
    pub pedestrian_distance_m: Option<f64>,
}

/// A 95% percentile interval.
pub type Interval = Option<[f64; 2]>;

/// One annotator's figures.
#[derive(Debug, Clone, Serialize)]
pub struct Agreement {
    /// The file.
    pub file: String,
    /// How it names frames.
    pub key: Key,
    /// Its rows.
    pub rows: u64,
    /// Rows that name no labelled frame of the log.
    pub unmatched: u64,
    /// The confusion matrix over the judged, labelled frames.
    #[serde(flatten)]
    pub confusion: Confusion,
    /// Frames judged and labelled.
    pub frames: u64,
    /// tp / (tp + fp).
    pub precision: Option<f64>,
    /// tp / (tp + fn).
    pub recall: Option<f64>,
    /// 2 tp / (2 tp + fp + fn).
    pub f1: Option<f64>,
    /// (tp + tn) / frames.
    pub accuracy: Option<f64>,
    /// Cohen's kappa of harl and this annotator.
    pub cohen_kappa: Option<f64>,
    /// Bootstrap intervals of the five figures above.
    pub intervals: Intervals,
}

/// Bootstrap intervals of an annotator's figures.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Intervals {
    /// Of precision.
    pub precision: Interval,
    /// Of recall.
    pub recall: Interval,
    /// Of F1.
    pub f1: Interval,
    /// Of accuracy.
    pub accuracy: Interval,
    /// Of Cohen's kappa.
    pub cohen_kappa: Interval,
}

/// How the intervals are drawn.
#[derive(Debug, Clone, Copy)]
pub struct Bootstrap {
    /// Resamples (0: no intervals).
    pub resamples: usize,
    /// Consecutive labelled frames resampled together.
    pub block_frames: u64,
    /// The generator's seed.
    pub seed: u64,
}

impl Default for Bootstrap {
    fn default() -> Self {
        Self {
            resamples: 2000,
            block_frames: 10,
            seed: 0,
        }
    }
}

/// The whole comparison.
#[derive(Debug, Clone, Serialize)]
pub struct Comparison {
    /// The labelled log.
    pub log: String,
    /// Its labelled frames.
    pub labelled_frames: u64,
    /// Of those, flagged unsafe by harl.
    pub unsafe_frames: u64,
    /// Per annotator, in the order given.
    pub annotators: Vec<Agreement>,
    /// Frames judged by every annotator (and labelled).
    pub fleiss_frames: u64,
    /// Fleiss' kappa across the annotators on those frames (none with one annotator).
    pub fleiss_kappa: Option<f64>,
    /// Its bootstrap interval.
    pub fleiss_kappa_interval: Interval,
    /// Fleiss' kappa with harl as one more rater.
    pub fleiss_kappa_with_harl: Option<f64>,
    /// Its bootstrap interval.
    pub fleiss_kappa_with_harl_interval: Interval,
    /// Consecutive labelled frames resampled together.
    pub block_frames: u64,
    /// Bootstrap resamples.
    pub resamples: usize,
    /// The bootstrap's seed.
    pub seed: u64,
    /// Frames where harl and the annotators, or the annotators among themselves,
    /// disagree, in log order.
    pub disagreements: Vec<Disagreement>,
}

/// Compares the labels of `labelled` (the reward topic of `config`) with `humans`; a
/// file that names none of the log's labelled frames is bad input.
pub fn compare(
    labelled: &Path,
    humans: &[Human],
    config: &Config,
    bootstrap: Bootstrap,
) -> Result<Comparison, Error> {
    let c = tally(labelled, humans, config, bootstrap)?;
    for (h, a) in humans.iter().zip(&c.annotators) {
        if a.frames == 0 {
            let what = match h.key {
                Key::LogTime => "the log_time of a labelled frame",
                Key::Frame => "a labelled frame's index",
            };
            return Err(invalid(
                &h.file,
                format!(
                    "expected judgments of {}'s frames ({what}), found none of its {} labelled frames",
                    c.log, c.labelled_frames
                ),
            ));
        }
    }
    Ok(c)
}

/// [`compare`] without its check that every file names some frame of the log: an
/// annotator that names none has 0 `frames`.
pub fn tally(
    labelled: &Path,
    humans: &[Human],
    config: &Config,
    bootstrap: Bootstrap,
) -> Result<Comparison, Error> {
    let log = labelled.display().to_string();
    let topic = config.topics.reward.clone();
    let n = humans.len();
    let block_frames = bootstrap.block_frames.max(1);
    let mut found: Vec<u64> = vec![0; n];
    let mut blocks: Vec<Block> = Vec::new();
    let mut current = Block::new(n);
    let mut current_id = 0u64;
    let mut frame = 0u64;
    let mut unsafe_frames = 0u64;
    let mut disagreements = Vec::new();
    let mut votes: Vec<Option<bool>> = vec![None; n];
    crate::quality::for_each(labelled, &[&topic], &mut |_, t, enc, data| {
        let l = crate::label_codec::decode(enc, data)
            .map_err(|e| invalid(&log, format!("{topic} at {t} ns: {e}")))?;
        let k = frame;
        frame += 1;
        unsafe_frames += u64::from(l.r#unsafe);
        if k / block_frames != current_id {
            if !current.is_empty() {
                blocks.push(std::mem::replace(&mut current, Block::new(n)));
            }
            current_id = k / block_frames;
        }
        for (i, h) in humans.iter().enumerate() {
            let key = match h.key {
                Key::LogTime => t,
                Key::Frame => k,
            };
            votes[i] = h.labels.get(&key).copied();
            if let Some(v) = votes[i] {
                found[i] += 1;
                current.per[i].add(l.r#unsafe, v);
            }
        }
        if votes.iter().all(Option::is_some) {
            let unsafe_votes = votes.iter().filter(|v| **v == Some(true)).count() as u64;
            current.humans.add(unsafe_votes);
            current.with_harl.add(unsafe_votes + u64::from(l.r#unsafe));
        }
        let judged: Vec<bool> = votes.iter().flatten().copied().collect();
        if !judged.is_empty() && judged.iter().any(|v| *v != l.r#unsafe) {
            disagreements.push(Disagreement {
                frame: k,
                log_time_ns: t,
                harl: l.r#unsafe,
                human: votes.clone(),
                risk_probability: l.risk_probability,
                risk_pedestrian: l.risk_pedestrian,
                risk_crossing: l.risk_crossing,
                risk_history: l.risk_history,
                pedestrian_distance_m: l.pedestrian_distance_m,
            });
        }
        Ok(())
    })?;
    if !current.is_empty() {
        blocks.push(current);
    }
    if frame == 0 {
        return Err(Error::MissingChannel {
            file: log,
            topic,
            what: "harl's labels",
            hint: " (a log written by `harl label`)",
        });
    }
    let mut total = Block::new(n);
    for b in &blocks {
        total.plus(b);
    }
    let resampled = resample(&blocks, n, bootstrap);
    let annotators = humans
        .iter()
        .enumerate()
        .map(|(i, h)| {
            let c = total.per[i];
            let pick = |f: fn(&Confusion) -> Option<f64>| {
                interval(
                    resampled.iter().filter_map(|b| f(&b.per[i])).collect(),
                    resampled.len(),
                )
            };
            Agreement {
                file: h.file.clone(),
                key: h.key,
                rows: h.labels.len() as u64,
                unmatched: h.labels.len() as u64 - found[i],
                confusion: c,
                frames: c.frames(),
                precision: c.precision(),
                recall: c.recall(),
                f1: c.f1(),
                accuracy: c.accuracy(),
                cohen_kappa: c.cohen_kappa(),
                intervals: Intervals {
                    precision: pick(Confusion::precision),
                    recall: pick(Confusion::recall),
                    f1: pick(Confusion::f1),
                    accuracy: pick(Confusion::accuracy),
                    cohen_kappa: pick(Confusion::cohen_kappa),
                },
            }
        })
        .collect();
    Ok(Comparison {
        log,
        labelled_frames: frame,
        unsafe_frames,
        annotators,
        fleiss_frames: total.humans.frames,
        fleiss_kappa: total.humans.kappa(),
        fleiss_kappa_interval: interval(
            resampled.iter().filter_map(|b| b.humans.kappa()).collect(),
            resampled.len(),
        ),
        fleiss_kappa_with_harl: total.with_harl.kappa(),
        fleiss_kappa_with_harl_interval: interval(
            resampled
                .iter()
                .filter_map(|b| b.with_harl.kappa())
                .collect(),
            resampled.len(),
        ),
        block_frames,
        resamples: bootstrap.resamples,
        seed: bootstrap.seed,
        disagreements,
    })
}

/// `resamples` sums of as many blocks as there are, drawn with replacement.
fn resample(blocks: &[Block], annotators: usize, b: Bootstrap) -> Vec<Block> {
    if blocks.is_empty() {
        return Vec::new();
    }
    let mut rng = Rng::stream(b.seed, 0x0063_6f6d_7061_7265);
    (0..b.resamples)
        .map(|_| {
            let mut sum = Block::new(annotators);
            for _ in 0..blocks.len() {
                sum.plus(&blocks[rng.below(blocks.len())]);
            }
            sum
        })
        .collect()
}

/// The 2.5th and 97.5th percentiles (nearest rank); none when fewer than half the
/// resamples gave a value, since the figure is then mostly undefined.
fn interval(mut values: Vec<f64>, resamples: usize) -> Interval {
    if values.is_empty() || values.len() * 2 < resamples {
        return None;
    }
    values.sort_by(f64::total_cmp);
    let at =
        |q: f64| values[((q * values.len() as f64).ceil() as usize).clamp(1, values.len()) - 1];
    Some([at(0.025), at(0.975)])
}

fn fmt(v: Option<f64>) -> String {
    v.map_or("-".into(), |v| format!("{v:.3}"))
}

/// A figure with its interval, as the table and `harl report` show it: `0.807 [0.55, 1.00]`.
pub fn fmt_with(v: Option<f64>, i: Interval) -> String {
    match i {
        Some([lo, hi]) => format!("{} [{lo:.2}, {hi:.2}]", fmt(v)),
        None => fmt(v),
    }
}

impl Comparison {
    /// A table for a person; at most `list` disagreeing frames are shown.
    pub fn to_table(&self, list: usize) -> String {
        let mut s = format!(
            "{}: {} labelled frames, {} unsafe; 95% intervals: block bootstrap, {} frames a block, {} resamples\n",
            self.log, self.labelled_frames, self.unsafe_frames, self.block_frames, self.resamples
        );
        let w = self
            .annotators
            .iter()
            .map(|a| a.file.chars().count())
            .max()
            .unwrap_or(0)
            .max(9);
        s += &format!(
            "{:<w$} {:>6} {:>5} {:>5} {:>5} {:>5}  {:<20} {:<20} {:<20} {:<20}\n",
            "annotator",
            "frames",
            "tp",
            "fp",
            "fn",
            "tn",
            "precision",
            "recall",
            "f1",
            "cohen_kappa"
        );
        for a in &self.annotators {
            s += &format!(
                "{:<w$} {:>6} {:>5} {:>5} {:>5} {:>5}  {:<20} {:<20} {:<20} {:<20}\n",
                a.file,
                a.frames,
                a.confusion.tp,
                a.confusion.fp,
                a.confusion.fn_,
                a.confusion.tn,
                fmt_with(a.precision, a.intervals.precision),
                fmt_with(a.recall, a.intervals.recall),
                fmt_with(a.f1, a.intervals.f1),
                fmt_with(a.cohen_kappa, a.intervals.cohen_kappa),
            );
            if a.unmatched > 0 {
                s += &format!(
                    "  {} of its {} rows name no labelled frame of the log\n",
                    a.unmatched, a.rows
                );
            }
        }
        if self.annotators.len() > 1 {
            s += &format!(
                "Fleiss' kappa over the {} frames every annotator judged: {} across the annotators, {} with harl as one more\n",
                self.fleiss_frames,
                fmt_with(self.fleiss_kappa, self.fleiss_kappa_interval),
                fmt_with(
                    self.fleiss_kappa_with_harl,
                    self.fleiss_kappa_with_harl_interval
                ),
            );
        }
        s += &format!("{} frames with a disagreement", self.disagreements.len());
        if self.disagreements.is_empty() {
            s += "\n";
            return s;
        }
        s += &format!(
            "{} (human: one mark per annotator in the order given, 1 unsafe, 0 safe, . not judged):\n",
            if self.disagreements.len() > list {
                format!(", the first {list} (--json has all)")
            } else {
                String::new()
            }
        );
        s += &format!(
            "{:>6} {:>20} {:>5} {:<12} {:>7} {:>5} {:>5} {:>5} {:>7}\n",
            "frame", "log_time_ns", "harl", "human", "P_t", "F_p", "F_c", "F_h", "d_m"
        );
        let mark = |v: Option<bool>| match v {
            Some(true) => '1',
            Some(false) => '0',
            None => '.',
        };
        for d in self.disagreements.iter().take(list) {
            s += &format!(
                "{:>6} {:>20} {:>5} {:<12} {:>7.3} {:>5.2} {:>5.2} {:>5.2} {:>7}\n",
                d.frame,
                d.log_time_ns,
                u8::from(d.harl),
                d.human.iter().map(|v| mark(*v)).collect::<String>(),
                d.risk_probability,
                d.risk_pedestrian,
                d.risk_crossing,
                d.risk_history,
                d.pedestrian_distance_m
                    .map_or("-".into(), |v| format!("{v:.1}")),
            );
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cohen_kappa_matches_a_worked_example() {
        // 50 frames: 20 both unsafe, 5 harl only, 10 human only, 15 both safe.
        // p_o = 35/50 = 0.7; harl unsafe 25/50 = 0.5, human unsafe 30/50 = 0.6;
        // p_e = 0.5*0.6 + 0.5*0.4 = 0.5; kappa = (0.7 - 0.5)/(1 - 0.5) = 0.4.
        let c = Confusion {
            tp: 20,
            fp: 5,
            fn_: 10,
            tn: 15,
        };
        assert!((c.cohen_kappa().unwrap() - 0.4).abs() < 1e-12);
        assert!((c.precision().unwrap() - 0.8).abs() < 1e-12);
        assert!((c.recall().unwrap() - 20.0 / 30.0).abs() < 1e-12);
        assert!((c.f1().unwrap() - 40.0 / 55.0).abs() < 1e-12);
        assert_eq!(
            Confusion {
                tp: 3,
                ..Confusion::default()
            }
            .cohen_kappa(),
            None
        );
    }

    #[test]
    fn fleiss_kappa_matches_a_worked_example() {
        // 3 raters, 4 frames with 3, 0, 2 and 1 unsafe votes.
        // agreement per frame: 1, 1, 1/3, 1/3; mean P = 2/3.
        // p_unsafe = 6/12 = 0.5, P_e = 0.5; kappa = (2/3 - 1/2)/(1/2) = 1/3.
        let mut f = Fleiss {
            raters: 3,
            ..Fleiss::default()
        };
        for v in [3, 0, 2, 1] {
            f.add(v);
        }
        assert!((f.kappa().unwrap() - 1.0 / 3.0).abs() < 1e-12);
        // Two raters who always agree, on both answers: kappa 1.
        let mut g = Fleiss {
            raters: 2,
            ..Fleiss::default()
        };
        for v in [2, 0, 2, 0] {
            g.add(v);
        }
        assert_eq!(g.kappa(), Some(1.0));
    }

    #[test]
    fn human_files_in_both_formats_and_their_errors() {
        let dir = std::env::temp_dir().join(format!("harl-compare-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let csv = dir.join("a.csv");
        std::fs::write(
            &csv,
            "\u{feff}frame, unsafe ,note\r\n0,1,\"a, b\"\r\n3,0,x\r\n",
        )
        .unwrap();
        let h = read_human(&csv).unwrap();
        assert_eq!(h.key, Key::Frame);
        assert_eq!(h.labels, HashMap::from([(0, true), (3, false)]));
        let json = dir.join("b.json");
        std::fs::write(
            &json,
            r#"[{"log_time_ns": 5, "unsafe": true}, {"log_time_ns": 7, "unsafe": 0}]"#,
        )
        .unwrap();
        let h = read_human(&json).unwrap();
        assert_eq!(h.key, Key::LogTime);
        assert_eq!(h.labels, HashMap::from([(5, true), (7, false)]));
        for (text, says) in [
            (
                "log_time_ns,unsafe\n1,1\n1,0\n",
                "line 3: expected one judgment per frame",
            ),
            (
                "log_time_ns,unsafe\n1,2\n",
                "line 2: expected `unsafe` 0 or 1, found `2`",
            ),
            (
                "time,unsafe\n1,1\n",
                "line 1: expected a header with `unsafe`",
            ),
            (
                "frame,unsafe\n-1,1\n",
                "line 2: expected a non-negative integer key",
            ),
            ("frame,unsafe\n", "expected at least one judged frame"),
        ] {
            std::fs::write(&csv, text).unwrap();
            let e = read_human(&csv).unwrap_err();
            assert!(e.to_string().contains(says), "{text:?}: {e}");
            assert_eq!(e.kind(), crate::ErrorKind::BadInput);
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
