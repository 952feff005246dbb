//! CQL (Kumar et al., 2020) on a SAC learner: twin Q trained on the deterministic
//! backup, plus the conservative term that pushes Q down on actions the data does not
//! hold and up on the logged ones.
//!
//! The conservative term, per critic: the log-sum-exp over 3N sampled actions (N from
//! the policy at s, N from the policy at s', N uniform in [-1, 1]), each Q value
//! importance-corrected by its sampling density (log pi, or log 1/2 for the uniform),
//! minus Q of the logged action; weighted and, with `lagrange`, scaled by a
//! multiplier tuned so the gap stays near a threshold. The actor maximises
//! min Q - temperature * log pi, the temperature tuned towards an entropy of -1 (minus
//! the action's dimension).
//!
//! Defaults are d3rlpy's `CQLConfig` (2.x): actor 1e-4, critic 3e-4, temperature 1e-4
//! (from 1.0), conservative weight 5.0, 10 sampled actions, no soft Q backup; the
//! multiplier fixed at 1 unless `lagrange` (then from 1.0 at 1e-4 towards a threshold
//! of 10), as in the CQL authors' runs on locomotion data, which fix it. One departure:
//! the actor's spread is a learned constant per action rather than a function of the
//! state (every harl-train algorithm ends in the same [`Actor`]).

use std::path::Path;

use burn::module::{Module, Param};
use burn::optim::{GradientsParams, ModuleOptimizer};
use burn::tensor::{Device, Tensor};
use harl::sim::rng::Rng;

use super::{
    Algorithm, Batch, Hyper, Losses, adam, load_module, load_optimizer, load_rng, normals,
    save_module, save_optimizer, save_rng, uniforms,
};
use crate::nets::{Actor, Critic, scalar, soft_update};

/// CQL's hyper-parameters (the critic's rate is [`Hyper::learning_rate`]).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CqlHyper {
    /// Adam's rate for the actor.
    pub actor_learning_rate: f64,
    /// Adam's rate for the temperature.
    pub temperature_learning_rate: f64,
    /// The temperature's start.
    pub initial_temperature: f64,
    /// Weight of the conservative term.
    pub conservative_weight: f64,
    /// Actions sampled per state for each of the three sets.
    pub samples: usize,
    /// Tune the conservative term's multiplier (Lagrange) instead of fixing it at 1.
    pub lagrange: bool,
    /// Adam's rate for the multiplier.
    pub alpha_learning_rate: f64,
    /// The multiplier's start.
    pub initial_alpha: f64,
    /// The gap (log-sum-exp minus data Q) the multiplier aims at.
    pub alpha_threshold: f64,
}

impl Default for CqlHyper {
    fn default() -> Self {
        Self {
            actor_learning_rate: 1e-4,
            temperature_learning_rate: 1e-4,
            initial_temperature: 1.0,
            conservative_weight: 5.0,
            samples: 10,
            lagrange: false,
            alpha_learning_rate: 1e-4,
            initial_alpha: 1.0,
            alpha_threshold: 10.0,
        }
    }
}

/// A learned scalar kept as its logarithm (the temperature, the multiplier).
#[derive(Module, Debug)]
pub struct LogScalar {
    log: Param<Tensor<1>>,
}

impl LogScalar {
    fn new(value: f64, device: &Device) -> Self {
        Self {
            log: Param::from_tensor(Tensor::full([1], value.ln(), device)),
        }
    }

    /// exp(log), [1].
    fn value(&self) -> Tensor<1> {
        self.log.val().exp()
    }
}

/// Conservative Q-learning.
pub struct Cql {
    critic: Critic,
    target: Critic,
    actor: Actor,
    temperature: LogScalar,
    alpha: LogScalar,
    opt_critic: ModuleOptimizer,
    opt_actor: ModuleOptimizer,
    opt_temperature: ModuleOptimizer,
    opt_alpha: ModuleOptimizer,
    hyper: Hyper,
    rng: Rng,
}

/// Entropy the temperature aims at: minus the action's dimension.
const TARGET_ENTROPY: f64 = -1.0;

impl Cql {
    /// Fresh networks for states of `dim` floats; `seed` seeds the sampled actions.
    pub fn new(dim: usize, hyper: Hyper, seed: u64, device: &Device) -> Self {
        let ad = device.clone().autodiff();
        let critic = Critic::new(dim, &ad);
        Self {
            target: critic.valid(),
            critic,
            actor: Actor::new(dim, &ad),
            temperature: LogScalar::new(hyper.cql.initial_temperature, &ad),
            alpha: LogScalar::new(hyper.cql.initial_alpha, &ad),
            opt_critic: adam(),
            opt_actor: adam(),
            opt_temperature: adam(),
            opt_alpha: adam(),
            hyper,
            rng: Rng::stream(seed, 12),
        }
    }

    /// r + discount * mask * min target Q(s', the policy's mode at s').
    fn target_value(&self, b: &Batch) -> Tensor<2> {
        let next_action = self.actor.valid().mean(b.next.clone());
        let (q1, q2) = self.target.forward(b.next.clone(), next_action);
        b.reward.clone()
            + b.mask
                .clone()
                .mul(q1.min_pair(q2))
                .mul_scalar(self.hyper.discount)
    }
}

/// log sum exp over dim 1, [B, K] -> [B, 1].
fn logsumexp(x: Tensor<2>) -> Tensor<2> {
    let max = x.clone().max_dim(1).detach();
    (x - max.clone()).exp().sum_dim(1).log() + max
}

impl Algorithm for Cql {
    fn update(&mut self, b: &Batch, _step: u64) -> Losses {
        let (h, c) = (&self.hyper, &self.hyper.cql);
        let device = b.obs.device();
        let rows = b.obs.dims()[0];
        let n = c.samples.max(1);
        let actor = self.actor.valid();

        // Temperature, towards the target entropy under the current policy.
        let (_, logp) = actor.sample(b.obs.clone(), normals(&mut self.rng, rows, &device));
        let temperature_loss = -(self.temperature.value().unsqueeze::<2>()
            * logp.add_scalar(TARGET_ENTROPY).autodiff())
        .mean();
        let grads = GradientsParams::from_grads(temperature_loss.backward(), &self.temperature);
        self.temperature =
            self.opt_temperature
                .step(c.temperature_learning_rate, self.temperature.clone(), grads);

        // Critic: the TD error plus the conservative term, one pass over the logged
        // action and the 3N sampled ones per state, all valued at s.
        let target = self.target_value(b).autodiff();
        let (a_t, logp_t) = actor.sample(
            b.obs.clone(),
            normals(&mut self.rng, rows * n, &device).reshape([rows, n]),
        );
        let (a_tp1, logp_tp1) = actor.sample(
            b.next.clone(),
            normals(&mut self.rng, rows * n, &device).reshape([rows, n]),
        );
        let a_rand = uniforms(&mut self.rng, rows * n, -1.0, 1.0, &device).reshape([rows, n]);
        let actions = Tensor::cat(vec![b.action.clone(), a_t, a_tp1, a_rand], 1);
        let (q1_all, q2_all) = self
            .critic
            .forward_actions(b.obs.clone().autodiff(), actions.autodiff());
        // Importance correction: Q - log density of the sample.
        let density = Tensor::cat(
            vec![
                logp_t,
                logp_tp1,
                Tensor::full([rows, n], 0.5f64.ln(), &device),
            ],
            1,
        )
        .autodiff();
        let mut td = None;
        let mut gap = None;
        let mut q_mean = 0.0;
        for q_all in [q1_all, q2_all] {
            let q_data = q_all.clone().narrow(1, 0, 1);
            let q_sampled = q_all.narrow(1, 1, 3 * n);
            let g = (logsumexp(q_sampled - density.clone()) - q_data.clone()).mean();
            q_mean = scalar(q_data.clone().mean().detach().without_autodiff());
            let e = (q_data - target.clone()).powi_scalar(2).mean();
            td = Some(td.map_or(e.clone(), |t: Tensor<1>| t + e));
            gap = Some(gap.map_or(g.clone(), |t: Tensor<1>| t + g));
        }
        let (td, gap) = (td.expect("two critics"), gap.expect("two critics"));
        let conservative =
            (gap.clone().sub_scalar(2.0 * c.alpha_threshold)).mul_scalar(c.conservative_weight);
        let alpha = if c.lagrange {
            self.alpha.value().clamp(0.0, 1e6).detach()
        } else {
            Tensor::<1>::ones([1], &device).autodiff()
        };
        let critic_loss = td.clone() + alpha.clone() * conservative.clone();
        let grads = GradientsParams::from_grads(critic_loss.backward(), &self.critic);
        self.critic = self
            .opt_critic
            .step(h.learning_rate, self.critic.clone(), grads);
        if c.lagrange {
            // The multiplier grows while the gap exceeds the threshold.
            let alpha_loss =
                -(self.alpha.value().clamp(0.0, 1e6) * conservative.clone().detach()).mean();
            let grads = GradientsParams::from_grads(alpha_loss.backward(), &self.alpha);
            self.alpha = self
                .opt_alpha
                .step(c.alpha_learning_rate, self.alpha.clone(), grads);
        }

        // Actor: min Q of its reparameterised action minus the entropy bonus.
        let obs = b.obs.clone().autodiff();
        let eps = normals(&mut self.rng, rows, &device).autodiff();
        let (action, logp) = self.actor.sample(obs.clone(), eps);
        let (q1, q2) = self.critic.forward(obs, action);
        let temperature = self.temperature.value().detach().unsqueeze::<2>();
        let actor_loss = (temperature.clone() * logp - q1.min_pair(q2)).mean();
        let grads = GradientsParams::from_grads(actor_loss.backward(), &self.actor);
        self.actor = self
            .opt_actor
            .step(c.actor_learning_rate, self.actor.clone(), grads);
        self.target = soft_update(self.target.clone(), &self.critic, h.tau);

        vec![
            ("critic_loss", scalar(td.detach().without_autodiff())),
            (
                "conservative_gap",
                scalar(gap.detach().without_autodiff()) / 2.0,
            ),
            ("actor_loss", scalar(actor_loss.detach().without_autodiff())),
            (
                "temperature",
                scalar(temperature.reshape([1]).without_autodiff()),
            ),
            ("alpha", scalar(alpha.without_autodiff())),
            ("q_mean", q_mean),
        ]
    }

    fn td_error(&self, b: &Batch) -> Option<f64> {
        let target = self.target_value(b);
        let (q1, q2) = self.critic.valid().forward(b.obs.clone(), b.action.clone());
        Some(scalar((q1.min_pair(q2) - target).powi_scalar(2).mean()))
    }

    fn actor(&self) -> &Actor {
        &self.actor
    }

    fn save(&self, dir: &Path) -> Result<(), String> {
        save_module(&self.critic, &dir.join("critic.bpk"))?;
        save_module(&self.target, &dir.join("target.bpk"))?;
        save_module(&self.actor, &dir.join("actor.bpk"))?;
        save_module(&self.temperature, &dir.join("temperature.bpk"))?;
        save_module(&self.alpha, &dir.join("alpha.bpk"))?;
        save_optimizer(&self.opt_critic, &dir.join("critic.adam.bpk"))?;
        save_optimizer(&self.opt_actor, &dir.join("actor.adam.bpk"))?;
        save_optimizer(&self.opt_temperature, &dir.join("temperature.adam.bpk"))?;
        save_optimizer(&self.opt_alpha, &dir.join("alpha.adam.bpk"))?;
        save_rng(&self.rng, &dir.join("noise.rng"))
    }

    fn load(&mut self, dir: &Path) -> Result<(), String> {
        self.critic = load_module(self.critic.clone(), &dir.join("critic.bpk"))?;
        self.target = load_module(self.target.clone(), &dir.join("target.bpk"))?;
        self.actor = load_module(self.actor.clone(), &dir.join("actor.bpk"))?;
        self.temperature = load_module(self.temperature.clone(), &dir.join("temperature.bpk"))?;
        self.alpha = load_module(self.alpha.clone(), &dir.join("alpha.bpk"))?;
        self.opt_critic = load_optimizer(adam(), &dir.join("critic.adam.bpk"))?;
        self.opt_actor = load_optimizer(adam(), &dir.join("actor.adam.bpk"))?;
        self.opt_temperature = load_optimizer(adam(), &dir.join("temperature.adam.bpk"))?;
        self.opt_alpha = load_optimizer(adam(), &dir.join("alpha.adam.bpk"))?;
        self.rng = load_rng(&dir.join("noise.rng"))?;
        Ok(())
    }
}
