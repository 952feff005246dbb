//! `harl quality SIM.mcap LABELLED.mcap`: the unsafe flag c_t against the simulator's
//! truth, and the reward against an oracle reward from the true distance.
//!
//! A frame **needs yielding** when a pedestrian (from `/sim/actors`, the true state at
//! each camera frame) is ahead of the ego's front by more than 0 and at most
//! `ahead_m`, and stands on the carriageway or the zebra crossing, or (with
//! `horizon_s` > 0) will be on the carriageway within `horizon_s` at its present
//! velocity; hidden pedestrians count unless `count_hidden` is false. The frame is
//! **visible** when one of those pedestrians is in view (at least one pixel). harl's c_t
//! is the prediction, the truth the reference: tp both, fp c_t only, fn truth only.
//! The **oracle reward** is METHOD.md's reward of the frame's own speed, acceleration
//! and dt with c_t = the truth and d = the true gap from the ego's front to the nearest
//! pedestrian that makes the frame need yielding (no safety term without one).
//!
//! Both logs are read as streams; what is kept is a few numbers per camera frame.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use prost::Message as _;
use serde::{Deserialize, Serialize};

use crate::config::Config;
use crate::error::Error;
use crate::proto::harl::v1::{Actors, Episode, actor, episode};

/// What "needs yielding" means (`[quality]` of the configuration).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Definition {
    /// How far ahead of the ego's front a pedestrian matters, m.
    pub ahead_m: f64,
    /// Whether pedestrians the camera does not see count.
    pub count_hidden: bool,
    /// Also count a pedestrian that reaches the carriageway within this many seconds at
    /// its present velocity (0: only those on it now).
    pub horizon_s: f64,
}

impl Default for Definition {
    fn default() -> Self {
        Self {
            ahead_m: 35.0,
            count_hidden: true,
            horizon_s: 0.0,
        }
    }
}

/// The truth at one camera frame.
#[derive(Debug, Clone, Copy)]
struct Truth {
    episode: u32,
    needs_yield: bool,
    visible: bool,
    gap_m: Option<f64>,
}

/// A label's fields that quality needs.
#[derive(Debug, Clone, Copy)]
struct Labelled {
    unsafe_: bool,
    reward: f64,
    speed: f64,
    acceleration: f64,
    dt: f64,
}

/// Counts of one group of frames.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Counts {
    /// Frames with both a truth and a label.
    pub frames: u64,
    /// Frames that need yielding.
    pub needing_yield: u64,
    /// Of those, frames with a yielding pedestrian in view.
    pub needing_yield_visible: u64,
    /// Frames harl flagged.
    pub flagged: u64,
    /// Flagged and needing yield.
    pub tp: u64,
    /// Flagged, not needing yield.
    pub fp: u64,
    /// Needing yield, not flagged.
    pub fn_: u64,
    /// Needing yield with a pedestrian in view, flagged.
    pub tp_visible: u64,
    /// Sum of |reward - oracle reward|.
    #[serde(skip)]
    reward_abs_diff: f64,
}

impl Counts {
    fn add(&mut self, t: &Truth, l: &Labelled, oracle: f64) {
        self.frames += 1;
        self.needing_yield += u64::from(t.needs_yield);
        self.needing_yield_visible += u64::from(t.needs_yield && t.visible);
        self.flagged += u64::from(l.unsafe_);
        self.tp += u64::from(t.needs_yield && l.unsafe_);
        self.fp += u64::from(!t.needs_yield && l.unsafe_);
        self.fn_ += u64::from(t.needs_yield && !l.unsafe_);
        self.tp_visible += u64::from(t.needs_yield && t.visible && l.unsafe_);
        self.reward_abs_diff += (l.reward - oracle).abs();
    }

    fn ratio(a: u64, b: u64) -> Option<f64> {
        (b > 0).then(|| a as f64 / b as f64)
    }

    /// tp / (tp + fp).
    pub fn precision(&self) -> Option<f64> {
        Self::ratio(self.tp, self.tp + self.fp)
    }

    /// tp / (tp + fn).
    pub fn recall(&self) -> Option<f64> {
        Self::ratio(self.tp, self.tp + self.fn_)
    }

    /// Recall over the frames with a yielding pedestrian in view.
    pub fn recall_visible(&self) -> Option<f64> {
        Self::ratio(self.tp_visible, self.needing_yield_visible)
    }

    /// 2 tp / (2 tp + fp + fn).
    pub fn f1(&self) -> Option<f64> {
        Self::ratio(2 * self.tp, 2 * self.tp + self.fp + self.fn_)
    }

    /// Mean |reward - oracle reward|.
    pub fn reward_mae(&self) -> Option<f64> {
        (self.frames > 0).then(|| self.reward_abs_diff / self.frames as f64)
    }

    fn json(&self) -> serde_json::Value {
        serde_json::json!({
            "frames": self.frames,
            "needing_yield": self.needing_yield,
            "needing_yield_visible": self.needing_yield_visible,
            "flagged": self.flagged,
            "tp": self.tp,
            "fp": self.fp,
            "fn": self.fn_,
            "precision": self.precision(),
            "recall": self.recall(),
            "recall_visible": self.recall_visible(),
            "f1": self.f1(),
            "reward_mae": self.reward_mae(),
        })
    }
}

/// The result of `harl quality`.
#[derive(Debug, Clone, Default)]
pub struct Quality {
    /// Every matched frame.
    pub overall: Counts,
    /// By (traffic, occlusion).
    pub settings: BTreeMap<(String, String), Counts>,
    /// By episode index.
    pub episodes: BTreeMap<u32, Counts>,
    /// Episode index to (traffic, occlusion).
    settings_of: HashMap<u32, (String, String)>,
    /// Pearson correlation of reward and oracle reward over all frames.
    pub reward_correlation: Option<f64>,
    /// Camera frames of the simulator log without a label, and labels without truth.
    pub unmatched: (u64, u64),
}

fn bad(file: &str, what: String) -> Error {
    Error::Usage(format!("{file}: {what}"))
}

/// Called with (topic index, log_time, message encoding, bytes) of one message.
type OnMessage<'a> = dyn FnMut(usize, u64, &str, &[u8]) -> Result<(), Error> + 'a;

/// Every message of the channels on `topics` in a log.
pub(crate) fn for_each(path: &Path, topics: &[&str], f: &mut OnMessage<'_>) -> Result<(), Error> {
    crate::mcap_io::walk::each(path, &mut |r| match r {
        crate::mcap_io::walk::Record::Message(c, t, data) => {
            match topics.iter().position(|x| *x == c.topic) {
                Some(i) => f(i, t, &c.encoding, data),
                None => Ok(()),
            }
        }
        _ => Ok(()),
    })
}

/// The truth of one frame from the actors.
fn truth(actors: &Actors, def: &Definition, layout: &crate::sim::world::Layout) -> Truth {
    // The ego's position is the centre of its footprint; its size's x its length.
    let front = actors
        .actors
        .iter()
        .find(|a| a.kind == actor::Kind::Ego as i32)
        .map_or(0.0, |a| {
            a.position.map_or(0.0, |p| p.x) + a.size.map_or(0.0, |s| s.x) / 2.0
        });
    let mut t = Truth {
        episode: actors.episode,
        needs_yield: false,
        visible: false,
        gap_m: None,
    };
    for a in &actors.actors {
        if a.kind != actor::Kind::Pedestrian as i32 || (!a.visible && !def.count_hidden) {
            continue;
        }
        let (Some(p), v) = (a.position, a.velocity.unwrap_or_default()) else {
            continue;
        };
        let gap = p.x - front;
        if !(gap > 0.0 && gap <= def.ahead_m) {
            continue;
        }
        let now = a.on_road || a.on_crossing;
        let soon = def.horizon_s > 0.0 && {
            // Where it crosses the kerb line, if it heads for the road within the horizon.
            let y = p.y;
            let towards = v.y * y < 0.0;
            let to_kerb = (y.abs() - layout.kerb()).max(0.0);
            towards && to_kerb <= v.y.abs() * def.horizon_s
        };
        if now || soon {
            t.needs_yield = true;
            t.visible |= a.visible;
            t.gap_m = Some(t.gap_m.map_or(gap, |g: f64| g.min(gap)));
        }
    }
    t
}

/// Measures the labels of `labelled` against the truth in `sim` (the same file may be
/// given twice: harl's output keeps the simulator's channels).
pub fn measure(
    sim: &Path,
    labelled: &Path,
    config: &Config,
    def: &Definition,
) -> Result<Quality, Error> {
    let layout = crate::sim::world::Layout::default();
    let sim_name = sim.display().to_string();
    let mut truths: BTreeMap<u64, Truth> = BTreeMap::new();
    let mut q = Quality::default();
    for_each(
        sim,
        &["/sim/actors", "/sim/episode"],
        &mut |i, t, enc, data| {
            if enc != "protobuf" {
                return Err(bad(
                    &sim_name,
                    format!("simulator channels in protobuf, found `{enc}`"),
                ));
            }
            if i == 0 {
                let actors = Actors::decode(data).map_err(|e| {
                    bad(
                        &sim_name,
                        format!("/sim/actors at {t} ns: harl.v1.Actors: {e}"),
                    )
                })?;
                truths.insert(t, truth(&actors, def, &layout));
            } else {
                let e = Episode::decode(data).map_err(|e| {
                    bad(
                        &sim_name,
                        format!("/sim/episode at {t} ns: harl.v1.Episode: {e}"),
                    )
                })?;
                if e.event == episode::Event::Start as i32 {
                    q.settings_of.insert(e.index, (e.traffic, e.occlusion));
                }
            }
            Ok(())
        },
    )?;
    if truths.is_empty() {
        return Err(Error::MissingChannel {
            file: sim_name,
            topic: "/sim/actors".into(),
            what: "the simulator's true actor states",
            hint: " (a log written by `harl simulate`)",
        });
    }
    let label_name = labelled.display().to_string();
    let topic = config.topics.reward.clone();
    let mut pairs: Vec<(f64, f64)> = Vec::new();
    let mut labels = 0u64;
    for_each(labelled, &[&topic], &mut |_, t, enc, data| {
        let l = crate::label_codec::decode(enc, data)
            .map_err(|e| bad(&label_name, format!("{topic} at {t} ns: {e}")))?;
        labels += 1;
        let Some(truth) = truths.get(&t) else {
            q.unmatched.1 += 1;
            return Ok(());
        };
        let got = Labelled {
            unsafe_: l.r#unsafe,
            reward: l.reward,
            speed: l.speed_mps,
            acceleration: l.acceleration_mps2,
            dt: l.dt_s,
        };
        let oracle = crate::reward::reward(
            &crate::reward::Inputs {
                speed: got.speed,
                acceleration: got.acceleration,
                dt: got.dt,
                unsafe_: truth.needs_yield,
                distance: truth.gap_m,
                unseen_hazard_distance: None,
            },
            &config.reward,
        )
        .total;
        pairs.push((got.reward, oracle));
        q.overall.add(truth, &got, oracle);
        q.episodes
            .entry(truth.episode)
            .or_default()
            .add(truth, &got, oracle);
        let setting = q
            .settings_of
            .get(&truth.episode)
            .cloned()
            .unwrap_or_else(|| ("?".into(), "?".into()));
        q.settings
            .entry(setting)
            .or_default()
            .add(truth, &got, oracle);
        Ok(())
    })?;
    if labels == 0 {
        return Err(Error::MissingChannel {
            file: label_name,
            topic,
            what: "harl's labels",
            hint: " (a log written by `harl label`)",
        });
    }
    q.unmatched.0 = truths.len() as u64 - q.overall.frames;
    q.reward_correlation = correlation(&pairs);
    Ok(q)
}

fn correlation(pairs: &[(f64, f64)]) -> Option<f64> {
    let n = pairs.len() as f64;
    if pairs.len() < 2 {
        return None;
    }
    let (ma, mb) = pairs
        .iter()
        .fold((0.0, 0.0), |(a, b), (x, y)| (a + x / n, b + y / n));
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (x, y) in pairs {
        sab += (x - ma) * (y - mb);
        saa += (x - ma) * (x - ma);
        sbb += (y - mb) * (y - mb);
    }
    (saa > 0.0 && sbb > 0.0).then(|| sab / (saa * sbb).sqrt())
}

fn cell(v: Option<f64>) -> String {
    v.map_or_else(|| "-".into(), |x| format!("{x:.3}"))
}

impl Quality {
    /// The table by setting, then the overall row.
    pub fn to_table(&self) -> String {
        let mut out = String::from(
            "traffic  occlusion  frames  needing yield  flagged  recall  recall visible  precision     f1  reward MAE\n",
        );
        let rows = self
            .settings
            .iter()
            .map(|((t, o), c)| (t.as_str(), o.as_str(), c))
            .chain(std::iter::once(("all", "", &self.overall)));
        for (t, o, c) in rows {
            out.push_str(&format!(
                "{t:<7}  {o:<9}  {:>6}  {:>13}  {:>7}  {:>6}  {:>14}  {:>9}  {:>5}  {:>10}\n",
                c.frames,
                c.needing_yield,
                c.flagged,
                cell(c.recall()),
                cell(c.recall_visible()),
                cell(c.precision()),
                cell(c.f1()),
                cell(c.reward_mae()),
            ));
        }
        out.push_str(&format!(
            "reward vs oracle reward: correlation {}; unmatched: {} frames without a label, {} labels without truth\n",
            cell(self.reward_correlation),
            self.unmatched.0,
            self.unmatched.1
        ));
        out
    }

    /// The `--json` document.
    pub fn to_json(&self, def: &Definition) -> serde_json::Value {
        serde_json::json!({
            "definition": def,
            "overall": self.overall.json(),
            "settings": self.settings.iter().map(|((t, o), c)| {
                let mut v = c.json();
                v["traffic"] = t.clone().into();
                v["occlusion"] = o.clone().into();
                v
            }).collect::<Vec<_>>(),
            "episodes": self.episodes.iter().map(|(i, c)| {
                let mut v = c.json();
                v["episode"] = (*i).into();
                v
            }).collect::<Vec<_>>(),
            "reward_correlation": self.reward_correlation,
            "frames_without_label": self.unmatched.0,
            "labels_without_truth": self.unmatched.1,
        })
    }
}
