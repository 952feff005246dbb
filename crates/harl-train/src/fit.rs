//! A training run (`harl-train fit`): features from the cache, the dataset's episodes
//! split and relabelled as asked, batches drawn, the algorithm stepped, and the run's
//! directory kept current.
//!
//! DIR holds `config.toml` (everything the policy needs: algorithm, hyper-parameters,
//! encoder, attention, the features' normalisation, the reward scale), `encoder/` (a
//! copy of the encoder, so a policy directory stands alone), `metrics.jsonl`,
//! `checkpoint/` (every network and optimizer state, the step and the sampler's state:
//! `--resume` continues from it and ends where an uninterrupted run would),
//! `policy.safetensors` (the actor) and, last, `summary.json`.

use std::io::Write;
use std::ops::ControlFlow;
use std::path::{Path, PathBuf};
use std::time::Instant;

use burn::tensor::Device;
use harl::sim::rng::Rng;

use crate::algo::{self, AlgoKind, Algorithm, Batch, Hyper};
use crate::cache::FeatureSet;
use crate::encoder::EncoderConfig;
use crate::history::History;
use crate::inputs::{Columns, Inputs, RowLayout};
use crate::nets::matrix;

/// The format of a policy directory; bumped when its layout changes.
pub const POLICY_FORMAT: u32 = 1;

/// What `harl-train fit` was asked.
#[derive(Debug, Clone)]
pub struct FitOptions {
    /// The algorithm.
    pub algo: AlgoKind,
    /// Gradient steps.
    pub steps: u64,
    /// Transitions per step.
    pub batch_size: usize,
    /// Seed of the networks' initialisation, the split, UDS and the sampler.
    pub seed: u64,
    /// UDS: the share of whole episodes relabelled with zero reward.
    pub uds: Option<f64>,
    /// Share of episodes held out for the TD error.
    pub heldout: f64,
    /// Metrics every this many steps.
    pub log_every: u64,
    /// A checkpoint every this many steps.
    pub checkpoint_every: u64,
    /// Continue from DIR/checkpoint.
    pub resume: bool,
    /// The run's directory.
    pub out: PathBuf,
    /// Earlier frames stacked into each input.
    pub history: History,
    /// CQL: tune the conservative multiplier (Lagrange).
    pub cql_lagrange: bool,
    /// BPPO: episodes a setting of the collision test that accepts an improved policy
    /// (0: the off-policy estimate decides).
    pub accept_by_sim: u64,
    /// BPPO: improvement steps between two acceptance decisions.
    pub accept_every: u64,
    /// BPPO: the trust region of the off-policy acceptance, in pi_b's standard
    /// deviations (0: none).
    pub trust: f64,
    /// IQL: the expectile of the value regression.
    pub expectile: f64,
    /// IQL: the inverse temperature of the advantage weights.
    pub temperature: f64,
    /// TD3+BC: the weight of the Q term against the BC term.
    pub alpha: f64,
    /// The parts of each row the policy reads.
    pub inputs: Inputs,
}

impl Default for FitOptions {
    /// `harl-train fit`'s defaults (its flags take theirs from here): IQL, 100,000
    /// steps of 256, seed 0, a tenth of the episodes held out, metrics every 1000 steps
    /// and a checkpoint every 10,000, no history; `out` is empty.
    fn default() -> Self {
        Self {
            algo: AlgoKind::Iql,
            steps: 100_000,
            batch_size: 256,
            seed: 0,
            uds: None,
            heldout: 0.1,
            log_every: 1000,
            checkpoint_every: 10_000,
            resume: false,
            out: PathBuf::new(),
            history: History::NONE,
            cql_lagrange: false,
            accept_by_sim: 0,
            accept_every: 1,
            trust: algo::BppoHyper::default().trust,
            expectile: Hyper::default().expectile,
            temperature: Hyper::default().temperature,
            alpha: algo::Td3BcHyper::default().alpha,
            inputs: Inputs::ALL,
        }
    }
}

impl FitOptions {
    /// BPPO's improvement steps between two decisions unless told: 100 when the
    /// collision test decides (each decision runs episodes), else every step.
    pub fn default_accept_every(by_sim: bool) -> u64 {
        if by_sim { 100 } else { 1 }
    }

    /// Checks the options before any work (exit 2).
    pub fn validate(&self) -> Result<(), String> {
        if self.steps == 0 {
            return Err("--steps: expected at least 1".into());
        }
        if self.batch_size == 0 {
            return Err("--batch-size: expected at least 1".into());
        }
        if let Some(u) = self.uds
            && !(0.0..=1.0).contains(&u)
        {
            return Err(format!("--uds: expected a fraction in [0, 1], found {u}"));
        }
        if !(0.0..1.0).contains(&self.heldout) {
            return Err(format!(
                "--heldout: expected a fraction in [0, 1), found {}",
                self.heldout
            ));
        }
        if self.log_every == 0 || self.checkpoint_every == 0 {
            return Err("--log-every and --checkpoint-every: expected at least 1".into());
        }
        if !(self.expectile > 0.0 && self.expectile < 1.0) {
            return Err(format!(
                "--expectile: expected a number in (0, 1), found {}",
                self.expectile
            ));
        }
        if !(self.temperature > 0.0 && self.temperature.is_finite()) {
            return Err(format!(
                "--temperature: expected a positive number, found {}",
                self.temperature
            ));
        }
        at_least_zero("--alpha", self.alpha)?;
        at_least_zero("--trust", self.trust)?;
        self.history.validate()
    }
}

/// `flag`'s value must be a finite number of at least 0.
fn at_least_zero(flag: &str, value: f64) -> Result<(), String> {
    if value >= 0.0 && value.is_finite() {
        Ok(())
    } else {
        Err(format!(
            "{flag}: expected a number at least 0, found {value}"
        ))
    }
}

/// Per-feature shift and scale: rows are fed as (x - mean) / std.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Normalisation {
    /// Means over the training rows.
    pub mean: Vec<f32>,
    /// Standard deviations, floored at [`STD_FLOOR`].
    pub std: Vec<f32>,
}

/// Features that hardly vary are not blown up.
pub const STD_FLOOR: f32 = 1e-3;

impl Normalisation {
    /// Applies to one row in place.
    pub fn apply(&self, row: &mut [f32]) {
        for ((x, m), s) in row.iter_mut().zip(&self.mean).zip(&self.std) {
            *x = (*x - m) / s;
        }
    }
}

/// DIR/config.toml.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct PolicyConfig {
    /// [`POLICY_FORMAT`].
    pub format: u32,
    /// harl-train's version.
    pub version: String,
    /// The algorithm.
    pub algo: AlgoKind,
    /// Its hyper-parameters.
    pub hyper: Hyper,
    /// Transitions per step.
    pub batch_size: usize,
    /// The run's seed.
    pub seed: u64,
    /// UDS fraction, if any.
    pub uds: Option<f64>,
    /// Whether the encoder's cube was boosted by the masks.
    pub attention: bool,
    /// The encoder's shape.
    pub encoder: EncoderConfig,
    /// sha256 of the encoder's weights.
    pub encoder_sha256: String,
    /// Floats of the policy's input: the columns it reads of a row ([`Inputs`]) times
    /// (1 + `history.frames`).
    pub feature_dim: usize,
    /// Earlier frames stacked into each input (none for policies written before it).
    #[serde(default)]
    pub history: History,
    /// The parts of each row the policy reads (the whole row unless written).
    #[serde(default, skip_serializing_if = "Inputs::is_all")]
    pub inputs: Inputs,
    /// The risk tracker's inputs in each row (`--risk-features paper|motion`), if any.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub risk_features: Option<crate::risk::RiskFeatures>,
    /// The `[risk]` table the rows' tracker ran with instead (`--risk-features FILE`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub risk_config: Option<crate::risk::RiskFile>,
    /// The layout of those rows ([`crate::risk::VERSION`]; 1 for policies written
    /// before the corridors joined them).
    #[serde(default = "first_risk_version")]
    pub risk_version: u32,
    /// Rewards are multiplied by this before training (IQL reference: 1000 over the
    /// spread of episode returns).
    pub reward_scale: f64,
    /// The logs trained on.
    pub data: Vec<String>,
    /// Simulator seeds of the logs trained on (from their `harl.simulate` metadata):
    /// the collision test refuses them.
    pub sim_seeds: Vec<u64>,
    /// Feature normalisation.
    pub normalisation: Normalisation,
}

fn first_risk_version() -> u32 {
    1
}

impl PolicyConfig {
    /// The tracker whose floats the policy's rows carry, if any.
    pub fn risk_inputs(&self) -> Option<crate::risk::RiskInputs> {
        crate::risk::RiskInputs::from_saved(self.risk_features, self.risk_config.as_ref())
    }
}

/// What a finished run reports (DIR/summary.json).
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct Summary {
    /// The algorithm's flag value.
    pub algo: String,
    /// Steps trained.
    pub steps: u64,
    /// Wall time of the training steps, s (feature caching excluded).
    pub wall_s: f64,
    /// Steps over their own wall time.
    pub steps_per_s: f64,
    /// Transitions per step.
    pub batch_size: usize,
    /// Floats of the policy's input.
    pub feature_dim: usize,
    /// Transitions in the dataset (training and held out).
    pub transitions: u64,
    /// Episodes in the dataset.
    pub episodes: u64,
    /// Episodes held out for the TD error.
    pub heldout_episodes: u64,
    /// Episodes relabelled with zero reward (UDS).
    pub uds_episodes: u64,
    /// The last metrics line's held-out TD error.
    pub td_error_heldout: Option<f64>,
    /// The last metrics line's held-out action error: mean squared difference of the
    /// policy's action and the logged one.
    #[serde(default)]
    pub action_mse_heldout: Option<f64>,
}

/// The episodes' roles in a run.
#[derive(Debug, Clone, PartialEq)]
pub struct Split {
    /// Per episode: held out.
    pub heldout: Vec<bool>,
    /// Per episode: reward set to zero (UDS).
    pub zeroed: Vec<bool>,
}

/// Draws the held-out and UDS episodes: a seeded shuffle of whole episodes, so the
/// same seed and data give the same split.
pub fn split(episodes: u32, seed: u64, heldout: f64, uds: Option<f64>) -> Split {
    let n = episodes as usize;
    let pick = |stream: u64, fraction: f64, at_least_one: bool| {
        let mut order: Vec<usize> = (0..n).collect();
        let mut rng = Rng::stream(seed, stream);
        for i in (1..n).rev() {
            order.swap(i, rng.below(i + 1));
        }
        let mut k = (fraction * n as f64).round() as usize;
        if at_least_one && fraction > 0.0 && n >= 2 {
            k = k.clamp(1, n - 1);
        }
        let mut chosen = vec![false; n];
        for &i in &order[..k.min(n)] {
            chosen[i] = true;
        }
        chosen
    };
    Split {
        heldout: pick(1, heldout, true),
        zeroed: uds.map_or_else(|| vec![false; n], |u| pick(2, u, false)),
    }
}

/// The IQL reference's reward scale: 1000 over the spread of episode returns.
pub fn reward_scale(returns: &[f64]) -> f64 {
    let lo = returns.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = returns.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    if returns.is_empty() || hi - lo < 1e-9 {
        1.0
    } else {
        1000.0 / (hi - lo)
    }
}

/// Why a run cannot go on.
#[derive(Debug, thiserror::Error)]
pub enum FitError {
    /// Bad options or a policy directory that does not match them (exit 2).
    #[error("{0}")]
    Usage(String),
    /// Bad input data (exit 3).
    #[error("{0}")]
    Input(String),
    /// The run's own files (exit 1).
    #[error("{0}")]
    Io(String),
    /// Stopped by the caller after this step; the checkpoint holds it (exit 130).
    #[error("interrupted after step {0}; the checkpoint holds it: --resume continues")]
    Interrupted(u64),
}

impl FitError {
    /// The exit status.
    pub fn exit_code(&self) -> i32 {
        match self {
            Self::Usage(_) => 2,
            Self::Input(_) => 3,
            Self::Io(_) => 1,
            Self::Interrupted(_) => 130,
        }
    }
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> FitError + '_ {
    move |e| FitError::Io(format!("{}: {e}", path.display()))
}

/// Writes `bytes` to `path` through a temporary file beside it.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), FitError> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, bytes).map_err(io_err(&tmp))?;
    std::fs::rename(&tmp, path).map_err(io_err(path))
}

/// The sampler's and the run's position, saved with a checkpoint.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
struct State {
    step: u64,
    rng: u64,
    metrics_lines: u64,
    wall_s: f64,
    /// Loss sums (f64 bits: JSON numbers need not read back to the same float) and
    /// steps since the last metrics line.
    sums: Vec<(String, u64)>,
    since: u64,
    /// Per loss, the steps that gave it (a figure a step does not have, NaN, is not
    /// counted: BPPO's phases have figures of their own).
    #[serde(default)]
    counts: Vec<u64>,
}

/// Mean of inputs over the training transitions' states (a pass over the rows).
fn normalisation(
    set: &FeatureSet,
    history: History,
    columns: &Columns,
    train: &[usize],
) -> Result<Normalisation, FitError> {
    let d = history.dim(columns.width());
    let (mut sum, mut sq) = (vec![0f64; d], vec![0f64; d]);
    let mut row = vec![0f32; d];
    for &i in train {
        set.read_input(set.transitions[i].obs, history, columns, &mut row)
            .map_err(|e| FitError::Io(e.to_string()))?;
        for (j, &x) in row.iter().enumerate() {
            sum[j] += f64::from(x);
            sq[j] += f64::from(x) * f64::from(x);
        }
    }
    let n = train.len().max(1) as f64;
    let mean: Vec<f32> = sum.iter().map(|s| (s / n) as f32).collect();
    let std = sq
        .iter()
        .zip(&sum)
        .map(|(q, s)| {
            let var = (q / n - (s / n) * (s / n)).max(0.0);
            (var.sqrt() as f32).max(STD_FLOOR)
        })
        .collect();
    Ok(Normalisation { mean, std })
}

/// The seed of the collision test that accepts BPPO's improved policies (not the
/// evaluation's default, so that the final test is on episodes no decision saw).
pub const ACCEPT_SEED: u64 = 2_000_003;

/// BPPO's `--accept-by-sim N`: a policy's mean success rate over the six settings of the
/// collision test, N episodes each, through the same observation pipeline as
/// `harl-train eval`.
fn sim_judge(
    config: &PolicyConfig,
    prepared: &Prepared,
    episodes: u64,
) -> Result<algo::Judge, FitError> {
    if config.sim_seeds.contains(&ACCEPT_SEED) {
        return Err(FitError::Usage(format!(
            "--accept-by-sim: the training logs were simulated with seed {ACCEPT_SEED}, the acceptance test's"
        )));
    }
    let harl = harl::Config::default();
    let featurizer =
        crate::features::Featurizer::load(&prepared.encoder_dir, prepared.attention, harl.clone())
            .map_err(FitError::Input)?
            .with_risk(prepared.risk.clone());
    // The policy is built around the first candidate and drives with each next one
    // (its inputs checked here, so that building it cannot fail).
    config
        .inputs
        .columns(&featurizer.layout())
        .map_err(FitError::Usage)?;
    let mut parts = Some((config.clone(), featurizer));
    let mut policy: Option<crate::eval::Policy> = None;
    Ok(Box::new(move |actor: &crate::nets::Actor| {
        let actor = burn::module::Module::valid(actor);
        let policy = match (policy.as_mut(), parts.take()) {
            (Some(p), _) => {
                p.set_actor(actor);
                p
            }
            (None, Some((config, featurizer))) => {
                let built = crate::eval::Policy::from_parts(config, featurizer, actor);
                policy.insert(built.expect("the inputs were checked before"))
            }
            (None, None) => unreachable!("the parts make the policy once"),
        };
        let settings = crate::eval::all_settings();
        match crate::eval::run_settings(
            policy,
            &harl,
            &settings,
            episodes,
            ACCEPT_SEED,
            &mut |_| (),
        ) {
            Ok(cells) => crate::eval::mean_success(&cells),
            Err(e) => {
                eprintln!("harl-train: the acceptance test failed, the candidate is rejected: {e}");
                f64::NAN
            }
        }
    }))
}

/// Gathers a batch of transitions `idx` (normalised, rewards scaled and UDS-zeroed).
pub struct Sampler<'a> {
    /// The features.
    pub set: &'a FeatureSet,
    /// Their normalisation.
    pub norm: &'a Normalisation,
    /// Per episode: reward zeroed.
    pub zeroed: &'a [bool],
    /// Reward multiplier.
    pub reward_scale: f64,
    /// Earlier frames stacked into each input.
    pub history: History,
    /// The columns of each row read.
    pub columns: &'a Columns,
    /// Per transition, the logged next action and the discounted return (BPPO); zeros
    /// without them.
    pub extras: Option<&'a Extras>,
}

/// What BPPO reads beside a transition: the action logged at its next state (SARSA)
/// and the discounted return from it to its episode's end (the value's target).
#[derive(Debug, Clone, Default)]
pub struct Extras {
    /// Per transition: the next transition's action (its own at an episode's end).
    pub next_action: Vec<f32>,
    /// Per transition: sum of discount^k times the (scaled, UDS-zeroed) reward k steps on.
    pub ret: Vec<f32>,
}

/// [`Extras`] of every transition of `set`: a transition's successor is the one whose
/// state is its next state, within the episode and unless it is terminal.
pub fn extras(set: &FeatureSet, zeroed: &[bool], reward_scale: f64, discount: f64) -> Extras {
    let ts = &set.transitions;
    let by_obs: std::collections::HashMap<u64, usize> =
        ts.iter().enumerate().map(|(i, t)| (t.obs, i)).collect();
    let succ: Vec<Option<usize>> = ts
        .iter()
        .enumerate()
        .map(|(i, t)| {
            by_obs
                .get(&t.next)
                .copied()
                .filter(|&j| j > i && ts[j].episode == t.episode && !t.terminal)
        })
        .collect();
    let mut ret = vec![0f64; ts.len()];
    for i in (0..ts.len()).rev() {
        let t = &ts[i];
        let r = if zeroed[t.episode as usize] {
            0.0
        } else {
            f64::from(t.reward) * reward_scale
        };
        ret[i] = r + succ[i].map_or(0.0, |j| discount * ret[j]);
    }
    Extras {
        next_action: ts
            .iter()
            .zip(&succ)
            .map(|(t, s)| s.map_or(t.action, |j| ts[j].action))
            .collect(),
        ret: ret.into_iter().map(|r| r as f32).collect(),
    }
}

impl Sampler<'_> {
    /// The batch of transitions `idx`.
    pub fn batch(&self, idx: &[usize], device: &Device) -> Result<Batch, FitError> {
        let d = self.history.dim(self.columns.width());
        let n = idx.len();
        let (mut obs, mut next) = (vec![0f32; n * d], vec![0f32; n * d]);
        let (mut action, mut reward, mut mask) = (vec![0f32; n], vec![0f32; n], vec![0f32; n]);
        let (mut next_action, mut ret) = (vec![0f32; n], vec![0f32; n]);
        for (k, &i) in idx.iter().enumerate() {
            let t = &self.set.transitions[i];
            let (o, x) = (&mut obs[k * d..(k + 1) * d], &mut next[k * d..(k + 1) * d]);
            self.set
                .read_input(t.obs, self.history, self.columns, o)
                .and_then(|()| self.set.read_input(t.next, self.history, self.columns, x))
                .map_err(|e| FitError::Io(e.to_string()))?;
            self.norm.apply(o);
            self.norm.apply(x);
            action[k] = t.action;
            reward[k] = if self.zeroed[t.episode as usize] {
                0.0
            } else {
                (f64::from(t.reward) * self.reward_scale) as f32
            };
            mask[k] = if t.terminal { 0.0 } else { 1.0 };
            if let Some(e) = self.extras {
                next_action[k] = e.next_action[i];
                ret[k] = e.ret[i];
            }
        }
        Ok(Batch {
            obs: matrix(obs, d, device),
            action: matrix(action, 1, device),
            reward: matrix(reward, 1, device),
            next: matrix(next, d, device),
            mask: matrix(mask, 1, device),
            next_action: matrix(next_action, 1, device),
            ret: matrix(ret, 1, device),
        })
    }
}

/// Everything a run needs, prepared.
pub struct Prepared {
    /// The features.
    pub set: FeatureSet,
    /// The encoder's shape and hash.
    pub encoder: (EncoderConfig, String),
    /// The encoder's directory (copied into the policy's).
    pub encoder_dir: PathBuf,
    /// Whether attention was on.
    pub attention: bool,
    /// The risk tracker's inputs in the rows, if any.
    pub risk: Option<crate::risk::RiskInputs>,
    /// The logs.
    pub data: Vec<String>,
    /// Their simulator seeds.
    pub sim_seeds: Vec<u64>,
}

impl Prepared {
    /// Floats of each part of the rows.
    pub fn layout(&self) -> RowLayout {
        RowLayout::of(&self.encoder.0, self.risk.is_some())
    }

    /// The columns a policy reading `inputs` picks from the rows; refused when a part
    /// is not in them (exit 2) or the cache's rows are not of this layout (exit 3).
    pub fn columns(&self, inputs: &Inputs) -> Result<Columns, FitError> {
        let columns = inputs.columns(&self.layout()).map_err(FitError::Usage)?;
        if self.set.feature_dim != columns.row() && !self.set.transitions.is_empty() {
            return Err(FitError::Input(format!(
                "{}: expected feature rows of {} floats (the encoder's and risk inputs' layout), found {}",
                self.data.join(", "),
                columns.row(),
                self.set.feature_dim
            )));
        }
        Ok(columns)
    }
}

/// Runs (or resumes) training into `options.out`. `progress(step)` hears of each step;
/// when it breaks, the run saves a checkpoint of that step and ends with
/// [`FitError::Interrupted`].
pub fn fit(
    options: &FitOptions,
    prepared: &Prepared,
    progress: &mut dyn FnMut(u64) -> ControlFlow<()>,
) -> Result<Summary, FitError> {
    options.validate().map_err(FitError::Usage)?;
    let set = &prepared.set;
    if set.transitions.is_empty() {
        return Err(FitError::Input(format!(
            "{}: expected labelled transitions, found none",
            prepared.data.join(", ")
        )));
    }
    let out = &options.out;
    let split = split(set.episodes, options.seed, options.heldout, options.uds);
    let (mut train, mut held) = (Vec::new(), Vec::new());
    for (i, t) in set.transitions.iter().enumerate() {
        if split.heldout[t.episode as usize] {
            held.push(i);
        } else {
            train.push(i);
        }
    }
    let mut returns = vec![0f64; set.episodes as usize];
    for &i in &train {
        let t = &set.transitions[i];
        if !split.zeroed[t.episode as usize] {
            returns[t.episode as usize] += f64::from(t.reward);
        }
    }
    let returns: Vec<f64> = returns
        .iter()
        .enumerate()
        .filter(|(e, _)| !split.heldout[*e])
        .map(|(_, r)| *r)
        .collect();
    let reward_scale = match options.algo {
        AlgoKind::Bc => 1.0,
        AlgoKind::Iql | AlgoKind::Cql | AlgoKind::Td3Bc | AlgoKind::Bppo => reward_scale(&returns),
    };
    let mut hyper = Hyper {
        steps: options.steps,
        expectile: options.expectile,
        temperature: options.temperature,
        ..Hyper::default()
    };
    hyper.cql.lagrange = options.cql_lagrange;
    hyper.bppo.accept_by_sim = options.accept_by_sim;
    hyper.bppo.accept_every = options.accept_every.max(1);
    hyper.bppo.trust = options.trust;
    hyper.td3bc.alpha = options.alpha;
    let history = options.history;
    let columns = prepared.columns(&options.inputs)?;
    let dim = history.dim(columns.width());
    let norm = normalisation(set, history, &columns, &train)?;
    let config = PolicyConfig {
        format: POLICY_FORMAT,
        version: env!("CARGO_PKG_VERSION").to_string(),
        algo: options.algo,
        hyper: hyper.clone(),
        batch_size: options.batch_size,
        seed: options.seed,
        uds: options.uds,
        attention: prepared.attention,
        encoder: prepared.encoder.0.clone(),
        encoder_sha256: prepared.encoder.1.clone(),
        feature_dim: dim,
        history,
        inputs: options.inputs.clone(),
        risk_features: prepared.risk.as_ref().and_then(|r| r.preset()),
        risk_config: prepared.risk.as_ref().and_then(|r| r.file().cloned()),
        risk_version: crate::risk::VERSION,
        reward_scale,
        data: prepared.data.clone(),
        sim_seeds: prepared.sim_seeds.clone(),
        normalisation: norm.clone(),
    };
    let config_text = toml::to_string(&config).map_err(|e| FitError::Io(e.to_string()))?;
    let ckpt = out.join("checkpoint");
    let metrics_path = out.join("metrics.jsonl");

    let device = Device::flex();
    device.seed(options.seed);
    let mut algo = algo::build(options.algo, dim, &hyper, options.seed, &device);
    if options.algo == AlgoKind::Bppo && options.accept_by_sim > 0 {
        algo.set_judge(sim_judge(&config, prepared, options.accept_by_sim)?);
    }
    let mut state = State {
        step: 0,
        rng: Rng::stream(options.seed, 3).state(),
        metrics_lines: 0,
        wall_s: 0.0,
        sums: Vec::new(),
        since: 0,
        counts: Vec::new(),
    };
    if options.resume {
        let old = std::fs::read_to_string(out.join("config.toml")).map_err(|e| {
            FitError::Usage(format!(
                "{}: cannot resume: {e}",
                out.join("config.toml").display()
            ))
        })?;
        if old != config_text {
            return Err(FitError::Usage(format!(
                "{}: cannot resume: the run there has another configuration (algorithm, hyper-parameters, data, encoder or seed differ)",
                out.join("config.toml").display()
            )));
        }
        recover_checkpoint(&ckpt)?;
        let sp = ckpt.join("state.json");
        let text = std::fs::read(&sp)
            .map_err(|e| FitError::Usage(format!("{}: cannot resume: {e}", sp.display())))?;
        state = serde_json::from_slice(&text)
            .map_err(|e| FitError::Usage(format!("{}: {e}", sp.display())))?;
        algo.load(&ckpt).map_err(FitError::Usage)?;
        truncate_lines(&metrics_path, state.metrics_lines)?;
    } else {
        if out.join("config.toml").exists() {
            return Err(FitError::Usage(format!(
                "{}: a run is there already: give --resume to continue it, or another --out",
                out.display()
            )));
        }
        std::fs::create_dir_all(out).map_err(io_err(out))?;
        write_atomic(&out.join("config.toml"), config_text.as_bytes())?;
        copy_encoder(&prepared.encoder_dir, &out.join("encoder"))?;
        std::fs::write(&metrics_path, b"").map_err(io_err(&metrics_path))?;
    }
    let extras = (options.algo == AlgoKind::Bppo)
        .then(|| extras(set, &split.zeroed, reward_scale, hyper.discount));
    let sampler = Sampler {
        set,
        norm: &norm,
        zeroed: &split.zeroed,
        reward_scale,
        history,
        columns: &columns,
        extras: extras.as_ref(),
    };
    // Up to 1024 transitions spread evenly over a list.
    let probe = |of: &[usize]| -> Result<Option<Batch>, FitError> {
        if of.is_empty() {
            return Ok(None);
        }
        let step = (of.len() / 1024).max(1);
        let idx: Vec<usize> = of.iter().step_by(step).take(1024).copied().collect();
        sampler.batch(&idx, &device).map(Some)
    };
    let heldout_batch = probe(&held)?;
    let train_batch = probe(&train)?;
    let mut metrics = std::fs::OpenOptions::new()
        .append(true)
        .open(&metrics_path)
        .map_err(io_err(&metrics_path))?;
    let mut rng = Rng::new(state.rng);
    let counts = std::mem::take(&mut state.counts);
    let mut sums: Vec<(String, f64, u64)> = std::mem::take(&mut state.sums)
        .into_iter()
        .enumerate()
        .map(|(i, (k, bits))| {
            (
                k,
                f64::from_bits(bits),
                counts.get(i).copied().unwrap_or(state.since),
            )
        })
        .collect();
    let mut since = state.since;
    let mut last_td = None;
    let mut last_mse = None;
    let mut clock = Instant::now();
    let mut idx = vec![0usize; options.batch_size];
    while state.step < options.steps {
        for i in &mut idx {
            *i = train[rng.below(train.len())];
        }
        let batch = sampler.batch(&idx, &device)?;
        let losses = algo.update(&batch, state.step);
        if sums.is_empty() {
            sums = losses
                .iter()
                .map(|(k, _)| ((*k).to_string(), 0.0, 0))
                .collect();
        }
        for (s, (_, v)) in sums.iter_mut().zip(&losses) {
            if !v.is_nan() {
                s.1 += v;
                s.2 += 1;
            }
        }
        since += 1;
        state.step += 1;
        let stop = progress(state.step).is_break();
        let done = state.step == options.steps;
        if state.step.is_multiple_of(options.log_every) || done {
            let mut line = serde_json::Map::new();
            line.insert("step".into(), state.step.into());
            for (k, s, n) in &sums {
                let v = if *n > 0 {
                    (s / *n as f64).into()
                } else {
                    serde_json::Value::Null
                };
                line.insert(k.clone(), v);
            }
            let td = heldout_batch.as_ref().and_then(|b| algo.td_error(b));
            last_td = td;
            line.insert(
                "td_error_heldout".into(),
                td.map_or(serde_json::Value::Null, Into::into),
            );
            // How far the policy's action is from the logged one on episodes it never
            // trained on: for a cloned driver, the gap to its training loss is
            // overfitting.
            let mse = heldout_batch.as_ref().map(|b| action_mse(algo.actor(), b));
            last_mse = mse;
            line.insert(
                "action_mse_heldout".into(),
                mse.map_or(serde_json::Value::Null, Into::into),
            );
            let mse = train_batch.as_ref().map(|b| action_mse(algo.actor(), b));
            line.insert(
                "action_mse_train".into(),
                mse.map_or(serde_json::Value::Null, Into::into),
            );
            writeln!(metrics, "{}", serde_json::Value::Object(line))
                .map_err(io_err(&metrics_path))?;
            state.metrics_lines += 1;
            sums.clear();
            since = 0;
        }
        if state.step.is_multiple_of(options.checkpoint_every) || done || stop {
            state.wall_s += clock.elapsed().as_secs_f64();
            clock = Instant::now();
            state.rng = rng.state();
            state.sums = sums
                .iter()
                .map(|(k, v, _)| (k.clone(), v.to_bits()))
                .collect();
            state.counts = sums.iter().map(|(_, _, n)| *n).collect();
            state.since = since;
            metrics.flush().map_err(io_err(&metrics_path))?;
            save_checkpoint(&*algo, &state, &ckpt)?;
        }
        if stop && !done {
            return Err(FitError::Interrupted(state.step));
        }
    }
    save_policy(algo.actor(), &out.join("policy.safetensors"))?;
    let held_eps = split.heldout.iter().filter(|&&h| h).count() as u64;
    let summary = Summary {
        algo: options.algo.name().to_string(),
        steps: options.steps,
        wall_s: state.wall_s,
        steps_per_s: options.steps as f64 / state.wall_s.max(1e-9),
        batch_size: options.batch_size,
        feature_dim: dim,
        transitions: set.transitions.len() as u64,
        episodes: u64::from(set.episodes),
        heldout_episodes: held_eps,
        uds_episodes: split.zeroed.iter().filter(|&&z| z).count() as u64,
        td_error_heldout: last_td,
        action_mse_heldout: last_mse,
    };
    let json = serde_json::to_vec_pretty(&summary).map_err(|e| FitError::Io(e.to_string()))?;
    write_atomic(&out.join("summary.json"), &json)?;
    Ok(summary)
}

fn action_mse(actor: &crate::nets::Actor, b: &Batch) -> f64 {
    use burn::module::Module;
    let mean = actor.valid().mean(b.obs.clone());
    crate::nets::scalar((mean - b.action.clone()).powi_scalar(2).mean())
}

fn truncate_lines(path: &Path, lines: u64) -> Result<(), FitError> {
    let text = std::fs::read_to_string(path).map_err(io_err(path))?;
    let kept: String = text.split_inclusive('\n').take(lines as usize).collect();
    std::fs::write(path, kept).map_err(io_err(path))
}

fn save_checkpoint(algo: &dyn Algorithm, state: &State, dir: &Path) -> Result<(), FitError> {
    let tmp = fresh_checkpoint(dir)?;
    algo.save(&tmp).map_err(FitError::Io)?;
    let json = serde_json::to_vec_pretty(state).map_err(|e| FitError::Io(e.to_string()))?;
    commit_checkpoint(&tmp, &json, dir)
}

/// The three names of a checkpoint directory `dir`: itself, the next one being written
/// (`.tmp`) and the one it replaces (`.old`).
fn checkpoint_names(dir: &Path) -> (PathBuf, PathBuf) {
    (dir.with_extension("tmp"), dir.with_extension("old"))
}

/// An empty directory to write the next checkpoint of `dir` into.
pub(crate) fn fresh_checkpoint(dir: &Path) -> Result<PathBuf, FitError> {
    let (tmp, _) = checkpoint_names(dir);
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(io_err(&tmp))?;
    }
    std::fs::create_dir_all(&tmp).map_err(io_err(&tmp))?;
    Ok(tmp)
}

/// Finishes the checkpoint written into `tmp` with its `state.json` (written last,
/// through a rename, so a directory with one is whole) and puts it in place of `dir`
/// by renames alone: `dir` to `.old`, `tmp` to `dir`, then `.old` removed. A process
/// killed at any point leaves a whole checkpoint under one of the names, and
/// [`recover_checkpoint`] finds it.
pub(crate) fn commit_checkpoint(tmp: &Path, state_json: &[u8], dir: &Path) -> Result<(), FitError> {
    write_atomic(&tmp.join("state.json"), state_json)?;
    let (_, old) = checkpoint_names(dir);
    if old.exists() {
        std::fs::remove_dir_all(&old).map_err(io_err(&old))?;
    }
    if dir.exists() {
        std::fs::rename(dir, &old).map_err(io_err(dir))?;
    }
    std::fs::rename(tmp, dir).map_err(io_err(dir))?;
    if old.exists() {
        std::fs::remove_dir_all(&old).map_err(io_err(&old))?;
    }
    Ok(())
}

/// Puts back the newest whole checkpoint of `dir` when a killed run left it under the
/// name `.tmp` or `.old` (between the renames of [`commit_checkpoint`]). Whether `dir`
/// then holds one: its `state.json`.
pub(crate) fn recover_checkpoint(dir: &Path) -> Result<bool, FitError> {
    let whole = |d: &Path| d.join("state.json").exists();
    if whole(dir) {
        return Ok(true);
    }
    let (tmp, old) = checkpoint_names(dir);
    let Some(found) = [&tmp, &old].into_iter().find(|d| whole(d)) else {
        return Ok(false);
    };
    if dir.exists() {
        std::fs::remove_dir_all(dir).map_err(io_err(dir))?;
    }
    std::fs::rename(found, dir).map_err(io_err(dir))?;
    // What is left under the other name is older or partial.
    for rest in [&tmp, &old] {
        if rest.exists() {
            std::fs::remove_dir_all(rest).map_err(io_err(rest))?;
        }
    }
    Ok(true)
}

fn copy_encoder(from: &Path, to: &Path) -> Result<(), FitError> {
    std::fs::create_dir_all(to).map_err(io_err(to))?;
    for name in ["config.toml", "encoder.safetensors"] {
        std::fs::copy(from.join(name), to.join(name)).map_err(io_err(&from.join(name)))?;
    }
    Ok(())
}

fn save_policy(actor: &crate::nets::Actor, path: &Path) -> Result<(), FitError> {
    use burn::module::Module;
    use burn::store::{ModuleSnapshot, SafetensorsStore};
    let tmp = path.with_extension("tmp");
    let mut store = SafetensorsStore::from_file(&tmp);
    actor
        .valid()
        .save_into(&mut store)
        .map_err(|e| FitError::Io(format!("{}: {e}", tmp.display())))?;
    std::fs::rename(&tmp, path).map_err(io_err(path))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A run killed between the renames of a checkpoint keeps a whole one: under
    /// `.tmp` (the newer) or `.old`, and recovery puts it back; a half-written `.tmp`
    /// (no state.json) is never taken.
    #[test]
    fn a_checkpoint_survives_a_kill_at_any_point_of_its_commit() {
        let root = std::env::temp_dir().join(format!("harl-ckpt-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        let dir = root.join("checkpoint");
        let write = |step: u32| {
            let tmp = fresh_checkpoint(&dir).unwrap();
            std::fs::write(tmp.join("weights"), step.to_string()).unwrap();
            commit_checkpoint(&tmp, step.to_string().as_bytes(), &dir).unwrap();
        };
        let step = || std::fs::read_to_string(dir.join("state.json")).unwrap();
        write(1);
        write(2);
        assert_eq!(step(), "2");
        assert!(!dir.with_extension("old").exists() && !dir.with_extension("tmp").exists());
        // Killed after `dir` went to `.old` and before `.tmp` came in: the newer wins.
        let tmp = fresh_checkpoint(&dir).unwrap();
        std::fs::write(tmp.join("state.json"), "3").unwrap();
        std::fs::rename(&dir, dir.with_extension("old")).unwrap();
        assert!(recover_checkpoint(&dir).unwrap());
        assert_eq!(step(), "3");
        assert!(!dir.with_extension("old").exists(), "the older one is gone");
        // Killed while writing `.tmp` with `dir` moved away: `.old` is the whole one.
        std::fs::rename(&dir, dir.with_extension("old")).unwrap();
        let tmp = fresh_checkpoint(&dir).unwrap();
        std::fs::write(tmp.join("weights"), "4").unwrap();
        assert!(recover_checkpoint(&dir).unwrap());
        assert_eq!(step(), "3");
        // Nothing whole anywhere.
        std::fs::remove_dir_all(&dir).unwrap();
        assert!(!recover_checkpoint(&dir).unwrap());
        let _ = std::fs::remove_dir_all(&root);
    }

    #[test]
    fn split_is_seeded_and_keeps_both_sides() {
        let a = split(10, 7, 0.1, Some(0.5));
        assert_eq!(a, split(10, 7, 0.1, Some(0.5)));
        assert_ne!(a.zeroed, split(10, 8, 0.1, Some(0.5)).zeroed);
        assert_eq!(a.heldout.iter().filter(|&&h| h).count(), 1);
        assert_eq!(a.zeroed.iter().filter(|&&z| z).count(), 5);
        // Two episodes: one held out, one trained on.
        assert_eq!(
            split(2, 1, 0.1, None)
                .heldout
                .iter()
                .filter(|&&h| h)
                .count(),
            1
        );
        assert!(split(1, 1, 0.1, None).heldout.iter().all(|&h| !h));
    }

    #[test]
    fn iql_settings_out_of_range_are_refused() {
        FitOptions::default().validate().unwrap();
        for (expectile, temperature, flag) in [
            (1.0, 3.0, "--expectile"),
            (0.0, 3.0, "--expectile"),
            (f64::NAN, 3.0, "--expectile"),
            (0.7, 0.0, "--temperature"),
            (0.7, f64::INFINITY, "--temperature"),
        ] {
            let o = FitOptions {
                expectile,
                temperature,
                ..FitOptions::default()
            };
            assert!(
                o.validate().unwrap_err().starts_with(flag),
                "{expectile} {temperature}"
            );
        }
    }

    #[test]
    fn a_negative_or_infinite_alpha_is_refused() {
        for alpha in [-0.5, f64::INFINITY, f64::NAN] {
            let o = FitOptions {
                alpha,
                ..FitOptions::default()
            };
            assert!(o.validate().unwrap_err().starts_with("--alpha"), "{alpha}");
        }
        let o = FitOptions {
            alpha: 0.0,
            ..FitOptions::default()
        };
        o.validate().unwrap();
    }

    #[test]
    fn reward_scale_is_the_reference_one() {
        assert_eq!(reward_scale(&[10.0, -40.0, 60.0]), 10.0);
        assert_eq!(reward_scale(&[5.0]), 1.0);
    }
}
