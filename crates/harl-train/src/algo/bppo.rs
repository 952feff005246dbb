//! BPPO, behavior proximal policy optimisation (Zhuang et al., 2023): offline policy
//! improvement as PPO's clipped objective around the behaviour policy, in two phases
//! over one run of `steps`:
//!
//! 1. the first `1 - improve_share` of the steps train three networks side by side (they
//!    do not depend on each other): a value V(s) regressed on the discounted returns of
//!    the logged episodes, a SARSA-style Q(s, a) backed up on the *logged* next action
//!    (r + discount * Q_target(s', a')), and the behaviour policy pi_b cloned from the
//!    logged actions;
//! 2. the rest improves pi, starting from pi_b: actions drawn from the old policy at the
//!    batch's states, advantages Q - V normalised over the batch and weighted
//!    asymmetrically (omega for positive ones, 1 - omega for negative ones), the clipped
//!    ratio objective with a clip that decays for the first `decay_steps`. After each
//!    `accept_every` steps (1) a decision: does the improved policy replace the old one?
//!    By default an off-policy estimate decides, the mean of Q(s, pi(s)) over the batch's
//!    states, new against old, and only inside a trust region around pi_b (below); with
//!    `--accept-by-sim N` the collision test does (mean success over the six settings,
//!    N episodes each, every 100 steps by default). A policy that is not better is
//!    rejected and pi goes back to the old one. The ratio is taken against the old
//!    policy throughout.
//!
//! The trust region (beyond the reference, whose acceptance runs the environment): the
//! SARSA Q values the behaviour's actions, so its estimate of a policy means something
//! only near pi_b. Each accepted step moves the old policy, and the clip bounds one step,
//! not their sum: at full size (3,000 improvement steps) the policy walked off the data
//! to braking everywhere, where Q extrapolated highest, and every step of the walk was
//! accepted. So the estimate may only accept a candidate whose mean actions stay within
//! `trust` of pi_b's standard deviation of it (root mean square over the batch's states
//! of (mean - mean_b) / std_b); `trust = 0` lifts the limit.
//!
//! Defaults follow the authors' reference implementation (its Gym settings): learning
//! rate 1e-4 everywhere, clip 0.25 decaying by 0.96 a step for the first 200 steps of
//! the improvement, omega 0.9, the Q target soft-updated (tau 0.005) every second step,
//! discount 0.99, no entropy term. The reference's step budgets (2e6 for V and Q, 5e5 for
//! BC, 1e3 for the improvement) are absolute; here they are shares of `--steps`. No ReLU
//! on any value output (rewards can be negative). The value, Q and policy are 2x256
//! MLPs as for the other learners (the reference: 3x512 and 2x1024).

use std::path::Path;

use burn::module::Module;
use burn::optim::{GradientsParams, ModuleOptimizer};
use burn::tensor::{Device, Tensor};
use harl::sim::rng::Rng;

use super::{
    Algorithm, Batch, Hyper, Losses, adam, load_module, load_optimizer, load_rng, normals,
    save_module, save_optimizer, save_rng,
};
use crate::nets::{Actor, Mlp, scalar, soft_update};

/// BPPO's hyper-parameters.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BppoHyper {
    /// Learning rate of V, Q, the cloning and the improvement.
    pub learning_rate: f64,
    /// Share of the run's steps spent improving (the rest trains V, Q and pi_b).
    pub improve_share: f64,
    /// The ratio's clip at the start of the improvement.
    pub clip: f64,
    /// The clip is multiplied by this each improvement step...
    pub decay: f64,
    /// ...for this many steps, then stays.
    pub decay_steps: u64,
    /// Weight of positive advantages (1 - omega for negative ones).
    pub omega: f64,
    /// The Q target is updated every this many steps.
    pub target_every: u64,
    /// Improvement steps between two acceptance decisions.
    pub accept_every: u64,
    /// Episodes a setting of the collision test that decides (0: the off-policy
    /// estimate decides).
    pub accept_by_sim: u64,
    /// The off-policy estimate accepts only candidates whose mean actions stay within
    /// this many of pi_b's standard deviations of pi_b's (root mean square over the
    /// batch); 0: no limit.
    pub trust: f64,
}

impl Default for BppoHyper {
    fn default() -> Self {
        Self {
            learning_rate: 1e-4,
            improve_share: 0.1,
            clip: 0.25,
            decay: 0.96,
            decay_steps: 200,
            omega: 0.9,
            target_every: 2,
            accept_every: 1,
            accept_by_sim: 0,
            trust: 1.0,
        }
    }
}

/// BPPO.
pub struct Bppo {
    value: Mlp,
    q: Mlp,
    q_target: Mlp,
    /// pi_b during the first phase, then the improved policy.
    actor: Actor,
    /// The last accepted policy.
    old: Actor,
    /// pi_b as cloned (the improvement's start), the centre of the trust region.
    clone: Actor,
    opt_value: ModuleOptimizer,
    opt_q: ModuleOptimizer,
    opt_bc: ModuleOptimizer,
    opt_improve: ModuleOptimizer,
    hyper: Hyper,
    rng: Rng,
    accepted: u64,
    judge: Option<super::Judge>,
    /// The judge's score of the old policy, once asked.
    old_score: Option<f64>,
}

impl Bppo {
    /// Fresh networks for states of `dim` floats; `seed` seeds the action draws.
    pub fn new(dim: usize, hyper: Hyper, seed: u64, device: &Device) -> Self {
        let ad = device.clone().autodiff();
        let q = Mlp::new(dim + 1, 1, &ad);
        let actor = Actor::new(dim, &ad);
        Self {
            value: Mlp::new(dim, 1, &ad),
            q_target: q.valid(),
            q,
            old: actor.clone(),
            clone: actor.clone(),
            actor,
            opt_value: adam(),
            opt_q: adam(),
            opt_bc: adam(),
            opt_improve: adam(),
            hyper,
            rng: Rng::stream(seed, 13),
            accepted: 0,
            judge: None,
            old_score: None,
        }
    }

    /// The first improvement step.
    pub fn improve_from(&self) -> u64 {
        let share = self.hyper.bppo.improve_share.clamp(0.0, 1.0);
        ((self.hyper.steps as f64) * (1.0 - share)).round() as u64
    }

    /// The SARSA backup: r + discount * mask * Q_target(s', logged a'), [B, 1].
    fn sarsa_target(&self, b: &Batch) -> Tensor<2> {
        let next_q = self
            .q_target
            .valid()
            .forward_actions(b.next.clone(), b.next_action.clone());
        b.reward.clone() + b.mask.clone().mul(next_q).mul_scalar(self.hyper.discount)
    }

    /// Q(s, a) of the frozen critic, [B, 1].
    fn q_of(&self, obs: Tensor<2>, action: Tensor<2>) -> Tensor<2> {
        self.q.valid().forward_actions(obs, action)
    }

    /// The off-policy estimate of a policy on `obs`: the mean of Q(s, pi(s)).
    pub fn estimate(&self, actor: &Actor, obs: Tensor<2>) -> f64 {
        let a = actor.valid().mean(obs.clone());
        scalar(self.q_of(obs, a).mean())
    }

    /// How far `actor`'s mean actions on `obs` are from pi_b's, in pi_b's standard
    /// deviations (root mean square over the states).
    pub fn shift(&self, actor: &Actor, obs: Tensor<2>) -> f64 {
        let clone = self.clone.valid();
        let std = clone.std();
        let d = actor.valid().mean(obs.clone()) - clone.mean(obs);
        (scalar(d.powi_scalar(2).mean()).sqrt()) / std
    }

    /// Keeps `candidate` as the policy when its estimate on `obs` beats the old policy's
    /// and it stays within the trust region, else goes back to the old one; whether it
    /// was kept.
    pub fn accept(&mut self, candidate: Actor, obs: Tensor<2>) -> bool {
        let trust = self.hyper.bppo.trust;
        let inside = trust <= 0.0 || self.shift(&candidate, obs.clone()) <= trust;
        let better =
            inside && self.estimate(&candidate, obs.clone()) > self.estimate(&self.old, obs);
        if better {
            self.old = candidate.clone();
            self.actor = candidate;
            self.accepted += 1;
        } else {
            self.actor = self.old.clone();
        }
        better
    }

    /// By the judge (the collision test): keeps the current policy when it scores above
    /// the old one, else goes back to the old one; whether it was kept.
    fn accept_by_judge(&mut self) -> Option<bool> {
        let judge = self.judge.as_mut()?;
        let old = match self.old_score {
            Some(s) => s,
            None => judge(&self.old),
        };
        let new = judge(&self.actor);
        let better = new > old;
        if better {
            self.old = self.actor.clone();
            self.old_score = Some(new);
            self.accepted += 1;
        } else {
            self.actor = self.old.clone();
            self.old_score = Some(old);
        }
        Some(better)
    }

    /// Improvement steps accepted so far.
    pub fn accepted(&self) -> u64 {
        self.accepted
    }

    fn learn(&mut self, b: &Batch, step: u64) -> (f64, f64, f64) {
        let lr = self.hyper.bppo.learning_rate;
        // V on the returns.
        let v = self.value.forward(b.obs.clone().autodiff());
        let value_loss = (v - b.ret.clone().autodiff()).powi_scalar(2).mean();
        let grads = GradientsParams::from_grads(value_loss.backward(), &self.value);
        self.value = self.opt_value.step(lr, self.value.clone(), grads);
        // Q on the logged next action.
        let target = self.sarsa_target(b);
        let q = self
            .q
            .forward_actions(b.obs.clone().autodiff(), b.action.clone().autodiff());
        let q_loss = (q - target.autodiff()).powi_scalar(2).mean();
        let grads = GradientsParams::from_grads(q_loss.backward(), &self.q);
        self.q = self.opt_q.step(lr, self.q.clone(), grads);
        if (step + 1).is_multiple_of(self.hyper.bppo.target_every.max(1)) {
            self.q_target = soft_update(self.q_target.clone(), &self.q, self.hyper.tau);
        }
        // pi_b by cloning.
        let logp = self
            .actor
            .log_prob(b.obs.clone().autodiff(), b.action.clone().autodiff());
        let bc_loss = -logp.mean();
        let grads = GradientsParams::from_grads(bc_loss.backward(), &self.actor);
        self.actor = self.opt_bc.step(lr, self.actor.clone(), grads);
        (
            scalar(value_loss.detach().without_autodiff()),
            scalar(q_loss.detach().without_autodiff()),
            scalar(bc_loss.detach().without_autodiff()),
        )
    }

    /// One improvement step: its loss, whether the decision (if one was taken) kept the
    /// policy, the clip, and the policy's shift from pi_b after the step.
    fn improve(&mut self, b: &Batch, k: u64, last: bool) -> (f64, f64, f64, f64) {
        let h = &self.hyper.bppo;
        if k == 0 {
            self.old = self.actor.clone();
            self.clone = self.actor.clone();
            self.old_score = None;
        }
        let clip = h.clip * h.decay.powi(k.min(h.decay_steps) as i32);
        let rows = b.obs.dims()[0];
        let device = b.obs.device();
        // Actions from the old policy (its Gaussian around its mean), in the action range.
        let old = self.old.valid();
        let eps = normals(&mut self.rng, rows, &device);
        let a = old.sample_gaussian(b.obs.clone(), eps);
        let old_logp = old.log_prob(b.obs.clone(), a.clone());
        let adv = self.q_of(b.obs.clone(), a.clone()) - self.value.valid().forward(b.obs.clone());
        let (mean, std) = (adv.clone().mean_dim(0), adv.clone().var(0).sqrt());
        let adv = (adv - mean) / std.add_scalar(1e-10);
        let weight = adv
            .clone()
            .greater_elem(0.0)
            .float()
            .mul_scalar(2.0 * h.omega - 1.0)
            .add_scalar(1.0 - h.omega);
        let adv = (adv * weight).autodiff();
        let logp = self.actor.log_prob(b.obs.clone().autodiff(), a.autodiff());
        let ratio = (logp - old_logp.autodiff()).exp();
        let clipped = ratio.clone().clamp(1.0 - clip, 1.0 + clip) * adv.clone();
        let loss = -(ratio * adv).min_pair(clipped).mean();
        let grads = GradientsParams::from_grads(loss.backward(), &self.actor);
        let decide = (k + 1).is_multiple_of(h.accept_every.max(1)) || last;
        self.actor = self
            .opt_improve
            .step(h.learning_rate, self.actor.clone(), grads);
        let kept = if !decide {
            None
        } else if let Some(kept) = self.accept_by_judge() {
            Some(kept)
        } else {
            Some(self.accept(self.actor.clone(), b.obs.clone()))
        };
        (
            scalar(loss.detach().without_autodiff()),
            kept.map_or(f64::NAN, |k| if k { 1.0 } else { 0.0 }),
            clip,
            self.shift(&self.actor, b.obs.clone()),
        )
    }
}

impl Algorithm for Bppo {
    fn update(&mut self, b: &Batch, step: u64) -> Losses {
        let start = self.improve_from();
        let (mut value, mut q, mut bc) = (f64::NAN, f64::NAN, f64::NAN);
        let (mut improve, mut accepted, mut clip, mut shift) =
            (f64::NAN, f64::NAN, f64::NAN, f64::NAN);
        if step < start {
            (value, q, bc) = self.learn(b, step);
        } else {
            let last = step + 1 >= self.hyper.steps;
            (improve, accepted, clip, shift) = self.improve(b, step - start, last);
        }
        // The same names every step (the run averages them over its log interval);
        // a phase's figures are NaN in the other (written as null).
        vec![
            ("value_loss", value),
            ("q_loss", q),
            ("bc_loss", bc),
            ("improve_loss", improve),
            ("accepted", accepted),
            ("clip", clip),
            ("shift", shift),
        ]
    }

    fn td_error(&self, b: &Batch) -> Option<f64> {
        let target = self.sarsa_target(b);
        let q = self.q_of(b.obs.clone(), b.action.clone());
        Some(scalar((q - target).powi_scalar(2).mean()))
    }

    fn actor(&self) -> &Actor {
        &self.actor
    }

    fn save(&self, dir: &Path) -> Result<(), String> {
        save_module(&self.value, &dir.join("value.bpk"))?;
        save_module(&self.q, &dir.join("q.bpk"))?;
        save_module(&self.q_target, &dir.join("q_target.bpk"))?;
        save_module(&self.actor, &dir.join("actor.bpk"))?;
        save_module(&self.old, &dir.join("old_actor.bpk"))?;
        save_module(&self.clone, &dir.join("clone_actor.bpk"))?;
        save_optimizer(&self.opt_value, &dir.join("value.adam.bpk"))?;
        save_optimizer(&self.opt_q, &dir.join("q.adam.bpk"))?;
        save_optimizer(&self.opt_bc, &dir.join("bc.adam.bpk"))?;
        save_optimizer(&self.opt_improve, &dir.join("improve.adam.bpk"))?;
        save_rng(&self.rng, &dir.join("noise.rng"))?;
        let score = self
            .old_score
            .map_or_else(|| "none".to_string(), |s| s.to_bits().to_string());
        std::fs::write(
            dir.join("accepted.txt"),
            format!("{} {score}", self.accepted),
        )
        .map_err(|e| format!("{}: {e}", dir.display()))
    }

    fn set_judge(&mut self, judge: super::Judge) {
        self.judge = Some(judge);
    }

    fn load(&mut self, dir: &Path) -> Result<(), String> {
        self.value = load_module(self.value.clone(), &dir.join("value.bpk"))?;
        self.q = load_module(self.q.clone(), &dir.join("q.bpk"))?;
        self.q_target = load_module(self.q_target.clone(), &dir.join("q_target.bpk"))?;
        self.actor = load_module(self.actor.clone(), &dir.join("actor.bpk"))?;
        self.old = load_module(self.old.clone(), &dir.join("old_actor.bpk"))?;
        self.clone = load_module(self.clone.clone(), &dir.join("clone_actor.bpk"))?;
        self.opt_value = load_optimizer(adam(), &dir.join("value.adam.bpk"))?;
        self.opt_q = load_optimizer(adam(), &dir.join("q.adam.bpk"))?;
        self.opt_bc = load_optimizer(adam(), &dir.join("bc.adam.bpk"))?;
        self.opt_improve = load_optimizer(adam(), &dir.join("improve.adam.bpk"))?;
        self.rng = load_rng(&dir.join("noise.rng"))?;
        let p = dir.join("accepted.txt");
        let text = std::fs::read_to_string(&p).map_err(|e| format!("{}: {e}", p.display()))?;
        let bad = || {
            format!(
                "{}: expected the accepted count and the old policy's score",
                p.display()
            )
        };
        let mut words = text.split_whitespace();
        self.accepted = words.next().and_then(|w| w.parse().ok()).ok_or_else(bad)?;
        self.old_score = match words.next().ok_or_else(bad)? {
            "none" => None,
            bits => Some(f64::from_bits(bits.parse().map_err(|_| bad())?)),
        };
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nets::matrix;

    /// States of 4 floats, actions in [-1, 1], reward -(action^2): the best action is 0.
    fn batch(rng: &mut Rng, rows: usize, device: &Device) -> Batch {
        let obs = normals(rng, rows * 4, device).reshape([rows, 4]);
        let a: Vec<f32> = (0..rows).map(|_| rng.range(-1.0, 1.0) as f32).collect();
        let r: Vec<f32> = a.iter().map(|x| -x * x).collect();
        Batch {
            next: obs.clone(),
            obs,
            action: matrix(a, 1, device),
            reward: matrix(r.clone(), 1, device),
            mask: matrix(vec![0.0; rows], 1, device),
            next_action: matrix(vec![0.0; rows], 1, device),
            ret: matrix(r, 1, device),
        }
    }

    /// An actor cloned onto the constant action `to`.
    fn actor_at(to: f32, b: &Batch, device: &Device) -> Actor {
        let mut actor = Actor::new(4, &device.clone().autodiff());
        let mut opt = adam();
        let rows = b.obs.dims()[0];
        for _ in 0..150 {
            let logp = actor.log_prob(
                b.obs.clone().autodiff(),
                matrix(vec![to; rows], 1, device).autodiff(),
            );
            let grads = GradientsParams::from_grads((-logp.mean()).backward(), &actor);
            actor = opt.step(1e-3, actor.clone(), grads);
        }
        actor
    }

    #[test]
    fn the_acceptance_step_keeps_a_better_policy_and_rejects_a_worse_one() {
        let device = Device::flex();
        let mut rng = Rng::stream(5, 1);
        let hyper = Hyper {
            steps: 1000,
            ..Hyper::default()
        };
        let mut algo = Bppo::new(4, hyper, 5, &device);
        for step in 0..300 {
            let b = batch(&mut rng, 128, &device);
            algo.learn(&b, step);
        }
        let b = batch(&mut rng, 256, &device);
        let (good, bad) = (actor_at(0.0, &b, &device), actor_at(0.9, &b, &device));
        let mean_action = |a: &Actor| scalar(a.valid().mean(b.obs.clone()).mean());
        assert!(mean_action(&good).abs() < 0.1 && mean_action(&bad) > 0.8);
        assert!(
            algo.estimate(&good, b.obs.clone()) > algo.estimate(&bad, b.obs.clone()) + 0.3,
            "the learnt Q prefers action 0"
        );
        algo.old = good.clone();
        assert!(
            !algo.accept(bad.clone(), b.obs.clone()),
            "a worse policy is rejected"
        );
        assert!(
            mean_action(algo.actor()).abs() < 0.1,
            "and the old one is back"
        );
        algo.old = bad.clone();
        algo.clone = bad.clone();
        assert!(
            algo.shift(&good, b.obs.clone()) > 0.5,
            "0.9 away from the clone's actions"
        );
        algo.hyper.bppo.trust = 0.5;
        assert!(
            !algo.accept(good.clone(), b.obs.clone()),
            "a better one outside the trust region is rejected"
        );
        assert!(mean_action(algo.actor()) > 0.8, "and the old one is back");
        assert_eq!(algo.accepted(), 0);
        algo.hyper.bppo.trust = 0.0;
        assert!(algo.accept(good, b.obs.clone()), "a better one is kept");
        assert_eq!(algo.accepted(), 1);
        assert!(mean_action(&algo.old).abs() < 0.1);
        assert!(
            algo.shift(&bad, b.obs.clone()) < 1e-6,
            "the clone is its own centre"
        );
    }
}
