//! Batch norm in training, with the ReLU after it, as one autodiff operation on burn's
//! CPU backend, for the UNet's training.
//!
//! burn's training batch norm (0.22) works out the batch statistics by swapping the
//! batch and channel axes and copying the tensor into that layout, twice going forward
//! and twice going back, and spends about ten more element-wise passes over the
//! activation; the ReLU after it is two more (its output and, going back, its mask). In
//! the UNet's training step those copies alone were a tenth of the time (`perf`: burn's
//! tiled 2-D copy; README, "Training speed"). Here, over the `[N, C, H, W]` planes as
//! they lie:
//!
//! - forward: each plane's sum, then (with the channel's mean) its sum of squared
//!   deviations, both reduced over the batch in image order, so the statistics do not
//!   depend on the thread count; then `y = max(0, x * s + t)` with
//!   `s = gamma / sqrt(var + eps)` and `t = beta - mean * s`, one pass;
//! - backward: the output gradient through the ReLU's mask (the output's sign), its
//!   sum and its sum against the normalised input per plane, then
//!   `dx = gamma / std * (g - mean(g) - x_hat * mean(g * x_hat))`, one pass.
//!
//! The variance is the biased one, as burn's; the running statistics are updated with
//! the layer's momentum as burn updates them. Planes run in parallel on rayon's pool.
//! Anything else (no autodiff, a layer not in training, another backend or dtype) goes
//! to burn's own batch norm and ReLU, as does every layer when `HARL_TRAIN_NORM=burn` is
//! set (for comparing the two in one run).

use crate::conv::{burn_asked, count, floats, tensor};
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::NoCheckpointing;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::{Autodiff, Flex};
use burn::module::RunningState;
use burn::nn::BatchNorm;
use burn::tensor::activation::relu;
use burn::tensor::{DType, Tensor, TensorData};
use rayon::prelude::*;
use std::borrow::Cow;
use std::sync::OnceLock;

type Ad = Autodiff<Flex, NoCheckpointing>;

/// `sum f(a_i, b_i)` over a plane: eight f32 lanes over blocks of 1024 elements, each
/// block's lanes added into an f64 total (short f32 runs, and the compiler vectorises).
fn lane_sum(a: &[f32], b: &[f32], f: impl Fn(f32, f32) -> f32) -> f64 {
    let mut total = 0.0f64;
    for (ab, bb) in a.chunks(1024).zip(b.chunks(1024)) {
        let mut lanes = [0.0f32; 8];
        let mut it = ab.chunks_exact(8).zip(bb.chunks_exact(8));
        for (c, d) in &mut it {
            for ((l, &v), &w) in lanes.iter_mut().zip(c).zip(d) {
                *l += f(v, w);
            }
        }
        let done = ab.len() / 8 * 8;
        for (&v, &w) in ab[done..].iter().zip(&bb[done..]) {
            total += f64::from(f(v, w));
        }
        total += lanes.iter().map(|&l| f64::from(l)).sum::<f64>();
    }
    total
}

/// Per-channel totals of a per-plane quantity, summed over the batch in image order.
fn per_channel(n: usize, c: usize, planes: &[f64]) -> Vec<f64> {
    let mut out = vec![0.0f64; c];
    for image in planes.chunks_exact(c).take(n) {
        for (o, v) in out.iter_mut().zip(image) {
            *o += *v;
        }
    }
    out
}

/// The statistics of one forward pass, per channel.
#[derive(Debug, Clone)]
struct Stats {
    mean: Vec<f32>,
    /// Biased variance.
    var: Vec<f32>,
    inv_std: Vec<f32>,
}

/// `[N, C, H, W]` as planes.
#[derive(Debug, Clone, Copy)]
struct Dims {
    n: usize,
    c: usize,
    hw: usize,
}

impl Dims {
    fn of([n, c, h, w]: [usize; 4]) -> Self {
        Self { n, c, hw: h * w }
    }
}

fn stats(d: Dims, x: &[f32], eps: f64) -> Stats {
    let m = (d.n * d.hw) as f64;
    let plane_sums: Vec<f64> = x
        .par_chunks(d.hw)
        .map(|p| lane_sum(p, p, |v, _| v))
        .collect();
    let mean: Vec<f64> = per_channel(d.n, d.c, &plane_sums)
        .into_iter()
        .map(|s| s / m)
        .collect();
    let squares: Vec<f64> = x
        .par_chunks(d.hw)
        .enumerate()
        .map(|(i, p)| {
            let mu = mean[i % d.c] as f32;
            lane_sum(p, p, |v, _| (v - mu) * (v - mu))
        })
        .collect();
    let var: Vec<f64> = per_channel(d.n, d.c, &squares)
        .into_iter()
        .map(|s| s / m)
        .collect();
    Stats {
        inv_std: var
            .iter()
            .map(|&v| (1.0 / (v + eps).sqrt()) as f32)
            .collect(),
        mean: mean.iter().map(|&v| v as f32).collect(),
        var: var.iter().map(|&v| v as f32).collect(),
    }
}

fn forward_f32(
    d: Dims,
    x: &[f32],
    gamma: &[f32],
    beta: &[f32],
    st: &Stats,
    relu: bool,
) -> Vec<f32> {
    let mut y = vec![0.0f32; x.len()];
    y.par_chunks_mut(d.hw)
        .zip(x.par_chunks(d.hw))
        .enumerate()
        .for_each(|(i, (yp, xp))| {
            let ch = i % d.c;
            let s = gamma[ch] * st.inv_std[ch];
            let t = beta[ch] - st.mean[ch] * s;
            if relu {
                for (o, &v) in yp.iter_mut().zip(xp) {
                    *o = (v * s + t).max(0.0);
                }
            } else {
                for (o, &v) in yp.iter_mut().zip(xp) {
                    *o = v * s + t;
                }
            }
        });
    y
}

/// `(dx, dgamma, dbeta)` of the forward pass that gave `y` (its sign is the ReLU's mask).
fn backward_f32(
    d: Dims,
    x: &[f32],
    y: &[f32],
    dy: &[f32],
    gamma: &[f32],
    st: &Stats,
    relu: bool,
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    // The gradient at the batch norm's output: dy where the ReLU let it through.
    let g: Cow<[f32]> = if relu {
        Cow::Owned(
            dy.par_iter()
                .zip(y.par_iter())
                .map(|(&dv, &yv)| if yv > 0.0 { dv } else { 0.0 })
                .collect(),
        )
    } else {
        Cow::Borrowed(dy)
    };
    let (g_sums, gx_sums): (Vec<f64>, Vec<f64>) = g
        .par_chunks(d.hw)
        .zip(x.par_chunks(d.hw))
        .enumerate()
        .map(|(i, (gp, xp))| {
            let ch = i % d.c;
            let (mu, is) = (st.mean[ch], st.inv_std[ch]);
            let sg = lane_sum(gp, gp, |v, _| v);
            let sgx = lane_sum(gp, xp, |g, x| g * (x - mu));
            (sg, f64::from(is) * sgx)
        })
        .unzip();
    let dbeta = per_channel(d.n, d.c, &g_sums);
    let dgamma = per_channel(d.n, d.c, &gx_sums);
    let m = (d.n * d.hw) as f64;
    let mut dx = vec![0.0f32; x.len()];
    dx.par_chunks_mut(d.hw)
        .zip(g.par_chunks(d.hw).zip(x.par_chunks(d.hw)))
        .enumerate()
        .for_each(|(i, (dxp, (gp, xp)))| {
            let ch = i % d.c;
            let (mu, is) = (st.mean[ch], st.inv_std[ch]);
            let scale = gamma[ch] * is;
            let mean_g = (dbeta[ch] / m) as f32;
            let mean_gx = (dgamma[ch] / m) as f32;
            for ((o, &gv), &xv) in dxp.iter_mut().zip(gp).zip(xp) {
                let xhat = (xv - mu) * is;
                *o = scale * (gv - mean_g - xhat * mean_gx);
            }
        });
    (
        dx,
        dgamma.iter().map(|&v| v as f32).collect(),
        dbeta.iter().map(|&v| v as f32).collect(),
    )
}

#[derive(Debug, Clone)]
struct State {
    x: FlexTensor,
    y: FlexTensor,
    gamma: Vec<f32>,
    stats: Stats,
    shape: [usize; 4],
    relu: bool,
}

#[derive(Debug)]
struct NormBackward;

impl Backward<Flex, 3> for NormBackward {
    type State = State;

    fn backward(self, ops: Ops<Self::State, 3>, grads: &mut Gradients, _: &mut Checkpointer) {
        let [node_x, node_gamma, node_beta] = ops.parents;
        let dy = grads.consume::<Flex>(&ops.node);
        let s = ops.state;
        count();
        let d = Dims::of(s.shape);
        let (dx, dgamma, dbeta) = backward_f32(
            d,
            &floats(&s.x),
            &floats(&s.y),
            &floats(&dy),
            &s.gamma,
            &s.stats,
            s.relu,
        );
        if let Some(node) = node_x {
            grads.register::<Flex>(node.id, tensor(dx, &s.shape));
        }
        if let Some(node) = node_gamma {
            grads.register::<Flex>(node.id, tensor(dgamma, &[d.c]));
        }
        if let Some(node) = node_beta {
            grads.register::<Flex>(node.id, tensor(dbeta, &[d.c]));
        }
    }
}

/// burn's own batch norm everywhere (`HARL_TRAIN_NORM=burn`).
fn burn_only() -> bool {
    static BURN: OnceLock<bool> = OnceLock::new();
    burn_asked("HARL_TRAIN_NORM", &BURN)
}

/// The training pass through this module's kernel, when it applies.
fn try_train(bn: &BatchNorm, x: &Tensor<4>, relu: bool) -> Option<Tensor<4>> {
    let f32s = x.dtype() == DType::F32 && bn.gamma.val().dtype() == DType::F32;
    if burn_only() || !f32s || !bn.training.is_enabled() {
        return None;
    }
    let shape = x.dims();
    if shape.iter().product::<usize>() == 0 {
        return None;
    }
    let xa = x.clone().try_into_primitive::<Ad>().ok()?;
    let ga = bn.gamma.val().try_into_primitive::<Ad>().ok()?;
    let ba = bn.beta.val().try_into_primitive::<Ad>().ok()?;
    let dims = Dims::of(shape);
    let gamma = floats(ga.primitive()).into_owned();
    count();
    let xs = floats(xa.primitive());
    let st = stats(dims, &xs, bn.epsilon);
    let y = tensor(
        forward_f32(dims, &xs, &gamma, &floats(ba.primitive()), &st, relu),
        &shape,
    );
    drop(xs);
    // The running statistics, as burn's batch norm updates them.
    let device = x.device();
    let m = bn.momentum;
    let blend = |state: &RunningState<Tensor<1>>, batch: &[f32]| {
        let batch = Tensor::<1>::from_data(TensorData::new(batch.to_vec(), [dims.c]), &device);
        let old = state.value_sync().to_device(&device);
        state.update(old.mul_scalar(1.0 - m).add(batch.mul_scalar(m)).detach());
    };
    blend(&bn.running_mean, &st.mean);
    blend(&bn.running_var, &st.var);
    let out = match NormBackward
        .prepare::<NoCheckpointing>([xa.node(), ga.node(), ba.node()])
        .compute_bound()
        .stateful()
    {
        OpsKind::Tracked(prep) => {
            let state = State {
                x: xa.into_primitive(),
                y: y.clone(),
                gamma,
                stats: st,
                shape,
                relu,
            };
            prep.finish(state, y)
        }
        OpsKind::UnTracked(prep) => prep.finish(y),
    };
    Some(Tensor::from_primitive::<Ad>(out))
}

/// `bn.forward(x)`, then a ReLU when `relu`: in training on burn's CPU backend through
/// this module's kernel, else through burn's.
pub fn forward(bn: &BatchNorm, x: Tensor<4>, relu_after: bool) -> Tensor<4> {
    if x.device().is_autodiff()
        && let Some(y) = try_train(bn, &x, relu_after)
    {
        return y;
    }
    let y = bn.forward(x);
    if relu_after { relu(y) } else { y }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conv::tests::{close, random};
    use burn::module::Module;
    use burn::nn::BatchNormConfig;
    use burn::tensor::Device;
    use harl::sim::rng::Rng;

    /// Values, the three gradients and the running statistics agree with burn's batch
    /// norm (and ReLU) in training, over odd shapes, one image and several, with and
    /// without the ReLU, gamma and beta away from their start.
    #[test]
    fn matches_burns_batch_norm_and_its_gradients() {
        let device = Device::flex().autodiff();
        let mut rng = Rng::new(11);
        for (n, c, h, w, with_relu) in [
            (3, 4, 5, 7, true),
            (1, 2, 9, 9, false),
            (4, 3, 1, 1, true),
            (2, 5, 12, 3, false),
            (16, 2, 33, 35, true),
        ] {
            let what = format!("[{n}, {c}, {h}, {w}] relu {with_relu}");
            let mut bn = BatchNormConfig::new(c).init(&device);
            bn.gamma = bn
                .gamma
                .map(|_| random(&mut rng, [c], &device).require_grad());
            bn.beta = bn
                .beta
                .map(|_| random(&mut rng, [c], &device).require_grad());
            let reference = bn.clone().fork(&device);
            // Off zero, so the centring counts.
            let x = random(&mut rng, [n, c, h, w], &device)
                .add_scalar(0.5)
                .require_grad();
            let y_ref = {
                let y = reference.forward(x.clone());
                if with_relu { relu(y) } else { y }
            };
            let before = crate::conv::runs();
            let y = forward(&bn, x.clone(), with_relu);
            close(y.clone(), y_ref.clone(), &format!("{what}: values"));
            let weights = random(&mut rng, y.dims(), &device);
            let g_ref = (y_ref * weights.clone()).sum().backward();
            let g = (y * weights).sum().backward();
            assert_eq!(
                crate::conv::runs(),
                before + 2,
                "{what}: this module's forward and backward"
            );
            close(
                x.grad(&g).expect("dx"),
                x.grad(&g_ref).expect("dx"),
                &format!("{what}: input gradient"),
            );
            close(
                bn.gamma.val().grad(&g).expect("dgamma"),
                reference.gamma.val().grad(&g_ref).expect("dgamma"),
                &format!("{what}: gamma gradient"),
            );
            close(
                bn.beta.val().grad(&g).expect("dbeta"),
                reference.beta.val().grad(&g_ref).expect("dbeta"),
                &format!("{what}: beta gradient"),
            );
            close(
                bn.running_mean.value_sync(),
                reference.running_mean.value_sync(),
                &format!("{what}: running mean"),
            );
            close(
                bn.running_var.value_sync(),
                reference.running_var.value_sync(),
                &format!("{what}: running variance"),
            );
        }
    }

    /// The statistics do not depend on how many threads work them out.
    #[test]
    fn the_same_bits_on_one_thread_and_on_several() {
        let device = Device::flex();
        let mut rng = Rng::new(12);
        let x = random(&mut rng, [6, 3, 17, 19], &device)
            .into_data()
            .try_into_vec::<f32>()
            .unwrap();
        let d = Dims {
            n: 6,
            c: 3,
            hw: 17 * 19,
        };
        let (gamma, beta) = ([0.5, 1.0, -2.0], [0.1, 0.0, 0.3]);
        let run = || {
            let st = stats(d, &x, 1e-5);
            let y = forward_f32(d, &x, &gamma, &beta, &st, true);
            let (dx, dg, db) = backward_f32(d, &x, &y, &x, &gamma, &st, true);
            (y, dx, dg, db)
        };
        let one = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap()
            .install(run);
        let three = rayon::ThreadPoolBuilder::new()
            .num_threads(3)
            .build()
            .unwrap()
            .install(run);
        assert_eq!(one, three);
    }
}
