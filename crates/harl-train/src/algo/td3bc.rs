//! TD3+BC (Fujimoto and Gu, 2021): TD3's twin critic with target policy smoothing and
//! delayed actor updates, the actor's loss a Q term normalised by the batch's mean |Q|
//! plus the squared distance to the logged action.
//!
//! Defaults are the authors' reference implementation's (the same as d3rlpy's
//! `TD3PlusBCConfig`): alpha 2.5, target noise 0.2 clipped at 0.5, the actor and both
//! targets updated every second step, Adam 3e-4 for actor and critic, discount 0.99,
//! tau 0.005, 2x256 MLPs. The policy is deterministic: the actor's mean, the same
//! [`Actor`] every algorithm ends in (its spread is not trained).

use std::path::Path;

use burn::module::Module;
use burn::optim::{GradientsParams, ModuleOptimizer};
use burn::tensor::{Device, Tensor};
use harl::sim::rng::Rng;

use super::{
    Algorithm, Batch, Hyper, Losses, adam, load_module, load_optimizer, load_rng, normals,
    save_module, save_optimizer, save_rng,
};
use crate::nets::{Actor, Critic, scalar, soft_update};

/// TD3+BC's hyper-parameters.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Td3BcHyper {
    /// Weight of the Q term against the BC term (before normalisation by mean |Q|).
    pub alpha: f64,
    /// Standard deviation of the target policy's smoothing noise.
    pub noise: f64,
    /// The smoothing noise is clipped at +- this.
    pub noise_clip: f64,
    /// The actor and the targets are updated every this many steps.
    pub actor_every: u64,
}

impl Default for Td3BcHyper {
    fn default() -> Self {
        Self {
            alpha: 2.5,
            noise: 0.2,
            noise_clip: 0.5,
            actor_every: 2,
        }
    }
}

/// TD3+BC.
pub struct Td3Bc {
    critic: Critic,
    target: Critic,
    actor: Actor,
    target_actor: Actor,
    opt_critic: ModuleOptimizer,
    opt_actor: ModuleOptimizer,
    hyper: Hyper,
    rng: Rng,
    last_actor_loss: f64,
}

impl Td3Bc {
    /// Fresh networks for states of `dim` floats; `seed` seeds the smoothing noise.
    pub fn new(dim: usize, hyper: Hyper, seed: u64, device: &Device) -> Self {
        let ad = device.clone().autodiff();
        let critic = Critic::new(dim, &ad);
        let actor = Actor::new(dim, &ad);
        Self {
            target: critic.valid(),
            critic,
            target_actor: actor.valid(),
            actor,
            opt_critic: adam(),
            opt_actor: adam(),
            hyper,
            rng: Rng::stream(seed, 11),
            last_actor_loss: 0.0,
        }
    }

    /// r + discount * mask * min target Q(s', target action + `noise`).
    fn backup(&self, b: &Batch, noise: Option<Tensor<2>>) -> Tensor<2> {
        let mut next_action = self.target_actor.mean(b.next.clone());
        if let Some(noise) = noise {
            next_action = (next_action + noise).clamp(-1.0, 1.0);
        }
        let (q1, q2) = self.target.forward(b.next.clone(), next_action);
        b.reward.clone()
            + b.mask
                .clone()
                .mul(q1.min_pair(q2))
                .mul_scalar(self.hyper.discount)
    }

    /// The training backup: with the target policy's smoothing noise, clipped.
    fn target_value(&mut self, b: &Batch) -> Tensor<2> {
        let t = &self.hyper.td3bc;
        let rows = b.next.dims()[0];
        let noise = normals(&mut self.rng, rows, &b.next.device())
            .mul_scalar(t.noise)
            .clamp(-t.noise_clip, t.noise_clip);
        self.backup(b, Some(noise))
    }
}

impl Algorithm for Td3Bc {
    fn update(&mut self, b: &Batch, step: u64) -> Losses {
        let target = self.target_value(b).autodiff();
        let (q1, q2) = self
            .critic
            .forward(b.obs.clone().autodiff(), b.action.clone().autodiff());
        let q_mean = scalar(q1.clone().mean().detach().without_autodiff());
        let critic_loss =
            ((q1 - target.clone()).powi_scalar(2) + (q2 - target).powi_scalar(2)).mean();
        let grads = GradientsParams::from_grads(critic_loss.backward(), &self.critic);
        let lr = self.hyper.learning_rate;
        self.critic = self.opt_critic.step(lr, self.critic.clone(), grads);

        let h = &self.hyper;
        if (step + 1).is_multiple_of(h.td3bc.actor_every.max(1)) {
            let obs = b.obs.clone().autodiff();
            let pi = self.actor.mean(obs.clone());
            let (q, _) = self.critic.forward(obs, pi.clone());
            // lambda = alpha / mean |Q|, a constant of the step.
            let scale = q.clone().abs().mean().detach().without_autodiff();
            let lambda = h.td3bc.alpha / scalar(scale).max(1e-6);
            let bc = (pi - b.action.clone().autodiff()).powi_scalar(2).mean();
            let actor_loss = bc - q.mean().mul_scalar(lambda);
            let grads = GradientsParams::from_grads(actor_loss.backward(), &self.actor);
            self.actor = self.opt_actor.step(lr, self.actor.clone(), grads);
            self.last_actor_loss = scalar(actor_loss.detach().without_autodiff());
            self.target = soft_update(self.target.clone(), &self.critic, h.tau);
            self.target_actor = soft_update(self.target_actor.clone(), &self.actor, h.tau);
        }
        vec![
            (
                "critic_loss",
                scalar(critic_loss.detach().without_autodiff()),
            ),
            ("actor_loss", self.last_actor_loss),
            ("q_mean", q_mean),
        ]
    }

    fn td_error(&self, b: &Batch) -> Option<f64> {
        // Without the smoothing noise: the error of the critic against its own backup.
        let target = self.backup(b, None);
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
        save_module(&self.target_actor, &dir.join("target_actor.bpk"))?;
        save_optimizer(&self.opt_critic, &dir.join("critic.adam.bpk"))?;
        save_optimizer(&self.opt_actor, &dir.join("actor.adam.bpk"))?;
        save_rng(&self.rng, &dir.join("noise.rng"))?;
        std::fs::write(
            dir.join("actor_loss.f64"),
            self.last_actor_loss.to_bits().to_string(),
        )
        .map_err(|e| format!("{}: {e}", dir.display()))
    }

    fn load(&mut self, dir: &Path) -> Result<(), String> {
        self.critic = load_module(self.critic.clone(), &dir.join("critic.bpk"))?;
        self.target = load_module(self.target.clone(), &dir.join("target.bpk"))?;
        self.actor = load_module(self.actor.clone(), &dir.join("actor.bpk"))?;
        self.target_actor = load_module(self.target_actor.clone(), &dir.join("target_actor.bpk"))?;
        self.opt_critic = load_optimizer(adam(), &dir.join("critic.adam.bpk"))?;
        self.opt_actor = load_optimizer(adam(), &dir.join("actor.adam.bpk"))?;
        self.rng = load_rng(&dir.join("noise.rng"))?;
        let p = dir.join("actor_loss.f64");
        let text = std::fs::read_to_string(&p).map_err(|e| format!("{}: {e}", p.display()))?;
        self.last_actor_loss = f64::from_bits(
            text.trim()
                .parse()
                .map_err(|e| format!("{}: {e}", p.display()))?,
        );
        Ok(())
    }
}
