//! Offline RL algorithms behind one seam: [`Algorithm`] takes batches of transitions and
//! updates its networks; every algorithm ends in an [`Actor`] whose mean is the policy.
//!
//! - [`Iql`]: implicit Q-learning. The defaults are the reference implementation's
//!   (Kostrikov et al., 2021, its MuJoCo settings): expectile 0.7, temperature 3.0,
//!   advantage weights clipped at 100, twin Q with a soft target (0.005), discount 0.99,
//!   2x256 MLPs, Adam 3e-4 for all three networks and a cosine decay of the actor's rate
//!   over the run. Each step updates V, then the actor, then Q, then the target, as the
//!   reference does.
//! - [`Bc`]: behaviour cloning, the actor's log-likelihood of the logged action: the
//!   floor any offline RL result must clear.
//!
//! - [`Cql`]: conservative Q-learning on a SAC learner ([`cql`]).
//! - [`Td3Bc`]: TD3 with a behaviour-cloning term in the actor's loss ([`td3bc`]).
//!
//! - [`Bppo`]: behavior proximal policy optimisation ([`bppo`]).

use std::path::Path;

use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::tensor::{Device, Tensor};
use harl::sim::rng::Rng;

use crate::nets::{Actor, Critic, Mlp, matrix, scalar, soft_update};

pub mod bppo;
pub mod cql;
pub mod td3bc;

pub use bppo::{Bppo, BppoHyper};
pub use cql::{Cql, CqlHyper};
pub use td3bc::{Td3Bc, Td3BcHyper};

/// One batch of transitions, on the plain (no autodiff) device.
pub struct Batch {
    /// States, [B, D] (normalised features).
    pub obs: Tensor<2>,
    /// Actions, [B, 1].
    pub action: Tensor<2>,
    /// Rewards (scaled), [B, 1].
    pub reward: Tensor<2>,
    /// Next states, [B, D].
    pub next: Tensor<2>,
    /// 1 where the next state may be bootstrapped from, 0 at a terminal, [B, 1].
    pub mask: Tensor<2>,
    /// The action logged at the next state, [B, 1] (BPPO's SARSA backup; zeros for the
    /// others).
    pub next_action: Tensor<2>,
    /// The discounted return from the state on, [B, 1] (BPPO's value target; zeros for
    /// the others).
    pub ret: Tensor<2>,
}

/// Named losses and figures of one step.
pub type Losses = Vec<(&'static str, f64)>;

/// Which algorithm (`--algo`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AlgoKind {
    /// Implicit Q-learning.
    Iql,
    /// Behaviour cloning.
    Bc,
    /// Conservative Q-learning.
    Cql,
    /// TD3 with behaviour cloning.
    #[serde(rename = "td3bc")]
    Td3Bc,
    /// Behavior proximal policy optimisation.
    Bppo,
}

impl AlgoKind {
    /// The flag value.
    pub fn name(self) -> &'static str {
        match self {
            Self::Iql => "iql",
            Self::Bc => "bc",
            Self::Cql => "cql",
            Self::Td3Bc => "td3bc",
            Self::Bppo => "bppo",
        }
    }
}

/// Hyper-parameters (written into the run's config.toml).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Hyper {
    /// Adam's learning rate, every network.
    pub learning_rate: f64,
    /// Discount.
    pub discount: f64,
    /// Soft target update rate.
    pub tau: f64,
    /// IQL: expectile of the value regression.
    pub expectile: f64,
    /// IQL: inverse temperature of the advantage weights.
    pub temperature: f64,
    /// IQL: advantage weights are clipped at this.
    pub max_weight: f64,
    /// Steps of the run (the actor's cosine schedule spans them).
    pub steps: u64,
    /// CQL's own.
    pub cql: CqlHyper,
    /// TD3+BC's own.
    pub td3bc: Td3BcHyper,
    /// BPPO's own.
    pub bppo: BppoHyper,
}

impl Default for Hyper {
    fn default() -> Self {
        Self {
            learning_rate: 3e-4,
            discount: 0.99,
            tau: 0.005,
            expectile: 0.7,
            temperature: 3.0,
            max_weight: 100.0,
            steps: 100_000,
            cql: CqlHyper::default(),
            td3bc: Td3BcHyper::default(),
            bppo: BppoHyper::default(),
        }
    }
}

/// What every algorithm offers the run loop.
pub trait Algorithm {
    /// One gradient step on `batch` (step numbers from 0).
    fn update(&mut self, batch: &Batch, step: u64) -> Losses;
    /// The mean squared TD error of the critic on `batch` (None without a critic).
    fn td_error(&self, batch: &Batch) -> Option<f64>;
    /// The policy.
    fn actor(&self) -> &Actor;
    /// Writes every network and optimizer state under `dir`.
    fn save(&self, dir: &Path) -> Result<(), String>;
    /// Reads what [`Algorithm::save`] wrote.
    fn load(&mut self, dir: &Path) -> Result<(), String>;
    /// Hands over a judge of policies (BPPO's `--accept-by-sim`); others ignore it.
    fn set_judge(&mut self, _judge: Judge) {}
}

/// A policy's score by the collision test (its mean success rate; NaN when the test
/// failed): BPPO keeps an improved policy only when it scores higher.
pub type Judge = Box<dyn FnMut(&Actor) -> f64>;

/// A new algorithm of `kind` for states of `dim` floats; `seed` seeds the noise of
/// those that draw actions (CQL, TD3+BC).
pub fn build(
    kind: AlgoKind,
    dim: usize,
    hyper: &Hyper,
    seed: u64,
    device: &Device,
) -> Box<dyn Algorithm> {
    match kind {
        AlgoKind::Iql => Box::new(Iql::new(dim, hyper.clone(), device)),
        AlgoKind::Bc => Box::new(Bc::new(dim, hyper.clone(), device)),
        AlgoKind::Cql => Box::new(Cql::new(dim, hyper.clone(), seed, device)),
        AlgoKind::Td3Bc => Box::new(Td3Bc::new(dim, hyper.clone(), seed, device)),
        AlgoKind::Bppo => Box::new(Bppo::new(dim, hyper.clone(), seed, device)),
    }
}

/// Standard normal noise, [rows, 1], from `rng` (Box-Muller: the learners' noise needs
/// the Gaussian's tails, not the simulator's bounded variates).
fn normals(rng: &mut Rng, rows: usize, device: &Device) -> Tensor<2> {
    let mut v = Vec::with_capacity(rows);
    while v.len() < rows {
        let (u1, u2) = (1.0 - rng.uniform(), rng.uniform());
        let r = (-2.0 * u1.ln()).sqrt();
        let t = 2.0 * std::f64::consts::PI * u2;
        v.push((r * t.cos()) as f32);
        v.push((r * t.sin()) as f32);
    }
    v.truncate(rows);
    matrix(v, 1, device)
}

/// Uniform noise in [lo, hi), [rows, 1], from `rng`.
fn uniforms(rng: &mut Rng, rows: usize, lo: f64, hi: f64, device: &Device) -> Tensor<2> {
    let v = (0..rows).map(|_| rng.range(lo, hi) as f32).collect();
    matrix(v, 1, device)
}

fn save_rng(rng: &Rng, path: &Path) -> Result<(), String> {
    std::fs::write(path, rng.state().to_string()).map_err(|e| format!("{}: {e}", path.display()))
}

fn load_rng(path: &Path) -> Result<Rng, String> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    text.trim().parse().map(Rng::new).map_err(|e| {
        format!(
            "{}: expected the noise generator's state, found {e}",
            path.display()
        )
    })
}

fn adam() -> ModuleOptimizer {
    AdamConfig::new().with_epsilon(1e-8).init()
}

fn cosine(lr: f64, step: u64, steps: u64) -> f64 {
    let t = (step as f64 / steps.max(1) as f64).min(1.0);
    lr * 0.5 * (1.0 + (std::f64::consts::PI * t).cos())
}

pub(crate) fn save_module<M: Module>(m: &M, path: &Path) -> Result<(), String> {
    m.clone()
        .save_file(path)
        .map_err(|e| format!("{}: {e}", path.display()))
}

pub(crate) fn load_module<M: Module>(m: M, path: &Path) -> Result<M, String> {
    m.try_load_file(path)
        .map_err(|e| format!("{}: {e}", path.display()))
}

pub(crate) fn load_optimizer(o: ModuleOptimizer, path: &Path) -> Result<ModuleOptimizer, String> {
    o.load(path).map_err(|e| format!("{}: {e}", path.display()))
}

pub(crate) fn save_optimizer(o: &ModuleOptimizer, path: &Path) -> Result<(), String> {
    o.save(path).map_err(|e| format!("{}: {e}", path.display()))
}

/// Implicit Q-learning.
pub struct Iql {
    critic: Critic,
    target: Critic,
    value: Mlp,
    actor: Actor,
    opt_critic: ModuleOptimizer,
    opt_value: ModuleOptimizer,
    opt_actor: ModuleOptimizer,
    hyper: Hyper,
}

impl Iql {
    /// Fresh networks for states of `dim` floats, drawn from the device's generator.
    pub fn new(dim: usize, hyper: Hyper, device: &Device) -> Self {
        let ad = device.clone().autodiff();
        let critic = Critic::new(dim, &ad);
        Self {
            target: critic.valid(),
            critic,
            value: Mlp::new(dim, 1, &ad),
            actor: Actor::new(dim, &ad),
            opt_critic: adam(),
            opt_value: adam(),
            opt_actor: adam(),
            hyper,
        }
    }
}

impl Algorithm for Iql {
    fn update(&mut self, b: &Batch, step: u64) -> Losses {
        let h = &self.hyper;
        let (tq1, tq2) = self.target.forward(b.obs.clone(), b.action.clone());
        let q = tq1.min_pair(tq2);

        // V: expectile regression towards min Q of the target.
        let v = self.value.forward(b.obs.clone().autodiff());
        let diff = q.clone().autodiff() - v;
        let weight = diff
            .clone()
            .lower_elem(0.0)
            .float()
            .mul_scalar(1.0 - 2.0 * h.expectile)
            .add_scalar(h.expectile);
        let value_loss = (weight * diff.powi_scalar(2)).mean();
        let grads = GradientsParams::from_grads(value_loss.backward(), &self.value);
        self.value = self
            .opt_value
            .step(h.learning_rate, self.value.clone(), grads);
        let value = self.value.valid();

        // Actor: advantage-weighted log-likelihood.
        let v = value.forward(b.obs.clone());
        let adv = q.clone() - v;
        let w = adv.mul_scalar(h.temperature).exp().clamp_max(h.max_weight);
        let logp = self
            .actor
            .log_prob(b.obs.clone().autodiff(), b.action.clone().autodiff());
        let actor_loss = -(w.clone().autodiff() * logp).mean();
        let grads = GradientsParams::from_grads(actor_loss.backward(), &self.actor);
        let lr = cosine(h.learning_rate, step, h.steps);
        self.actor = self.opt_actor.step(lr, self.actor.clone(), grads);

        // Q: towards r + discount * V(s').
        let next_v = value.forward(b.next.clone());
        let target = b.reward.clone() + b.mask.clone().mul(next_v).mul_scalar(h.discount);
        let target = target.autodiff();
        let (q1, q2) = self
            .critic
            .forward(b.obs.clone().autodiff(), b.action.clone().autodiff());
        let q_mean = q1.clone().mean();
        let critic_loss =
            ((q1 - target.clone()).powi_scalar(2) + (q2 - target).powi_scalar(2)).mean();
        let grads = GradientsParams::from_grads(critic_loss.backward(), &self.critic);
        self.critic = self
            .opt_critic
            .step(h.learning_rate, self.critic.clone(), grads);
        self.target = soft_update(self.target.clone(), &self.critic, h.tau);

        vec![
            (
                "critic_loss",
                scalar(critic_loss.detach().without_autodiff()),
            ),
            ("value_loss", scalar(value_loss.detach().without_autodiff())),
            ("actor_loss", scalar(actor_loss.detach().without_autodiff())),
            ("q_mean", scalar(q_mean.detach().without_autodiff())),
            ("adv_weight_mean", scalar(w.mean())),
        ]
    }

    fn td_error(&self, b: &Batch) -> Option<f64> {
        let critic = self.critic.valid();
        let value = self.value.valid();
        let next_v = value.forward(b.next.clone());
        let target = b.reward.clone() + b.mask.clone().mul(next_v).mul_scalar(self.hyper.discount);
        let (q1, q2) = critic.forward(b.obs.clone(), b.action.clone());
        let q = q1.min_pair(q2);
        Some(scalar((q - target).powi_scalar(2).mean()))
    }

    fn actor(&self) -> &Actor {
        &self.actor
    }

    fn save(&self, dir: &Path) -> Result<(), String> {
        save_module(&self.critic, &dir.join("critic.bpk"))?;
        save_module(&self.target, &dir.join("target.bpk"))?;
        save_module(&self.value, &dir.join("value.bpk"))?;
        save_module(&self.actor, &dir.join("actor.bpk"))?;
        save_optimizer(&self.opt_critic, &dir.join("critic.adam.bpk"))?;
        save_optimizer(&self.opt_value, &dir.join("value.adam.bpk"))?;
        save_optimizer(&self.opt_actor, &dir.join("actor.adam.bpk"))
    }

    fn load(&mut self, dir: &Path) -> Result<(), String> {
        self.critic = load_module(self.critic.clone(), &dir.join("critic.bpk"))?;
        self.target = load_module(self.target.clone(), &dir.join("target.bpk"))?;
        self.value = load_module(self.value.clone(), &dir.join("value.bpk"))?;
        self.actor = load_module(self.actor.clone(), &dir.join("actor.bpk"))?;
        self.opt_critic = load_optimizer(adam(), &dir.join("critic.adam.bpk"))?;
        self.opt_value = load_optimizer(adam(), &dir.join("value.adam.bpk"))?;
        self.opt_actor = load_optimizer(adam(), &dir.join("actor.adam.bpk"))?;
        Ok(())
    }
}

/// Behaviour cloning: maximum likelihood of the logged actions.
pub struct Bc {
    actor: Actor,
    opt: ModuleOptimizer,
    hyper: Hyper,
}

impl Bc {
    /// A fresh actor for states of `dim` floats.
    pub fn new(dim: usize, hyper: Hyper, device: &Device) -> Self {
        Self {
            actor: Actor::new(dim, &device.clone().autodiff()),
            opt: adam(),
            hyper,
        }
    }
}

impl Algorithm for Bc {
    fn update(&mut self, b: &Batch, _step: u64) -> Losses {
        let logp = self
            .actor
            .log_prob(b.obs.clone().autodiff(), b.action.clone().autodiff());
        let loss = -logp.mean();
        let grads = GradientsParams::from_grads(loss.backward(), &self.actor);
        self.actor = self
            .opt
            .step(self.hyper.learning_rate, self.actor.clone(), grads);
        vec![("actor_loss", scalar(loss.detach().without_autodiff()))]
    }

    fn td_error(&self, _b: &Batch) -> Option<f64> {
        None
    }

    fn actor(&self) -> &Actor {
        &self.actor
    }

    fn save(&self, dir: &Path) -> Result<(), String> {
        save_module(&self.actor, &dir.join("actor.bpk"))?;
        save_optimizer(&self.opt, &dir.join("actor.adam.bpk"))
    }

    fn load(&mut self, dir: &Path) -> Result<(), String> {
        self.actor = load_module(self.actor.clone(), &dir.join("actor.bpk"))?;
        self.opt = load_optimizer(adam(), &dir.join("actor.adam.bpk"))?;
        Ok(())
    }
}
