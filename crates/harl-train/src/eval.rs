//! The collision test (`harl-train eval`): a trained policy drives harl's simulator
//! through its library API, seeing what it trained on (the rendered grey frame through
//! the UNet's preprocessing, the semantic map, the encoder with the policy's attention
//! setting, the speed, normalised as in training), N episodes per traffic level and
//! occlusion.
//!
//! Episodes run in lanes side by side so that one encoder pass serves several
//! simulators; an episode depends only on (setting, seed, index), so the lanes change
//! nothing but the speed.
//!
//! Each finished episode is reported with an [`EpisodeTrace`] (`--trace`): its outcome
//! and its last 3 s, with the pedestrian a collision hit, so that a user can tell a
//! flag that came too late from a policy that did not brake on it. [`Driver::ObeyRisk`]
//! drives on the risk tracker's c_t alone, the rates the labels' flag allows without
//! any learning.
//!
//! A [`Recorder`] (`--record`) writes every episode of the test as a simulator log, the
//! very topics `harl simulate` writes, so that the policy's drives can be labelled,
//! inspected and reported like any other: each lane writes its episode into a log of
//! its own in memory, and the recorder appends the finished ones to the file in the
//! order of their settings and indices, whatever order the lanes finish them in.

use std::collections::BTreeMap;
use std::io::{BufWriter, Cursor};
use std::path::Path;

use burn::module::Module;
use burn::tensor::Device;
use harl::Config;
use harl::files::AtomicFile;
use harl::segment::preprocess::{Grey, normalised_input};
use harl::sim::log::{START_NS, SimLog};
use harl::sim::{Occlusion, Outcome, ScenarioOptions, Sim, Traffic};

use crate::features::{Featurizer, Frame};
use crate::fit::{POLICY_FORMAT, PolicyConfig};
use crate::history::Memory;
use crate::inputs::Columns;
use crate::nets::{Actor, Critic, matrix, values};
use crate::risk::{RiskInputs, RiskState};

/// Episodes run side by side.
pub const LANES: usize = 8;

/// A trained policy, ready to act.
pub struct Policy {
    /// Its configuration.
    pub config: PolicyConfig,
    actor: Actor,
    featurizer: Featurizer,
    /// The columns of the featurizer's rows the policy reads.
    columns: Columns,
    device: Device,
    /// The run's critic and the candidate actions it picks among, with
    /// [`Policy::with_q_select`].
    select: Option<(Critic, Vec<f32>)>,
}

impl Policy {
    /// The tracker whose floats the policy reads, if any.
    pub fn risk_inputs(&self) -> Option<&RiskInputs> {
        self.featurizer.risk.as_ref()
    }

    /// The columns of each feature row the policy reads.
    pub fn columns(&self) -> &Columns {
        &self.columns
    }

    /// Loads DIR (`harl-train fit` output).
    pub fn load(dir: &Path, harl: Config) -> Result<Self, String> {
        let (cp, text) = crate::features::read_config(dir, "fit")?;
        let format: toml::Table = toml::from_str(&text).map_err(|e| {
            format!(
                "{}: expected a policy configuration, found {}",
                cp.display(),
                e.message()
            )
        })?;
        let found = format.get("format").and_then(toml::Value::as_integer);
        if found != Some(i64::from(POLICY_FORMAT)) {
            return Err(format!(
                "{}: expected policy format {POLICY_FORMAT}, found {} (written by another version of harl-train)",
                cp.display(),
                found.map_or_else(|| "none".to_string(), |f| f.to_string())
            ));
        }
        let config: PolicyConfig =
            toml::from_str(&text).map_err(|e| format!("{}: {}", cp.display(), e.message()))?;
        if config.risk_inputs().is_some() && config.risk_version != crate::risk::VERSION {
            return Err(format!(
                "{}: expected risk inputs of layout {}, found {} (written by another version of harl-train: fit it again)",
                cp.display(),
                crate::risk::VERSION,
                config.risk_version
            ));
        }
        let featurizer = Featurizer::load(&dir.join("encoder"), config.attention, harl)?
            .with_risk(config.risk_inputs());
        if featurizer.encoder_sha256 != config.encoder_sha256 {
            return Err(format!(
                "{}: expected the encoder the policy trained with (sha256 {}), found {}",
                dir.join("encoder").display(),
                config.encoder_sha256,
                featurizer.encoder_sha256
            ));
        }
        config
            .history
            .validate()
            .map_err(|e| format!("{}: history: {e}", cp.display()))?;
        let columns = config
            .inputs
            .columns(&featurizer.layout())
            .map_err(|e| format!("{}: inputs: {e}", cp.display()))?;
        let dim = config.history.dim(columns.width());
        if dim != config.feature_dim {
            return Err(format!(
                "{}: expected inputs of {} floats, the encoder, inputs and history give {dim}",
                cp.display(),
                config.feature_dim,
            ));
        }
        let device = Device::flex();
        let mut actor = Actor::new(config.feature_dim, &device);
        let wp = dir.join("policy.safetensors");
        crate::nets::load_safetensors(&mut actor, &wp, "the policy's weights")?;
        Ok(Self {
            config,
            actor: actor.valid(),
            featurizer,
            columns,
            device,
            select: None,
        })
    }

    /// Drives with the action the run's final critic (DIR/checkpoint, min of the twin
    /// Q) values most among the actor's own and `k` evenly spaced over [-1, 1], instead
    /// of the actor's alone. Beyond IQL's reference, whose policy is its actor; IQL,
    /// CQL and TD3+BC runs keep a critic, BC and BPPO runs none.
    pub fn with_q_select(mut self, dir: &Path, k: usize) -> Result<Self, String> {
        if k < 2 {
            return Err(format!(
                "--q-select: expected at least 2 actions, found {k}"
            ));
        }
        let path = dir.join("checkpoint").join("critic.bpk");
        if !path.is_file() {
            return Err(format!(
                "{}: expected the run's critic (IQL, CQL and TD3+BC runs keep one), found none",
                path.display()
            ));
        }
        let critic = Critic::new(self.config.feature_dim, &self.device);
        let critic = crate::algo::load_module(critic, &path)?.valid();
        let grid = (0..k)
            .map(|i| -1.0 + 2.0 * i as f32 / (k - 1) as f32)
            .collect();
        self.select = Some((critic, grid));
        Ok(self)
    }

    /// A policy of `config` driving with `actor`: a run's policy before it is written
    /// (BPPO's acceptance test). Refused when the featurizer's rows lack a part the
    /// configuration reads.
    pub fn from_parts(
        config: PolicyConfig,
        featurizer: Featurizer,
        actor: Actor,
    ) -> Result<Self, String> {
        let columns = config.inputs.columns(&featurizer.layout())?;
        Ok(Self {
            config,
            actor,
            featurizer,
            columns,
            device: Device::flex(),
            select: None,
        })
    }

    /// Drives with `actor` from now on.
    pub fn set_actor(&mut self, actor: Actor) {
        self.actor = actor;
    }

    /// The policy's actions for inputs already built and normalised, [B, feature_dim]
    /// -> [B, 1] (off-policy evaluation reads them from the cache).
    pub fn mode(&self, inputs: burn::tensor::Tensor<2>) -> burn::tensor::Tensor<2> {
        self.actor.mean(inputs)
    }

    /// What an episode's first frame needs: an empty memory of earlier frames.
    pub fn memory(&self) -> Memory {
        Memory::new(self.config.history)
    }

    /// The actions for a batch of frames, each of its own episode with its memory
    /// (which remembers the frame).
    pub fn act(
        &self,
        frames: &[Frame<'_>],
        memories: &mut [&mut Memory],
    ) -> Result<Vec<f64>, String> {
        assert_eq!(frames.len(), memories.len(), "a memory per frame");
        let d = self.config.feature_dim;
        let rows = self.featurizer.rows(frames)?;
        let mut inputs = Vec::with_capacity(frames.len() * d);
        let mut picked = vec![0f32; self.columns.width()];
        for (row, memory) in rows
            .chunks_exact(self.featurizer.dim())
            .zip(memories.iter_mut())
        {
            let at = inputs.len();
            self.columns.pick(row, &mut picked);
            memory.input(&picked, &mut inputs);
            self.config.normalisation.apply(&mut inputs[at..]);
        }
        let b = frames.len();
        let obs = matrix(inputs, d, &self.device);
        let mean = values(self.actor.mean(obs.clone()));
        let Some((critic, grid)) = &self.select else {
            return Ok(mean.into_iter().map(f64::from).collect());
        };
        // Per frame: its actor's action first, then the grid.
        let k = grid.len() + 1;
        let mut candidates = Vec::with_capacity(b * k);
        for &m in &mean {
            candidates.push(m);
            candidates.extend_from_slice(grid);
        }
        let (q1, q2) = critic.forward_actions(obs, matrix(candidates.clone(), k, &self.device));
        let q = values(q1.min_pair(q2));
        Ok(q.chunks_exact(k)
            .zip(candidates.chunks_exact(k))
            .map(|(q, a)| {
                // The first best: the actor's own action on a tie.
                let best = (1..k).fold(0, |best, i| if q[i] > q[best] { i } else { best });
                f64::from(a[best])
            })
            .collect())
    }
}

/// One traffic level and occlusion.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Setting {
    /// Pedestrian traffic.
    pub traffic: Traffic,
    /// The occluder.
    pub occlusion: Occlusion,
}

/// What the test found for one setting.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Cell {
    /// `low`, `medium` or `high`.
    pub traffic: String,
    /// `partial` or `full`.
    pub occlusion: String,
    /// Episodes run.
    pub episodes: u64,
    /// Share that reached the goal.
    pub success: f64,
    /// Share that hit a pedestrian.
    pub collision: f64,
    /// Share that ran out of time.
    pub timeout: f64,
    /// Mean stopping distance over the episodes where the ego stopped for the scripted
    /// pedestrian, m; None when it never did.
    pub stopping_distance_m: Option<f64>,
}

/// The test's whole result (`--json`).
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct Report {
    /// The policy directory.
    pub policy: String,
    /// The seed of the episodes.
    pub seed: u64,
    /// One per setting.
    pub cells: Vec<Cell>,
}

/// Frames kept before an episode's end for its [`EpisodeTrace`]: 3 s.
pub const TRACE_FRAMES: usize = 30;

/// One episode of the test as `harl-train eval --trace` writes it: how it ended and,
/// for a collision, what led to it.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct EpisodeTrace {
    /// `low`, `medium` or `high`.
    pub traffic: &'static str,
    /// `partial` or `full`.
    pub occlusion: &'static str,
    /// The episode's index under the test's seed.
    pub index: u64,
    /// How the scripted pedestrian behaves (`visible_then_hidden`, `hidden`).
    pub scripted: &'static str,
    /// `success`, `collision` or `timeout`.
    pub outcome: &'static str,
    /// Frames driven.
    pub frames: u32,
    /// As in [`Cell`], this episode's.
    pub stopping_distance_m: Option<f64>,
    /// Smallest gap between the ego and the scripted pedestrian, m.
    pub min_distance_m: f64,
    /// Share of the frames on which the policy's risk tracker had c_t on (None when the
    /// policy reads no tracker).
    pub unsafe_share: Option<f64>,
    /// The pedestrian hit: its id and whether it was the scripted one.
    pub hit: Option<Hit>,
    /// The last frames, oldest first (up to [`TRACE_FRAMES`]).
    pub last: Vec<TraceStep>,
}

/// The pedestrian a collision hit.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Hit {
    /// Its actor id.
    pub id: u32,
    /// The scenario's scripted crossing pedestrian.
    pub scripted: bool,
}

/// One frame of an [`EpisodeTrace`].
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct TraceStep {
    /// s since the episode's start.
    pub t_s: f64,
    /// The ego's true speed, m/s.
    pub speed_mps: f64,
    /// The policy's action on this frame.
    pub action: f64,
    /// The tracker's c_t on this frame (None without risk inputs).
    pub c_t: Option<bool>,
    /// The hit pedestrian on this frame (collisions only): pixels of it the map shows,
    /// gap ahead of the ego's front (m), lateral position (m), on the road.
    pub hit_pixels: Option<u32>,
    /// See `hit_pixels`.
    pub hit_ahead_m: Option<f64>,
    /// See `hit_pixels`.
    pub hit_y_m: Option<f64>,
    /// See `hit_pixels`.
    pub hit_on_road: Option<bool>,
    /// The risk row the policy read on this frame (`risk::RiskState::row`; empty, and
    /// left out of the JSON, without risk inputs).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub risk: Vec<f32>,
}

/// A frame as the lane keeps it until the episode ends.
struct Kept {
    step: TraceStep,
    pedestrians: Vec<(u32, u32, [f64; 3], bool)>,
    front_x: f64,
}

struct Lane {
    sim: Sim,
    obs: harl::sim::Observation,
    memory: Memory,
    /// The episode's risk tracker, when the policy reads one.
    risk: Option<RiskState>,
    index: u64,
    kept: std::collections::VecDeque<Kept>,
    unsafe_frames: u32,
    /// The episode's own log, with `--record`.
    record: Option<EpisodeLog>,
}

impl Lane {
    /// Remembers the frame the policy just acted on.
    fn keep(&mut self, action: f64, c_t: Option<bool>, risk: &[f32]) {
        if self.kept.len() == TRACE_FRAMES {
            self.kept.pop_front();
        }
        self.unsafe_frames += u32::from(c_t == Some(true));
        let o = &self.obs;
        self.kept.push_back(Kept {
            step: TraceStep {
                t_s: o.t_ns as f64 * 1e-9,
                speed_mps: o.ego.speed,
                action,
                c_t,
                hit_pixels: None,
                hit_ahead_m: None,
                hit_y_m: None,
                hit_on_road: None,
                risk: risk.to_vec(),
            },
            pedestrians: o
                .actors
                .iter()
                .filter(|a| a.kind == harl::sim::episode::ActorKind::Pedestrian)
                .map(|a| (a.id, a.visible_pixels, a.position, a.on_road))
                .collect(),
            front_x: o.ego.front_x,
        });
    }

    /// The finished episode's trace.
    fn trace(&self, setting: Setting, outcome: Outcome) -> EpisodeTrace {
        let stats = self.sim.stats();
        let hit = self.obs.collided.map(|id| Hit {
            id,
            scripted: self.obs.actors.iter().any(|a| a.id == id && a.scripted),
        });
        let last = self
            .kept
            .iter()
            .map(|k| {
                let mut step = k.step.clone();
                if let Some(h) = hit
                    && let Some(&(_, px, pos, road)) = k.pedestrians.iter().find(|p| p.0 == h.id)
                {
                    step.hit_pixels = Some(px);
                    step.hit_ahead_m = Some(pos[0] - k.front_x);
                    step.hit_y_m = Some(pos[1]);
                    step.hit_on_road = Some(road);
                }
                step
            })
            .collect();
        let frames = self.obs.frame;
        EpisodeTrace {
            traffic: setting.traffic.name(),
            occlusion: setting.occlusion.name(),
            index: self.index,
            scripted: self.sim.info().scripted.name(),
            outcome: outcome.name(),
            frames,
            stopping_distance_m: stats.stopping_distance_m,
            min_distance_m: stats.min_distance_m,
            unsafe_share: self
                .risk
                .as_ref()
                .map(|_| f64::from(self.unsafe_frames) / f64::from(frames.max(1))),
            hit,
            last,
        }
    }
}

/// log_time between the starts of two recorded episodes, beyond the test's timeout: so
/// that an episode's times are known when it starts, whichever lane runs it.
const RECORD_GAP_NS: u64 = 2_000_000_000;

/// One episode being recorded: its own log in memory and the log_time of its start.
struct EpisodeLog {
    log: SimLog<Cursor<Vec<u8>>>,
    base: u64,
}

/// The file `--record` writes: the test's episodes as one simulator log (module doc).
pub struct Recorder {
    log: SimLog<BufWriter<std::fs::File>>,
    guard: AtomicFile,
    name: String,
    driver: String,
    /// Episodes of the current setting that ended before an earlier one, by index.
    pending: BTreeMap<u64, Vec<u8>>,
    /// The current setting's next index to write.
    next: u64,
    /// Episodes of the earlier settings.
    before: u64,
    /// Episodes written.
    written: u64,
}

impl Recorder {
    /// A recorder writing to `path` (under a temporary name until [`Recorder::finish`]);
    /// `driver` names who drives in the episodes' markers and controls.
    pub fn create(path: &Path, driver: &str) -> Result<Self, String> {
        let name = path.display().to_string();
        let (guard, file) = AtomicFile::create(path).map_err(|e| e.to_string())?;
        let log = SimLog::new(BufWriter::with_capacity(1 << 20, file), &name)
            .map_err(|e| e.to_string())?;
        Ok(Self {
            log,
            guard,
            name,
            driver: driver.to_string(),
            pending: BTreeMap::new(),
            next: 0,
            before: 0,
            written: 0,
        })
    }

    /// The log of the episode `sim` starts, episode `index` of the current setting,
    /// from the log_time its place in the file gives it.
    fn start(&self, sim: &Sim, index: u64) -> Result<EpisodeLog, String> {
        let slot = (sim.info().layout.timeout_s * 1e9).ceil() as u64 + RECORD_GAP_NS;
        let base = START_NS + (self.before + index) * slot;
        let mut log =
            SimLog::new(Cursor::new(Vec::new()), &self.name).map_err(|e| e.to_string())?;
        log.start_episode(base, sim.info(), &self.driver, sim.camera())
            .map_err(|e| e.to_string())?;
        Ok(EpisodeLog { log, base })
    }

    /// Records the frame `obs` of episode `index` and the action taken on it.
    fn frame(
        &self,
        episode: &mut EpisodeLog,
        index: u64,
        obs: &harl::sim::Observation,
        action: f64,
    ) -> Result<(), String> {
        let base = episode.base;
        episode
            .log
            .observation(base, index as u32, obs)
            .and_then(|()| episode.log.control(base + obs.t_ns, action, &self.driver))
            .map_err(|e| e.to_string())
    }

    /// Ends episode `index` of the current setting on `obs`, the frame it ended on
    /// (recorded without an action), and writes every episode that no earlier one
    /// still holds back.
    fn end(
        &mut self,
        mut episode: EpisodeLog,
        index: u64,
        sim: &Sim,
        obs: &harl::sim::Observation,
        outcome: Outcome,
    ) -> Result<(), String> {
        let base = episode.base;
        let log = episode
            .log
            .observation(base, index as u32, obs)
            .and_then(|()| {
                episode.log.end_episode(
                    base + obs.t_ns,
                    sim.info(),
                    &self.driver,
                    obs.frame + 1,
                    obs.t_ns as f64 / 1e9,
                    outcome,
                    sim.stats(),
                )
            })
            .and_then(|()| episode.log.finish(BTreeMap::new()))
            .map_err(|e| e.to_string())?
            .into_inner();
        self.pending.insert(index, log);
        while let Some(log) = self.pending.remove(&self.next) {
            self.log.append(&log).map_err(|e| e.to_string())?;
            self.next += 1;
            self.written += 1;
        }
        Ok(())
    }

    /// Ends a setting of `episodes` episodes (all of them written).
    fn end_setting(&mut self, episodes: u64) {
        debug_assert!(self.pending.is_empty() && self.next == episodes);
        self.before += episodes;
        self.next = 0;
    }

    /// Writes the metadata (`harl.simulate`, as `harl simulate` does, with the test's
    /// seed so that a policy trained on the log refuses it as a test seed) and renames
    /// the file to its name; returns the episodes written.
    pub fn finish(self, seed: u64) -> Result<u64, String> {
        let metadata = BTreeMap::from([
            ("version".to_string(), env!("CARGO_PKG_VERSION").to_string()),
            ("episodes".to_string(), self.written.to_string()),
            ("seed".to_string(), seed.to_string()),
            ("policy".to_string(), self.driver.clone()),
            ("recorded_by".to_string(), "harl-train eval".to_string()),
            (
                "frame_period_ns".to_string(),
                harl::sim::episode::FRAME_NS.to_string(),
            ),
        ]);
        let out = self.log.finish(metadata).map_err(|e| e.to_string())?;
        let file = out
            .into_inner()
            .map_err(|e| format!("{}: cannot write: {}", self.name, e.error()))?;
        self.guard.commit(file).map_err(|e| e.to_string())?;
        Ok(self.written)
    }
}

/// Who drives the test.
#[derive(Clone, Copy)]
pub enum Driver<'a> {
    /// A trained policy.
    Policy(&'a Policy),
    /// No learning: full braking while a risk tracker with these settings has c_t on, else
    /// towards the episode's speed limit. What a policy that learnt the labels' safety flag
    /// perfectly would do, so its rates are what the labels allow.
    ObeyRisk(&'a RiskInputs),
}

impl Driver<'_> {
    fn memory(&self) -> Memory {
        match self {
            Self::Policy(p) => p.memory(),
            Self::ObeyRisk(_) => Memory::new(crate::history::History::NONE),
        }
    }

    fn risk_state(&self, harl: &Config) -> Option<RiskState> {
        match self {
            Self::Policy(p) => p.featurizer.risk_state(),
            Self::ObeyRisk(inputs) => Some(RiskState::new(inputs, harl)),
        }
    }
}

/// [`run_driver`] for each of `settings`, in order, [`LANES`] episodes side by side,
/// each episode written to `record` when given.
pub fn run_driver_settings(
    driver: Driver<'_>,
    harl: &Config,
    settings: &[Setting],
    episodes: u64,
    seed: u64,
    progress: &mut dyn FnMut(&EpisodeTrace),
    mut record: Option<&mut Recorder>,
) -> Result<Vec<Cell>, String> {
    settings
        .iter()
        .map(|&s| {
            run_driver(
                driver,
                harl,
                s,
                episodes,
                seed,
                LANES,
                &mut *progress,
                record.as_deref_mut(),
            )
        })
        .collect()
}

/// [`run_driver_settings`] with a trained policy (the fit's acceptance test, the table).
pub fn run_settings(
    policy: &Policy,
    harl: &Config,
    settings: &[Setting],
    episodes: u64,
    seed: u64,
    progress: &mut dyn FnMut(&EpisodeTrace),
) -> Result<Vec<Cell>, String> {
    run_driver_settings(
        Driver::Policy(policy),
        harl,
        settings,
        episodes,
        seed,
        progress,
        None,
    )
}

/// The mean success rate over `cells` (0 for none).
pub fn mean_success(cells: &[Cell]) -> f64 {
    cells.iter().map(|c| c.success).sum::<f64>() / cells.len().max(1) as f64
}

/// Runs `episodes` episodes of `setting` with `seed` driven by `driver`, `lanes` of them
/// side by side (the result does not depend on it: a test holds it); `progress` hears
/// of each episode as it ends, with its trace; `record` writes each episode.
#[expect(
    clippy::too_many_arguments,
    reason = "the test's settings and its two outlets"
)]
pub fn run_driver(
    driver: Driver<'_>,
    harl: &Config,
    setting: Setting,
    episodes: u64,
    seed: u64,
    lanes: usize,
    progress: &mut dyn FnMut(&EpisodeTrace),
    mut record: Option<&mut Recorder>,
) -> Result<Cell, String> {
    let width = lanes.max(1) as u64;
    let options = ScenarioOptions {
        traffic: setting.traffic,
        occlusion: setting.occlusion,
    };
    let model = &harl.model;
    let mut next = 0u64;
    let mut lanes: Vec<Lane> = Vec::new();
    let (mut success, mut collision, mut timeout) = (0u64, 0u64, 0u64);
    let mut stops = Vec::new();
    let start = |i: u64, record: Option<&Recorder>| -> Result<Lane, String> {
        let (sim, obs) = Sim::start(options, seed, i);
        let record = record.map(|r| r.start(&sim, i)).transpose()?;
        Ok(Lane {
            sim,
            obs,
            memory: driver.memory(),
            risk: driver.risk_state(harl),
            index: i,
            kept: std::collections::VecDeque::with_capacity(TRACE_FRAMES),
            unsafe_frames: 0,
            record,
        })
    };
    while next < episodes.min(width) {
        lanes.push(start(next, record.as_deref())?);
        next += 1;
    }
    while !lanes.is_empty() {
        let risks: Vec<Vec<f32>> = lanes
            .iter_mut()
            .map(|l| {
                l.risk
                    .as_mut()
                    .map_or_else(Vec::new, |r| r.row(&l.obs.semantic, l.obs.t_ns).to_vec())
            })
            .collect();
        // c_t is the row's first float (risk::RiskState::row); None without a tracker.
        let c_t: Vec<Option<bool>> = risks.iter().map(|r| r.first().map(|&c| c > 0.5)).collect();
        let actions = match driver {
            Driver::Policy(policy) => policy_actions(policy, model, &mut lanes, &risks)?,
            Driver::ObeyRisk(_) => lanes
                .iter()
                .zip(&c_t)
                .map(|(l, c)| {
                    if *c == Some(true) {
                        -1.0
                    } else {
                        let limit = l.sim.info().layout.speed_limit_mps;
                        (0.15 + 0.45 * (limit - l.obs.ego.speed)).clamp(-0.5, 1.0)
                    }
                })
                .collect(),
        };
        // Every lane steps on its own action; finished lanes are then replaced by the
        // next episodes in order, or dropped once none are left.
        let mut done = Vec::new();
        for (i, lane) in lanes.iter_mut().enumerate() {
            lane.keep(actions[i], c_t[i], &risks[i]);
            if let (Some(episode), Some(r)) = (&mut lane.record, record.as_deref()) {
                r.frame(episode, lane.index, &lane.obs, actions[i])?;
            }
            lane.obs = lane.sim.step(actions[i]);
            if let Some(outcome) = lane.obs.outcome {
                if let (Some(episode), Some(r)) = (lane.record.take(), record.as_deref_mut()) {
                    r.end(episode, lane.index, &lane.sim, &lane.obs, outcome)?;
                }
                match outcome {
                    Outcome::Success => success += 1,
                    Outcome::Collision => collision += 1,
                    Outcome::Timeout => timeout += 1,
                }
                stops.extend(lane.sim.stats().stopping_distance_m);
                progress(&lane.trace(setting, outcome));
                done.push(i);
            }
        }
        let mut drop = Vec::new();
        for i in done {
            if next < episodes {
                lanes[i] = start(next, record.as_deref())?;
                next += 1;
            } else {
                drop.push(i);
            }
        }
        for i in drop.into_iter().rev() {
            lanes.swap_remove(i);
        }
    }
    if let Some(r) = record {
        r.end_setting(episodes);
    }
    let n = episodes.max(1) as f64;
    Ok(Cell {
        traffic: setting.traffic.name().to_string(),
        occlusion: setting.occlusion.name().to_string(),
        episodes,
        success: success as f64 / n,
        collision: collision as f64 / n,
        timeout: timeout as f64 / n,
        stopping_distance_m: if stops.is_empty() {
            None
        } else {
            Some(stops.iter().sum::<f64>() / stops.len() as f64)
        },
    })
}

/// The policy's actions for the lanes' frames (one encoder pass for all of them).
fn policy_actions(
    policy: &Policy,
    model: &harl::config::Model,
    lanes: &mut [Lane],
    risks: &[Vec<f32>],
) -> Result<Vec<f64>, String> {
    let images: Vec<Vec<f32>> = lanes
        .iter()
        .map(|l| {
            let grey = Grey {
                width: harl::sim::camera::SIZE,
                height: harl::sim::camera::SIZE,
                data: l.obs.image.clone(),
            };
            normalised_input(&grey, model.input_size as usize, model)
        })
        .collect();
    let (frames, mut memories): (Vec<Frame<'_>>, Vec<&mut Memory>) = lanes
        .iter_mut()
        .zip(images.iter().zip(risks))
        .map(|(l, (image, risk))| {
            let frame = Frame {
                risk,
                image,
                map: &l.obs.semantic,
                speed_mps: l
                    .obs
                    .speed_samples
                    .last()
                    .map_or(l.obs.ego.speed, |s| s.speed_mps),
            };
            (frame, &mut l.memory)
        })
        .unzip();
    policy.act(&frames, &mut memories)
}

/// The table of a report, one line per setting, rates in percent.
pub fn table(report: &Report) -> String {
    let mut s =
        String::from("traffic  occlusion  episodes  success  collision  timeout  stopping_m\n");
    for c in &report.cells {
        s.push_str(&format!(
            "{:<8} {:<10} {:>8} {:>7.0}% {:>9.0}% {:>7.0}% {:>11}\n",
            c.traffic,
            c.occlusion,
            c.episodes,
            100.0 * c.success,
            100.0 * c.collision,
            100.0 * c.timeout,
            c.stopping_distance_m
                .map_or_else(|| "-".to_string(), |d| format!("{d:.2}"))
        ));
    }
    s
}

/// The default seed of the test's episodes (any seed the training logs used is refused).
pub const DEFAULT_SEED: u64 = 1_000_003;

/// Checks that `seed` is not one of the training logs'.
pub fn check_seed(config: &PolicyConfig, seed: u64, dir: &Path) -> Result<(), String> {
    if config.sim_seeds.contains(&seed) {
        return Err(format!(
            "--seed {seed}: the policy in {} trained on simulator logs of this seed; evaluation episodes must differ from the training ones",
            dir.display()
        ));
    }
    Ok(())
}

/// All six settings, in the paper's order.
pub fn all_settings() -> Vec<Setting> {
    let mut v = Vec::new();
    for traffic in [Traffic::Low, Traffic::Medium, Traffic::High] {
        for occlusion in [Occlusion::Partial, Occlusion::Full] {
            v.push(Setting { traffic, occlusion });
        }
    }
    v
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_obey_risk_driver_brakes_exactly_while_c_t_is_on() {
        let harl = Config::default();
        let setting = Setting {
            traffic: Traffic::Low,
            occlusion: Occlusion::Full,
        };
        let mut traces = Vec::new();
        let cell = run_driver(
            Driver::ObeyRisk(&RiskInputs::Preset(crate::risk::RiskFeatures::Motion)),
            &harl,
            setting,
            3,
            7_000_001,
            LANES,
            &mut |t| traces.push(t.clone()),
            None,
        )
        .expect("the test runs");
        assert_eq!(traces.len(), 3);
        assert!((cell.success + cell.collision + cell.timeout - 1.0).abs() < 1e-9);
        let mut on = 0;
        for t in &traces {
            let share = t.unsafe_share.expect("the driver reads a tracker");
            assert!((0.0..=1.0).contains(&share), "{t:?}");
            for s in &t.last {
                // The trace keeps the row the driver read; c_t is its first float.
                assert_eq!(s.risk.len(), crate::risk::DIM, "{s:?}");
                assert_eq!(s.c_t, Some(s.risk[0] > 0.5), "{s:?}");
                match s.c_t {
                    Some(true) => {
                        on += 1;
                        assert_eq!(s.action, -1.0, "{s:?}");
                    }
                    Some(false) => assert!(s.action > -1.0, "{s:?}"),
                    None => panic!("no c_t recorded: {s:?}"),
                }
            }
        }
        // The occluded crossing ahead turns c_t on in every episode's approach.
        assert!(
            traces.iter().all(|t| t.unsafe_share > Some(0.0)),
            "{traces:?}"
        );
        assert!(on > 0);
    }
}
