//! `harl report LABELLED.mcap... -o REPORT.html`: one self-contained HTML page (no
//! scripts, no network; charts as inline SVG drawn by plotters, thumbnails as inline png)
//! that shows a person what harl decided over a set of labelled logs.
//!
//! Each log is read three times as a stream. The first pass counts, takes each reward
//! term's range and the episodes' time spans (`/sim/episode`, else the whole log is
//! one). The second reads the labels in their log-time order, fills the histograms on
//! the bins of all logs, follows the episodes, keeps the time series of a few
//! (bounded, [`series::Series`]; collisions preferred), and draws two seeded reservoir
//! samples: frames where c_t flips, for thumbnails, and frames for the state view. The
//! third decodes only the sampled camera frames (and their overlays: `/harl/annotations`
//! when the log has it, else drawn from the frame's semantic map). Memory is bounded by
//! the options and the number of episodes, not by the logs' length.
//!
//! The state view: every sampled frame brought to 16x16 grey and projected on its two
//! principal components (PCA by the symmetric eigen-decomposition of the 256x256
//! covariance, nalgebra), coloured by reward; and the state-action view, the first
//! component against the logged action.

pub mod plot;
pub mod series;

use std::collections::{BTreeMap, HashMap, HashSet};
use std::path::{Path, PathBuf};

use std::time::Instant;

use base64::Engine as _;
use plotters::style::RGBColor;
use prost::Message as _;

use crate::config::Config;
use crate::decode::{ChannelDecoder, Decoded, Role};
use crate::error::Error;
use crate::mcap_io::walk::{Record, each};
use crate::proto::foxglove::ImageAnnotations;
use crate::proto::harl::v1::{Episode, RewardLabel, episode};
use crate::sim::rng::Rng;
use series::{Point, Series};

/// What the report shows and samples.
#[derive(Debug, Clone, Copy)]
pub struct Options {
    /// Episodes per log drawn over time (collisions first).
    pub episodes: usize,
    /// Frames where c_t flips shown per log.
    pub thumbnails: usize,
    /// Frames sampled for the state view, over all logs.
    pub sample: usize,
    /// Histogram bins.
    pub bins: usize,
    /// The samplers' seed.
    pub seed: u64,
}

impl Default for Options {
    fn default() -> Self {
        Self {
            episodes: 6,
            thumbnails: 12,
            sample: 1500,
            bins: 40,
            seed: 0,
        }
    }
}

/// What a report run did.
#[derive(Debug, Clone, PartialEq)]
pub struct Made {
    /// Logs read.
    pub logs: usize,
    /// Labelled frames over all logs.
    pub frames: u64,
    /// Bytes of the page.
    pub bytes: usize,
    /// Seconds for the PCA of the sample.
    pub pca_s: f64,
}

/// Escapes text for HTML.
pub fn escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

const TERMS: [&str; 4] = ["reward", "safety", "efficiency", "smoothness"];
/// Points a series keeps.
const SERIES_POINTS: usize = 400;
/// Episode rows a log's table keeps.
const EPISODE_ROWS: usize = 300;
/// Thumbnails are at most this wide, px.
const THUMB_WIDTH: u32 = 320;

/// A label's fields the report shows.
#[derive(Debug, Clone, Copy)]
struct Brief {
    unsafe_: bool,
    probability: f64,
    pedestrian: f64,
    crossing: f64,
    history: f64,
    reward: f64,
    terms: [f64; 4],
    speed: f64,
    action: Option<f64>,
    distance: Option<f64>,
}

impl Brief {
    fn of(l: &RewardLabel) -> Self {
        Self {
            unsafe_: l.r#unsafe,
            probability: l.risk_probability,
            pedestrian: l.risk_pedestrian,
            crossing: l.risk_crossing,
            history: l.risk_history,
            reward: l.reward,
            terms: [l.reward, l.safety, l.efficiency, l.smoothness],
            speed: l.speed_mps,
            action: l.action,
            distance: l.pedestrian_distance_m,
        }
    }

    fn label(&self) -> RewardLabel {
        RewardLabel {
            r#unsafe: self.unsafe_,
            risk_probability: self.probability,
            risk_pedestrian: self.pedestrian,
            risk_crossing: self.crossing,
            risk_history: self.history,
            reward: self.reward,
            pedestrian_distance_m: self.distance,
            ..RewardLabel::default()
        }
    }
}

#[derive(Debug, Clone, Default)]
struct EpisodeRow {
    name: String,
    setting: String,
    outcome: String,
    frames: u64,
    unsafe_frames: u64,
    flips: u64,
}

#[derive(Debug, Clone)]
struct Running {
    row: EpisodeRow,
    series: Series,
    t0: u64,
    last: Option<bool>,
}

#[derive(Debug, Clone)]
struct Flip {
    log_time: u64,
    episode: String,
    t: f64,
    to: Brief,
}

#[derive(Debug, Clone, Copy)]
struct Sampled {
    log_time: u64,
    brief: Brief,
}

/// A fixed-size uniform sample of a stream (reservoir sampling).
#[derive(Debug, Clone)]
struct Reservoir<T> {
    k: usize,
    seen: u64,
    items: Vec<T>,
    rng: Rng,
}

impl<T> Reservoir<T> {
    fn new(k: usize, seed: u64, stream: u64) -> Self {
        Self {
            k,
            seen: 0,
            items: Vec::new(),
            rng: Rng::stream(seed, stream),
        }
    }

    fn offer(&mut self, item: T) {
        self.seen += 1;
        if self.items.len() < self.k {
            self.items.push(item);
        } else if self.k > 0 {
            let j = (self.rng.uniform() * self.seen as f64) as usize;
            if j < self.k {
                self.items[j] = item;
            }
        }
    }
}

/// Everything kept of one log.
struct Scan {
    file: String,
    metadata: BTreeMap<String, String>,
    camera_frames: u64,
    labelled: u64,
    unsafe_frames: u64,
    ranges: [(f64, f64); 4],
    rows: Vec<EpisodeRow>,
    episodes: u64,
    outcomes: BTreeMap<String, u64>,
    shown: Vec<(EpisodeRow, Series)>,
    flips: Reservoir<Flip>,
    sample: Reservoir<Sampled>,
    has_annotations: bool,
    // The second pass.
    hist: [Vec<u64>; 4],
    thumbs: Vec<String>,
    /// harl against the human files that judge this log's frames (`--human`).
    comparison: Option<crate::compare::Comparison>,
    disagreement_thumbs: Vec<String>,
}

fn bad(file: &str, what: String) -> Error {
    Error::Invalid {
        file: file.to_string(),
        what,
    }
}

const EPISODE_TOPIC: &str = "/sim/episode";

fn outcome_name(o: i32) -> &'static str {
    match episode::Outcome::try_from(o) {
        Ok(episode::Outcome::Success) => "success",
        Ok(episode::Outcome::Collision) => "collision",
        Ok(episode::Outcome::Timeout) => "timeout",
        _ => "-",
    }
}

/// An episode's time span and its row.
#[derive(Debug, Clone)]
struct Span {
    start: u64,
    end: u64,
    row: EpisodeRow,
}

/// The first pass over one log: metadata, counts, the reward terms' ranges, and the
/// episodes' time spans (labels sit in chunks of their own, so they are assigned to
/// episodes by time in the second pass, not by their place in the file).
fn first_pass(
    path: &Path,
    config: &Config,
    o: &Options,
    index: u64,
) -> Result<(Scan, Vec<Span>), Error> {
    let file = path.display().to_string();
    let mut s = Scan {
        file: file.clone(),
        metadata: BTreeMap::new(),
        camera_frames: 0,
        labelled: 0,
        unsafe_frames: 0,
        ranges: [(f64::INFINITY, f64::NEG_INFINITY); 4],
        rows: Vec::new(),
        episodes: 0,
        outcomes: BTreeMap::new(),
        shown: Vec::new(),
        flips: Reservoir::new(o.thumbnails, o.seed, 2 * index),
        sample: Reservoir::new(o.sample, o.seed, 2 * index + 1),
        has_annotations: false,
        hist: Default::default(),
        thumbs: Vec::new(),
        comparison: None,
        disagreement_thumbs: Vec::new(),
    };
    let mut spans: Vec<Span> = Vec::new();
    let reward_topic = config.topics.reward.clone();
    let camera_topic = config.topics.camera.clone();
    let annotations_topic = config.topics.annotations_out.clone();
    each(path, &mut |r| {
        match r {
            Record::Channel(c) => {
                if c.topic == annotations_topic {
                    s.has_annotations = true;
                }
            }
            Record::Metadata(name, m) => {
                if name == "harl" {
                    s.metadata = m.clone();
                }
            }
            Record::Message(c, _, _) if c.topic == camera_topic => s.camera_frames += 1,
            Record::Message(c, t, data) if c.topic == EPISODE_TOPIC => {
                let e = Episode::decode(&data[..]).map_err(|e| {
                    bad(
                        &file,
                        format!("{EPISODE_TOPIC} at {t} ns: harl.v1.Episode: {e}"),
                    )
                })?;
                if e.event == episode::Event::Start as i32 {
                    spans.push(Span {
                        start: t,
                        end: u64::MAX,
                        row: EpisodeRow {
                            name: format!("episode {}", e.index),
                            setting: format!(
                                "{} traffic, {} occlusion, {}",
                                e.traffic, e.occlusion, e.policy
                            ),
                            outcome: "-".into(),
                            ..EpisodeRow::default()
                        },
                    });
                } else if e.event == episode::Event::End as i32
                    && let Some(span) = spans
                        .iter_mut()
                        .rev()
                        .find(|sp| sp.row.name == format!("episode {}", e.index))
                {
                    span.end = t;
                    span.row.outcome = outcome_name(e.outcome).into();
                }
            }
            Record::Message(c, t, data) if c.topic == reward_topic => {
                let l = crate::label_codec::decode(&c.encoding, data)
                    .map_err(|e| bad(&file, format!("{reward_topic} at {t} ns: {e}")))?;
                let b = Brief::of(&l);
                s.labelled += 1;
                s.unsafe_frames += u64::from(b.unsafe_);
                for (range, v) in s.ranges.iter_mut().zip(b.terms) {
                    range.0 = range.0.min(v);
                    range.1 = range.1.max(v);
                }
            }
            Record::Message(..) => {}
        }
        Ok(())
    })?;
    if s.labelled == 0 {
        return Err(Error::MissingChannel {
            file,
            topic: reward_topic,
            what: "harl's labels",
            hint: " (a log written by `harl label`)",
        });
    }
    spans.sort_by_key(|sp| sp.start);
    if spans.is_empty() {
        spans.push(Span {
            start: 0,
            end: u64::MAX,
            row: EpisodeRow {
                name: "the whole log".into(),
                setting: "no /sim/episode markers".into(),
                outcome: "-".into(),
                ..EpisodeRow::default()
            },
        });
    }
    Ok((s, spans))
}

/// The second pass: the labels, in their (log-time) order, into episodes by time:
/// rows, series, flips, the state sample and the histograms.
fn label_pass(
    path: &Path,
    config: &Config,
    o: &Options,
    s: &mut Scan,
    spans: &[Span],
    bins: &[Bins; 4],
) -> Result<(), Error> {
    let file = s.file.clone();
    for (h, b) in s.hist.iter_mut().zip(bins) {
        *h = vec![0; b.n];
    }
    let reward_topic = config.topics.reward.clone();
    let mut current: Option<(usize, Running)> = None;
    let close = |s: &mut Scan, run: Running, keep: usize| {
        s.episodes += 1;
        *s.outcomes.entry(run.row.outcome.clone()).or_insert(0) += 1;
        if s.rows.len() < EPISODE_ROWS {
            s.rows.push(run.row.clone());
        }
        if s.shown.len() < keep {
            s.shown.push((run.row, run.series));
        } else if run.row.outcome == "collision"
            && let Some(i) = s.shown.iter().rposition(|(r, _)| r.outcome != "collision")
        {
            s.shown[i] = (run.row, run.series);
        }
    };
    each(path, &mut |r| {
        let Record::Message(c, t, data) = r else {
            return Ok(());
        };
        if c.topic != reward_topic {
            return Ok(());
        }
        let l = crate::label_codec::decode(&c.encoding, data)
            .map_err(|e| bad(&file, format!("{reward_topic} at {t} ns: {e}")))?;
        let b = Brief::of(&l);
        for ((h, bin), v) in s.hist.iter_mut().zip(bins).zip(b.terms) {
            h[bin.of(v)] += 1;
        }
        s.sample.offer(Sampled {
            log_time: t,
            brief: b,
        });
        // The episode: the latest that started by t and has not ended before it.
        let i = spans.partition_point(|sp| sp.start <= t);
        let Some(k) = i.checked_sub(1).filter(|&k| t <= spans[k].end) else {
            return Ok(());
        };
        if current.as_ref().is_some_and(|(j, _)| *j != k)
            && let Some((_, run)) = current.take()
        {
            close(s, run, o.episodes);
        }
        let (_, run) = current.get_or_insert_with(|| {
            (
                k,
                Running {
                    row: spans[k].row.clone(),
                    series: Series::new(SERIES_POINTS),
                    t0: if spans[k].start == 0 {
                        t
                    } else {
                        spans[k].start
                    },
                    last: None,
                },
            )
        });
        let secs = t.saturating_sub(run.t0) as f64 * 1e-9;
        run.row.frames += 1;
        run.row.unsafe_frames += u64::from(b.unsafe_);
        run.series.push(Point {
            t: secs,
            unsafe_: f64::from(u8::from(b.unsafe_)),
            probability: b.probability,
            pedestrian: b.pedestrian,
            crossing: b.crossing,
            history: b.history,
            speed: b.speed,
            action: b.action.unwrap_or(f64::NAN),
            distance: b.distance.unwrap_or(f64::NAN),
            reward: b.reward,
        });
        if run.last.is_some_and(|u| u != b.unsafe_) {
            run.row.flips += 1;
            s.flips.offer(Flip {
                log_time: t,
                episode: run.row.name.clone(),
                t: secs,
                to: b,
            });
        }
        run.last = Some(b.unsafe_);
        Ok(())
    })?;
    if let Some((_, run)) = current.take() {
        close(s, run, o.episodes);
    }
    s.flips.items.sort_by_key(|f| f.log_time);
    Ok(())
}

/// The bins of one term over all logs.
#[derive(Debug, Clone, Copy)]
struct Bins {
    lo: f64,
    hi: f64,
    n: usize,
}

impl Bins {
    fn of(&self, v: f64) -> usize {
        if self.hi <= self.lo {
            return 0;
        }
        (((v - self.lo) / (self.hi - self.lo) * self.n as f64) as usize).min(self.n - 1)
    }
}

/// A 16x16 grey vector of a frame, in [0, 1] (box averages).
fn small(grey: &crate::segment::preprocess::Grey) -> Vec<f32> {
    let (w, h) = (grey.width.max(1), grey.height.max(1));
    let mut out = vec![0f32; 256];
    for (k, v) in out.iter_mut().enumerate() {
        let (by, bx) = (k / 16, k % 16);
        let (y0, y1) = (by * h / 16, ((by + 1) * h / 16).max(by * h / 16 + 1).min(h));
        let (x0, x1) = (bx * w / 16, ((bx + 1) * w / 16).max(bx * w / 16 + 1).min(w));
        let mut sum = 0u64;
        for y in y0..y1 {
            for x in x0..x1 {
                sum += u64::from(grey.data[y * grey.width + x]);
            }
        }
        *v = sum as f32 / (255.0 * ((y1 - y0) * (x1 - x0)).max(1) as f32);
    }
    out
}

/// A thumbnail with its overlay, as inline SVG in the image's own pixels.
fn thumbnail(
    grey: &crate::segment::preprocess::Grey,
    overlay: Option<&ImageAnnotations>,
) -> String {
    let (w, h) = (grey.width as u32, grey.height as u32);
    let img = image::GrayImage::from_raw(w, h, grey.data.clone());
    let Some(img) = img else {
        return String::new();
    };
    let img = if w > THUMB_WIDTH {
        let th = (u64::from(h) * u64::from(THUMB_WIDTH) / u64::from(w)).max(1) as u32;
        image::imageops::resize(&img, THUMB_WIDTH, th, image::imageops::FilterType::Triangle)
    } else {
        img
    };
    let mut png = Vec::new();
    if img
        .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .is_err()
    {
        return String::new();
    }
    let b64 = base64::engine::general_purpose::STANDARD.encode(&png);
    let mut s = format!(
        "<svg class=\"thumb\" viewBox=\"0 0 {w} {h}\" width=\"{}\"><image href=\"data:image/png;base64,{b64}\" width=\"{w}\" height=\"{h}\"/>",
        w.min(THUMB_WIDTH)
    );
    let rgb = |c: &Option<crate::proto::foxglove::Color>| {
        c.as_ref().map_or("rgb(255,255,255)".to_string(), |c| {
            format!(
                "rgba({},{},{},{})",
                (c.r * 255.0).round(),
                (c.g * 255.0).round(),
                (c.b * 255.0).round(),
                c.a
            )
        })
    };
    if let Some(a) = overlay {
        for p in &a.points {
            let pts: Vec<String> = p
                .points
                .iter()
                .map(|q| format!("{:.1},{:.1}", q.x, q.y))
                .collect();
            s += &format!(
                "<polygon class=\"overlay\" points=\"{}\" fill=\"none\" stroke=\"{}\" stroke-width=\"{}\"/>",
                pts.join(" "),
                rgb(&p.outline_color),
                p.thickness.max(1.0)
            );
        }
        for t in a.texts.iter().rev().skip(1) {
            if let Some(pos) = &t.position {
                s += &format!(
                    "<text x=\"{:.1}\" y=\"{:.1}\" font-size=\"{}\" fill=\"{}\" font-family=\"sans-serif\">{}</text>",
                    pos.x,
                    pos.y,
                    t.font_size.max(8.0),
                    rgb(&t.text_color),
                    escape(&t.text)
                );
            }
        }
    }
    s + "</svg>"
}

/// The third pass over one log: the sampled frames' pixels and overlays.
fn pixel_pass(
    path: &Path,
    config: &Config,
    s: &mut Scan,
    vectors: &mut Vec<(Vec<f32>, Brief)>,
) -> Result<(), Error> {
    let file = s.file.clone();
    let want_sample: HashMap<u64, Brief> = s
        .sample
        .items
        .iter()
        .map(|x| (x.log_time, x.brief))
        .collect();
    let disagreements: Vec<crate::compare::Disagreement> = s
        .comparison
        .as_ref()
        .map(|c| c.disagreements.iter().take(s.flips.k).cloned().collect())
        .unwrap_or_default();
    let want_flip: HashSet<u64> = s
        .flips
        .items
        .iter()
        .map(|f| f.log_time)
        .chain(disagreements.iter().map(|d| d.log_time_ns))
        .collect();
    let mut greys: HashMap<u64, crate::segment::preprocess::Grey> = HashMap::new();
    let mut sizes: HashMap<u64, (u32, u32)> = HashMap::new();
    let mut overlays: HashMap<u64, ImageAnnotations> = HashMap::new();
    let mut maps: HashMap<u64, crate::map::ClassMap> = HashMap::new();
    let mut camera: Option<ChannelDecoder> = None;
    let mut semantic: Option<ChannelDecoder> = None;
    let camera_topic = config.topics.camera.clone();
    let annotations_topic = config.topics.annotations_out.clone();
    let semantic_topics = [
        config.topics.semantic_out.clone(),
        config.topics.semantic.clone(),
    ];
    let has_annotations = s.has_annotations;
    each(path, &mut |r| {
        match r {
            Record::Channel(c) if c.topic == camera_topic => {
                camera = Some(c.decoder(Role::Camera, config, &file)?);
            }
            Record::Channel(c) if semantic_topics.contains(&c.topic) && semantic.is_none() => {
                semantic = c.decoder(Role::Semantic, config, &file).ok();
            }
            Record::Message(c, t, data) if c.topic == camera_topic => {
                let sampled = want_sample.get(&t);
                if sampled.is_none() && !want_flip.contains(&t) {
                    return Ok(());
                }
                let Some(d) = camera.as_ref() else {
                    return Ok(());
                };
                let Ok(Decoded::Frame(frame)) = d.decode(t, data) else {
                    return Ok(());
                };
                let Ok(grey) = crate::segment::preprocess::to_grey(&frame.image, config.model.luma)
                else {
                    return Ok(());
                };
                if let Some(b) = sampled {
                    vectors.push((small(&grey), *b));
                }
                if want_flip.contains(&t) {
                    sizes.insert(t, (grey.width as u32, grey.height as u32));
                    greys.insert(t, grey);
                }
            }
            Record::Message(c, t, data)
                if c.topic == annotations_topic && want_flip.contains(&t) =>
            {
                if let Ok(a) = ImageAnnotations::decode(&data[..]) {
                    overlays.insert(t, a);
                }
            }
            Record::Message(c, t, data)
                if !has_annotations
                    && semantic_topics.contains(&c.topic)
                    && want_flip.contains(&t) =>
            {
                if let Some(Ok(Decoded::Map(m))) = semantic.as_ref().map(|d| d.decode(t, data)) {
                    maps.insert(t, m);
                }
            }
            _ => {}
        }
        Ok(())
    })?;
    let mut annotator = crate::annotate::Annotator::new(config);
    let mut shot = |t: u64, label: &RewardLabel| -> Option<String> {
        let grey = greys.get(&t)?;
        let overlay = overlays.get(&t).cloned().or_else(|| {
            maps.get(&t).map(|m| {
                let risk = crate::risk::RiskTracker::new(config).update(m);
                annotator.annotate(t, sizes.get(&t).copied(), m, &risk, label)
            })
        });
        Some(thumbnail(grey, overlay.as_ref()))
    };
    for f in &s.flips.items {
        let Some(svg) = shot(f.log_time, &f.to.label()) else {
            continue;
        };
        let d = f.to.distance.map_or("-".into(), |d| format!("{d:.1} m"));
        s.thumbs.push(format!(
            "<div class=\"flip\">{svg}<p><b>{} at {:.1} s: c_t to {}</b><br>P {:.3}, F_p {} F_c {} F_h {}, R {:.3}, d {d}</p></div>\n",
            escape(&f.episode),
            f.t,
            u8::from(f.to.unsafe_),
            f.to.probability,
            f.to.pedestrian,
            f.to.crossing,
            f.to.history,
            f.to.reward,
        ));
    }
    for d in &disagreements {
        let label = RewardLabel {
            r#unsafe: d.harl,
            risk_probability: d.risk_probability,
            risk_pedestrian: d.risk_pedestrian,
            risk_crossing: d.risk_crossing,
            risk_history: d.risk_history,
            pedestrian_distance_m: d.pedestrian_distance_m,
            ..RewardLabel::default()
        };
        let Some(svg) = shot(d.log_time_ns, &label) else {
            continue;
        };
        let humans: Vec<String> = d
            .human
            .iter()
            .map(|v| v.map_or("-".into(), |v| u8::from(v).to_string()))
            .collect();
        s.disagreement_thumbs.push(format!(
            "<div class=\"flip disagreement\">{svg}<p><b>frame {} (log_time {}): harl {}, annotators {}</b><br>P {:.3}, F_p {} F_c {} F_h {}, d {}</p></div>\n",
            d.frame,
            d.log_time_ns,
            u8::from(d.harl),
            humans.join(" "),
            d.risk_probability,
            d.risk_pedestrian,
            d.risk_crossing,
            d.risk_history,
            d.pedestrian_distance_m.map_or("-".into(), |v| format!("{v:.1} m")),
        ));
    }
    Ok(())
}

/// The two principal components of `x` (rows are samples): each row's coordinates, and
/// the share of variance each component explains.
pub fn pca2(x: &[Vec<f32>]) -> (Vec<(f64, f64)>, [f64; 2]) {
    let n = x.len();
    let d = x.first().map_or(0, Vec::len);
    if n < 2 || d < 2 {
        return (x.iter().map(|_| (0.0, 0.0)).collect(), [0.0, 0.0]);
    }
    let mut mean = vec![0f64; d];
    for row in x {
        for (m, v) in mean.iter_mut().zip(row) {
            *m += f64::from(*v) / n as f64;
        }
    }
    let centred = nalgebra::DMatrix::from_fn(n, d, |i, j| f64::from(x[i][j]) - mean[j]);
    let cov = (centred.transpose() * &centred) / (n as f64 - 1.0);
    let eig = nalgebra::SymmetricEigen::new(cov);
    let mut order: Vec<usize> = (0..d).collect();
    order.sort_by(|a, b| eig.eigenvalues[*b].total_cmp(&eig.eigenvalues[*a]));
    let total: f64 = eig
        .eigenvalues
        .iter()
        .map(|v| v.max(0.0))
        .sum::<f64>()
        .max(1e-12);
    let (a, b) = (order[0], order[1]);
    let pa = eig.eigenvectors.column(a);
    let pb = eig.eigenvectors.column(b);
    let coords = (0..n)
        .map(|i| {
            let row = centred.row(i);
            (row.dot(&pa.transpose()), row.dot(&pb.transpose()))
        })
        .collect();
    (
        coords,
        [
            eig.eigenvalues[a].max(0.0) / total,
            eig.eigenvalues[b].max(0.0) / total,
        ],
    )
}

fn share(a: u64, b: u64) -> String {
    if b == 0 {
        "-".into()
    } else {
        format!("{:.1}%", 100.0 * a as f64 / b as f64)
    }
}

const STYLE: &str = "body{font-family:sans-serif;margin:24px;color:#222;max-width:1500px}\
h1{font-size:22px}h2{font-size:18px;margin-top:32px;border-bottom:1px solid #ccc}h3{font-size:15px}\
table{border-collapse:collapse;font-size:13px;margin:8px 0}td,th{border:1px solid #ddd;padding:3px 8px;text-align:right}\
th{background:#f3f3f3}td.l,th.l{text-align:left}.row{display:flex;flex-wrap:wrap;gap:8px}\
figure{margin:0;border:1px solid #eee;padding:4px}figcaption{font-size:12px;color:#555}\
.flip{width:330px;font-size:12px}.flip p{margin:2px 0}.note{color:#666;font-size:12px}";

fn histograms(prefix: &str, hist: &[Vec<u64>; 4], bins: &[Bins; 4]) -> String {
    let mut out = String::from("<div class=\"row\">");
    for ((name, h), b) in TERMS.iter().zip(hist).zip(bins) {
        out += &plot::histogram(
            &format!("{prefix}-hist-{name}"),
            &format!("{name} per frame"),
            b.lo,
            b.hi,
            h,
        );
    }
    out + "</div>"
}

fn human_section(c: &crate::compare::Comparison, thumbs: &[String]) -> String {
    let cell = crate::compare::fmt_with;
    let mut h = String::from(
        "<h3>Against human labels</h3><table class=\"human\"><tr><th class=\"l\">annotator</th><th>frames</th><th>tp</th><th>fp</th><th>fn</th><th>tn</th><th>precision</th><th>recall</th><th>F1</th><th>Cohen's kappa</th></tr>",
    );
    for a in &c.annotators {
        h += &format!(
            "<tr><td class=\"l\">{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
            escape(&a.file),
            a.frames,
            a.confusion.tp,
            a.confusion.fp,
            a.confusion.fn_,
            a.confusion.tn,
            cell(a.precision, a.intervals.precision),
            cell(a.recall, a.intervals.recall),
            cell(a.f1, a.intervals.f1),
            cell(a.cohen_kappa, a.intervals.cohen_kappa),
        );
    }
    h += "</table>";
    if c.annotators.len() > 1 {
        h += &format!(
            "<p>Fleiss' kappa over the {} frames every annotator judged: {} across the annotators, {} with harl as one more rater.</p>",
            c.fleiss_frames,
            cell(c.fleiss_kappa, c.fleiss_kappa_interval),
            cell(c.fleiss_kappa_with_harl, c.fleiss_kappa_with_harl_interval)
        );
    }
    h += &format!(
        "<p class=\"note\">{} frames with a disagreement; the first {} (95% intervals: block bootstrap, as `harl compare`).</p><div class=\"row\">",
        c.disagreements.len(),
        thumbs.len()
    );
    for t in thumbs {
        h += t;
    }
    h + "</div>\n"
}

fn episode_charts(prefix: &str, row: &EpisodeRow, series: &Series) -> String {
    let p = series.points();
    let title = format!(
        "{}: {} ({}, {} frames{})",
        row.name,
        row.outcome,
        row.setting,
        row.frames,
        if series.width() > 1 {
            format!(", {} frames a point", series.width())
        } else {
            String::new()
        }
    );
    let risk = plot::over_time(
        &format!("{prefix}-risk"),
        "risk factors, P_t and c_t",
        &p,
        &[
            ("c_t", RGBColor(200, 30, 30), &|q: &Point| q.unsafe_),
            ("P_t", RGBColor(30, 30, 30), &|q: &Point| q.probability),
            ("F_p", RGBColor(230, 120, 0), &|q: &Point| q.pedestrian),
            ("F_c", RGBColor(40, 110, 220), &|q: &Point| q.crossing),
            ("F_h", RGBColor(120, 60, 180), &|q: &Point| q.history),
        ],
        (0.0, 1.05),
    );
    let vmax = p.iter().map(|q| q.speed).fold(1.0, f64::max) * 1.05;
    let motion = plot::over_time(
        &format!("{prefix}-motion"),
        "speed (m/s) and action (x10)",
        &p,
        &[
            ("speed", RGBColor(20, 130, 60), &|q: &Point| q.speed),
            ("action x10", RGBColor(200, 90, 20), &|q: &Point| {
                q.action * 10.0
            }),
        ],
        ((-10.0f64).min(-vmax * 0.2), vmax.max(10.0)),
    );
    let dmax = p
        .iter()
        .map(|q| q.distance)
        .filter(|d| d.is_finite())
        .fold(5.0, f64::max)
        * 1.05;
    let distance = plot::over_time(
        &format!("{prefix}-distance"),
        "distance to the pedestrian d_t (m) and reward",
        &p,
        &[
            ("d_t", RGBColor(40, 110, 220), &|q: &Point| q.distance),
            ("reward x10", RGBColor(30, 30, 30), &|q: &Point| {
                q.reward * 10.0
            }),
        ],
        (-10.0, dmax.max(10.0)),
    );
    format!(
        "<h3>{}</h3><div class=\"row\">{risk}{motion}{distance}</div>\n",
        escape(&title)
    )
}

/// harl against those of `humans` that judge frames of `log`; none when none does.
fn judged(
    log: &Path,
    humans: &[crate::compare::Human],
    config: &Config,
) -> Result<Option<crate::compare::Comparison>, Error> {
    // A file judges a log when it names at least one of its labelled frames. One pass
    // with every file; a second only when some named none (they would leave Fleiss'
    // kappa without frames all judged).
    let all = crate::compare::tally(log, humans, config, crate::compare::Bootstrap::default())?;
    if all.annotators.iter().all(|a| a.frames > 0) {
        return Ok(Some(all));
    }
    let mine: Vec<crate::compare::Human> = humans
        .iter()
        .zip(&all.annotators)
        .filter(|(_, a)| a.frames > 0)
        .map(|(h, _)| h.clone())
        .collect();
    if mine.is_empty() {
        return Ok(None);
    }
    crate::compare::tally(log, &mine, config, crate::compare::Bootstrap::default()).map(Some)
}

/// `f(0..n)` on up to one thread a core, the results in order.
fn parallel<T: Send>(n: usize, f: impl Fn(usize) -> T + Sync) -> Vec<T> {
    let threads = std::thread::available_parallelism()
        .map_or(1, |t| t.get())
        .min(n)
        .max(1);
    let next = std::sync::atomic::AtomicUsize::new(0);
    let results: Vec<std::sync::Mutex<Option<T>>> =
        (0..n).map(|_| std::sync::Mutex::new(None)).collect();
    std::thread::scope(|scope| {
        for _ in 0..threads {
            scope.spawn(|| {
                loop {
                    let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    if i >= n {
                        break;
                    }
                    let r = f(i);
                    if let Ok(mut slot) = results[i].lock() {
                        *slot = Some(r);
                    }
                }
            });
        }
    });
    results
        .into_iter()
        .filter_map(|m| m.into_inner().ok().flatten())
        .collect()
}

/// Writes the report of `logs` to `out`, with harl against `humans` on every log whose
/// frames they judge.
pub fn write(
    logs: &[PathBuf],
    humans: &[crate::compare::Human],
    out: &Path,
    config: &Config,
    o: &Options,
) -> Result<Made, Error> {
    // Logs are read on up to one thread a core; each log's samplers have their own
    // seeded streams, so the page does not depend on the threads.
    let mut scans = Vec::with_capacity(logs.len());
    let mut spans = Vec::with_capacity(logs.len());
    for r in parallel(logs.len(), |i| first_pass(&logs[i], config, o, i as u64)) {
        let (scan, span) = r?;
        scans.push(scan);
        spans.push(span);
    }
    let bins: [Bins; 4] = std::array::from_fn(|k| {
        let lo = scans
            .iter()
            .map(|s| s.ranges[k].0)
            .fold(f64::INFINITY, f64::min);
        let hi = scans
            .iter()
            .map(|s| s.ranges[k].1)
            .fold(f64::NEG_INFINITY, f64::max);
        let hi = if hi > lo {
            hi + (hi - lo) * 1e-9
        } else {
            lo + 1.0
        };
        Bins {
            lo,
            hi,
            n: o.bins.max(1),
        }
    });
    // The state sample over all logs: each log's share of it by its frames.
    let total: u64 = scans.iter().map(|s| s.labelled).sum();
    for (i, (s, log)) in scans.iter_mut().zip(logs).enumerate() {
        let k = ((o.sample as f64) * s.labelled as f64 / total.max(1) as f64).ceil() as usize;
        s.sample.k = k.max(1);
        // Files keyed by frame index could name frames of any log: they go with the
        // first log; files keyed by log_time with every log whose frames they name.
        let mine: Vec<crate::compare::Human> = humans
            .iter()
            .filter(|h| i == 0 || h.key == crate::compare::Key::LogTime)
            .cloned()
            .collect();
        if !mine.is_empty() {
            s.comparison = judged(log, &mine, config)?;
        }
    }
    let slots: Vec<std::sync::Mutex<Option<Scan>>> = scans
        .into_iter()
        .map(|s| std::sync::Mutex::new(Some(s)))
        .collect();
    let done = parallel(logs.len(), |i| {
        let mut s = slots[i]
            .lock()
            .ok()
            .and_then(|mut g| g.take())
            .ok_or_else(|| Error::Usage("internal error: a log was read twice".into()))?;
        let mut v = Vec::new();
        label_pass(&logs[i], config, o, &mut s, &spans[i], &bins)?;
        pixel_pass(&logs[i], config, &mut s, &mut v)?;
        Ok::<_, Error>((s, v))
    });
    let mut scans = Vec::with_capacity(logs.len());
    let mut vectors: Vec<(Vec<f32>, Brief)> = Vec::new();
    for r in done {
        let (s, v) = r?;
        scans.push(s);
        vectors.extend(v);
    }
    let started = Instant::now();
    let (coords, explained) = pca2(&vectors.iter().map(|(v, _)| v.clone()).collect::<Vec<_>>());
    let pca_s = started.elapsed().as_secs_f64();
    // Colours span the sample's 2nd to 98th reward percentile: rare large penalties
    // would leave every other frame one colour.
    let (rlo, rhi) = {
        let mut r: Vec<f64> = vectors.iter().map(|(_, b)| b.reward).collect();
        r.sort_by(f64::total_cmp);
        match (r.first(), r.last()) {
            (Some(_), Some(_)) => (
                r[r.len() * 2 / 100],
                r[(r.len() * 98 / 100).min(r.len() - 1)],
            ),
            _ => (bins[0].lo, bins[0].hi),
        }
    };

    let mut h = format!(
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><title>harl report</title><style>{STYLE}</style></head><body>\n<h1>harl report: {} log{}, {} labelled frames</h1>\n",
        scans.len(),
        if scans.len() == 1 { "" } else { "s" },
        total
    );
    h += "<table><tr><th class=\"l\">log</th><th>camera frames</th><th>labelled</th><th>skipped</th><th>unsafe</th><th>episodes</th><th class=\"l\">outcomes</th><th>c_t flips</th></tr>\n";
    for s in &scans {
        let flips = s.flips.seen;
        h += &format!(
            "<tr><td class=\"l\">{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td class=\"l\">{}</td><td>{flips}</td></tr>\n",
            escape(&s.file),
            s.camera_frames,
            s.labelled,
            s.metadata
                .get("skipped_frames")
                .cloned()
                .unwrap_or_else(|| s.camera_frames.saturating_sub(s.labelled).to_string()),
            share(s.unsafe_frames, s.labelled),
            s.episodes,
            escape(
                &s.outcomes
                    .iter()
                    .map(|(k, v)| format!("{v} {k}"))
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        );
    }
    let unsafe_all: u64 = scans.iter().map(|s| s.unsafe_frames).sum();
    h += &format!(
        "<tr><th class=\"l\">all</th><th>{}</th><th>{total}</th><th></th><th>{}</th><th>{}</th><th></th><th>{}</th></tr></table>\n",
        scans.iter().map(|s| s.camera_frames).sum::<u64>(),
        share(unsafe_all, total),
        scans.iter().map(|s| s.episodes).sum::<u64>(),
        scans.iter().map(|s| s.flips.seen).sum::<u64>()
    );

    h += "<h2>All logs</h2>\n";
    let mut all: [Vec<u64>; 4] = std::array::from_fn(|k| vec![0; bins[k].n]);
    for s in &scans {
        for (a, b) in all.iter_mut().zip(&s.hist) {
            for (x, y) in a.iter_mut().zip(b) {
                *x += y;
            }
        }
    }
    h += &histograms("all", &all, &bins);
    h += &format!(
        "<h3>States and actions</h3><p class=\"note\">{} sampled frames, 16x16 grey, on their two principal components ({:.0}% and {:.0}% of the variance; PCA took {:.0} ms); colour: the reward, viridis from {:.3} (dark) to {:.3} (yellow), the sample's 2nd and 98th percentiles.</p><div class=\"row\">",
        vectors.len(),
        explained[0] * 100.0,
        explained[1] * 100.0,
        pca_s * 1e3,
        rlo,
        rhi
    );
    let states: Vec<(f64, f64, f64)> = coords
        .iter()
        .zip(&vectors)
        .map(|(c, (_, b))| (c.0, c.1, b.reward))
        .collect();
    h += &plot::scatter(
        "all-states",
        "frames on their first two principal components, by reward",
        &states,
        ("PC 1", "PC 2"),
        (rlo, rhi),
    );
    let actions: Vec<(f64, f64, f64)> = coords
        .iter()
        .zip(&vectors)
        .filter_map(|(c, (_, b))| b.action.map(|a| (c.0, a, b.reward)))
        .collect();
    if actions.is_empty() {
        h += "<p class=\"note\">No logged actions: no state-action view.</p>";
    } else {
        h += &plot::scatter(
            "all-state-action",
            "state (PC 1) against the logged action, by reward",
            &actions,
            ("PC 1", "action"),
            (rlo, rhi),
        );
    }
    h += "</div>\n";

    for (i, s) in scans.iter().enumerate() {
        let prefix = format!("log{i}");
        h += &format!("<h2>{}</h2>\n<table>", escape(&s.file));
        for (k, v) in &s.metadata {
            h += &format!(
                "<tr><th class=\"l\">{}</th><td class=\"l\">{}</td></tr>",
                escape(k),
                escape(v)
            );
        }
        if s.metadata.is_empty() {
            h += "<tr><td class=\"l\">no harl metadata record</td></tr>";
        }
        h += &format!(
            "</table><p>{} labelled frames, unsafe {}.</p>\n",
            s.labelled,
            share(s.unsafe_frames, s.labelled)
        );
        if scans.len() > 1 {
            h += &histograms(&prefix, &s.hist, &bins);
        }
        h += &format!(
            "<details><summary><b>Episodes</b> ({}: {})</summary><table>",
            s.episodes,
            escape(
                &s.outcomes
                    .iter()
                    .map(|(k, v)| format!("{v} {k}"))
                    .collect::<Vec<_>>()
                    .join(", ")
            )
        );
        h += "<tr><th class=\"l\">episode</th><th class=\"l\">setting</th><th class=\"l\">outcome</th><th>frames</th><th>unsafe</th><th>c_t flips</th></tr>";
        for r in &s.rows {
            h += &format!(
                "<tr><td class=\"l\">{}</td><td class=\"l\">{}</td><td class=\"l\">{}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
                escape(&r.name),
                escape(&r.setting),
                escape(&r.outcome),
                r.frames,
                share(r.unsafe_frames, r.frames),
                r.flips
            );
        }
        h += "</table>";
        if s.episodes > s.rows.len() as u64 {
            h += &format!(
                "<p class=\"note\">and {} more episodes.</p>",
                s.episodes - s.rows.len() as u64
            );
        }
        h += "</details>";
        h += &format!(
            "<p class=\"note\">Over time: {} of {} episodes (collisions first).</p>\n",
            s.shown.len(),
            s.episodes
        );
        for (j, (row, series)) in s.shown.iter().enumerate() {
            h += &episode_charts(&format!("{prefix}-ep{j}"), row, series);
        }
        h += &format!(
            "<h3>Where c_t flips</h3><p class=\"note\">{} of {} flips, sampled uniformly{}.</p><div class=\"row\">",
            s.thumbs.len(),
            s.flips.seen,
            if s.has_annotations {
                "; overlays from /harl/annotations"
            } else {
                "; overlays drawn from the frame's semantic map"
            }
        );
        for t in &s.thumbs {
            h += t;
        }
        h += "</div>\n";
        if let Some(c) = &s.comparison {
            h += &human_section(c, &s.disagreement_thumbs);
        }
    }
    h += "</body></html>\n";
    crate::files::write_atomic(out, h.as_bytes())?;
    Ok(Made {
        logs: scans.len(),
        frames: total,
        bytes: h.len(),
        pca_s,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pca_finds_the_direction_of_most_variance() {
        // Points along (1, 1, 0) with a little spread along (0, 0, 1).
        let x: Vec<Vec<f32>> = (0..50)
            .map(|i| {
                let a = i as f32 / 10.0;
                vec![a, a, if i % 2 == 0 { 0.1 } else { -0.1 }]
            })
            .collect();
        let (c, share) = pca2(&x);
        assert!(share[0] > 0.99, "{share:?}");
        // The first coordinate is the position along the line: it grows with i.
        let sign = (c[49].0 - c[0].0).signum();
        assert!(c.windows(2).all(|w| (w[1].0 - w[0].0) * sign > 0.0));
        // The second is the small spread, +-0.1.
        assert!(c.iter().all(|p| (p.1.abs() - 0.1).abs() < 0.01), "{c:?}");
    }

    #[test]
    fn reservoir_is_uniform_and_bounded() {
        let mut counts = [0u32; 10];
        for seed in 0..2000 {
            let mut r = Reservoir::new(3, seed, 0);
            for i in 0..10 {
                r.offer(i);
            }
            assert_eq!(r.items.len(), 3);
            for i in r.items {
                counts[i] += 1;
            }
        }
        // Each item is kept with probability 3/10: 600 of 2000.
        assert!(counts.iter().all(|c| (480..720).contains(c)), "{counts:?}");
    }
}
