//! Off-policy evaluation (`harl-train ope`): fitted Q evaluation (Le et al., 2019) of a
//! trained policy on labelled logs, without a simulator.
//!
//! A Q network learns the policy's action values from the logs' transitions:
//! Q(s, a) -> r + discount * mask * Q_target(s', pi(s')), pi the policy's action (its
//! mode) on the policy's own inputs (features, history, normalisation). The estimate is
//! the mean over the logs' episodes of Q(s_0, pi(s_0)) at each episode's first frame, in
//! the labels' own reward units (no scaling); its interval is a bootstrap over episodes.
//! Defaults are d3rlpy's `FQEConfig`: Adam 1e-4, batch 100, discount 0.99, the target
//! copied every 100 steps; the network is the trainers' 2x256 MLP.
//!
//! Give logs the policy did not train on for an estimate that is not fitted to its own
//! training episodes.

use burn::module::Module;
use burn::optim::{GradientsParams, ModuleOptimizer};
use burn::tensor::Device;
use harl::sim::rng::Rng;

use crate::algo::Batch;
use crate::cache::FeatureSet;
use crate::eval::Policy;
use crate::fit::{FitError, Sampler};
use crate::nets::{Mlp, values};

/// What `harl-train ope` was asked.
#[derive(Debug, Clone)]
pub struct OpeOptions {
    /// Gradient steps of the Q network.
    pub steps: u64,
    /// Transitions per step.
    pub batch_size: usize,
    /// Adam's rate.
    pub learning_rate: f64,
    /// Steps between copies of the Q network into its target.
    pub target_every: u64,
    /// Bootstrap resamples of the episodes.
    pub resamples: usize,
    /// Seed of the network, the sampler and the bootstrap.
    pub seed: u64,
}

impl Default for OpeOptions {
    fn default() -> Self {
        Self {
            steps: 20_000,
            batch_size: 100,
            learning_rate: 1e-4,
            target_every: 100,
            resamples: 1000,
            seed: 0,
        }
    }
}

/// The estimate (`--json`).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Estimate {
    /// Mean discounted return from the episodes' first frames.
    pub estimate: f64,
    /// The bootstrap's 2.5th percentile.
    pub low: f64,
    /// Its 97.5th percentile.
    pub high: f64,
    /// Episodes evaluated.
    pub episodes: u64,
    /// Transitions learned from.
    pub transitions: u64,
    /// Mean discounted return the logs' own drivers got from the same first frames.
    pub behaviour_return: f64,
}

/// Fits Q for `policy` on `set` and estimates its return; `progress(step)` hears of each
/// step.
pub fn fqe(
    policy: &Policy,
    set: &FeatureSet,
    options: &OpeOptions,
    progress: &mut dyn FnMut(u64),
) -> Result<Estimate, FitError> {
    if set.transitions.is_empty() {
        return Err(FitError::Input(
            "expected labelled transitions, found none".into(),
        ));
    }
    let config = &policy.config;
    let columns = policy.columns();
    if columns.row() != set.feature_dim {
        return Err(FitError::Usage(format!(
            "expected feature rows of {} floats for the policy, the logs' cache rows have {}",
            columns.row(),
            set.feature_dim
        )));
    }
    let discount = config.hyper.discount;
    let device = Device::flex();
    device.seed(options.seed);
    let ad = device.clone().autodiff();
    let dim = config.feature_dim;
    let zeroed = vec![false; set.episodes as usize];
    let sampler = Sampler {
        set,
        norm: &config.normalisation,
        zeroed: &zeroed,
        reward_scale: 1.0,
        history: config.history,
        columns,
        extras: None,
    };
    let mut q = Mlp::new(dim + 1, 1, &ad);
    let mut target = q.valid();
    let mut opt: ModuleOptimizer = burn::optim::AdamConfig::new().with_epsilon(1e-8).init();
    let mut rng = Rng::stream(options.seed, 21);
    let n = set.transitions.len();
    let mut idx = vec![0usize; options.batch_size.max(1)];
    for step in 0..options.steps {
        for i in &mut idx {
            *i = rng.below(n);
        }
        let b = sampler.batch(&idx, &device)?;
        let y = backup(policy, &target, &b, discount).autodiff();
        let x = burn::tensor::Tensor::cat(vec![b.obs.clone(), b.action.clone()], 1);
        let loss = (q.forward(x.autodiff()) - y).powi_scalar(2).mean();
        let grads = GradientsParams::from_grads(loss.backward(), &q);
        q = opt.step(options.learning_rate, q, grads);
        if (step + 1).is_multiple_of(options.target_every.max(1)) {
            target = q.valid();
        }
        progress(step + 1);
    }
    let q = q.valid();

    // The first transition of each episode, and the episode's discounted return.
    let mut first: Vec<Option<usize>> = vec![None; set.episodes as usize];
    let mut returns = vec![0f64; set.episodes as usize];
    let mut power = vec![1f64; set.episodes as usize];
    for (i, t) in set.transitions.iter().enumerate() {
        let e = t.episode as usize;
        first[e].get_or_insert(i);
        returns[e] += power[e] * f64::from(t.reward);
        power[e] *= discount;
    }
    let starts: Vec<usize> = first.iter().flatten().copied().collect();
    let behaviour: Vec<f64> = first
        .iter()
        .zip(&returns)
        .filter(|(f, _)| f.is_some())
        .map(|(_, r)| *r)
        .collect();
    let b = sampler.batch(&starts, &device)?;
    let action = policy.mode(b.obs.clone());
    let x = burn::tensor::Tensor::cat(vec![b.obs, action], 1);
    let per_episode: Vec<f64> = values(q.forward(x)).into_iter().map(f64::from).collect();
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
    let mut means: Vec<f64> = (0..options.resamples.max(1))
        .map(|_| {
            let k = per_episode.len();
            (0..k).map(|_| per_episode[rng.below(k)]).sum::<f64>() / k.max(1) as f64
        })
        .collect();
    means.sort_by(f64::total_cmp);
    let pct =
        |p: f64| means[((p * (means.len() - 1) as f64).round() as usize).min(means.len() - 1)];
    Ok(Estimate {
        estimate: mean(&per_episode),
        low: pct(0.025),
        high: pct(0.975),
        episodes: per_episode.len() as u64,
        transitions: n as u64,
        behaviour_return: mean(&behaviour),
    })
}

/// r + discount * mask * Q_target(s', pi(s')).
fn backup(policy: &Policy, target: &Mlp, b: &Batch, discount: f64) -> burn::tensor::Tensor<2> {
    let next_action = policy.mode(b.next.clone());
    let x = burn::tensor::Tensor::cat(vec![b.next.clone(), next_action], 1);
    b.reward.clone() + b.mask.clone().mul(target.forward(x)).mul_scalar(discount)
}
