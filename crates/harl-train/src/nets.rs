//! The policy's networks: MLPs, the twin critic and the Gaussian actor, with the tensor
//! helpers the algorithms share (batches in, numbers out, the target network's soft
//! update).

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::nn::{Linear, LinearConfig};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor, TensorData};

/// Hidden widths of every network (the IQL reference's 2x256).
pub const HIDDEN: [usize; 2] = [256, 256];

/// Linear layers with ReLU between them.
#[derive(Module, Debug)]
pub struct Mlp {
    layers: Vec<Linear>,
}

impl Mlp {
    /// `input` -> HIDDEN... -> `output`.
    pub fn new(input: usize, output: usize, device: &Device) -> Self {
        let mut dims = vec![input];
        dims.extend(HIDDEN);
        dims.push(output);
        Self {
            layers: dims
                .windows(2)
                .map(|w| LinearConfig::new(w[0], w[1]).init(device))
                .collect(),
        }
    }

    /// [B, input] -> [B, output].
    pub fn forward(&self, mut x: Tensor<2>) -> Tensor<2> {
        let last = self.layers.len() - 1;
        for (i, layer) in self.layers.iter().enumerate() {
            x = layer.forward(x);
            if i < last {
                x = relu(x);
            }
        }
        x
    }
}

impl Mlp {
    /// The network on `[state, action]` for K actions per state, [B, D] and [B, K] ->
    /// [B, K]. The first layer's state part is computed once per state, not once per
    /// action: the same numbers as K calls of [`Mlp::forward`], a fraction of the work.
    pub fn forward_actions(&self, obs: Tensor<2>, actions: Tensor<2>) -> Tensor<2> {
        let [b, k] = actions.dims();
        let d = obs.dims()[1];
        let first = &self.layers[0];
        let w = first.weight.val();
        let hidden = w.dims()[1];
        let mut base = obs.matmul(w.clone().narrow(0, 0, d));
        if let Some(bias) = &first.bias {
            base = base + bias.val().unsqueeze::<2>();
        }
        let w_action = w.narrow(0, d, 1).unsqueeze::<3>();
        let h = base.unsqueeze_dim::<3>(1) + actions.unsqueeze_dim::<3>(2) * w_action;
        let mut x = h.reshape([b * k, hidden]);
        let last = self.layers.len() - 1;
        for (i, layer) in self.layers.iter().enumerate() {
            if i > 0 {
                x = layer.forward(x);
            }
            if i < last {
                x = relu(x);
            }
        }
        x.reshape([b, k])
    }
}

/// Two Q networks of (state, action).
#[derive(Module, Debug)]
pub struct Critic {
    q1: Mlp,
    q2: Mlp,
}

impl Critic {
    /// For states of `dim` floats and one action.
    pub fn new(dim: usize, device: &Device) -> Self {
        Self {
            q1: Mlp::new(dim + 1, 1, device),
            q2: Mlp::new(dim + 1, 1, device),
        }
    }

    /// Both Q values, [B, 1] each.
    pub fn forward(&self, obs: Tensor<2>, action: Tensor<2>) -> (Tensor<2>, Tensor<2>) {
        let x = Tensor::cat(vec![obs, action], 1);
        (self.q1.forward(x.clone()), self.q2.forward(x))
    }

    /// Both Q values of K actions per state, [B, K] each ([`Mlp::forward_actions`]).
    pub fn forward_actions(&self, obs: Tensor<2>, actions: Tensor<2>) -> (Tensor<2>, Tensor<2>) {
        (
            self.q1.forward_actions(obs.clone(), actions.clone()),
            self.q2.forward_actions(obs, actions),
        )
    }
}

/// A Gaussian over the action with a state-independent spread; its mean, squashed into
/// [-1, 1] by tanh, is the action the policy takes.
#[derive(Module, Debug)]
pub struct Actor {
    net: Mlp,
    log_std: Param<Tensor<1>>,
}

/// The spread's bounds (log of the standard deviation), as in the IQL reference.
const LOG_STD: (f64, f64) = (-5.0, 2.0);

impl Actor {
    /// For states of `dim` floats.
    pub fn new(dim: usize, device: &Device) -> Self {
        Self {
            net: Mlp::new(dim, 1, device),
            log_std: Param::from_tensor(Tensor::zeros([1], device)),
        }
    }

    /// The mean action, [B, 1] in [-1, 1].
    pub fn mean(&self, obs: Tensor<2>) -> Tensor<2> {
        self.net.forward(obs).tanh()
    }

    /// Reparameterised draws of the tanh-squashed Gaussian (the pre-tanh mean and the
    /// spread, squashed into [-1, 1]) for standard normal noise `eps`, [B, K]: K actions
    /// per state and their log-densities, [B, K] each. Its mode is [`Actor::mean`], the
    /// action the policy takes.
    pub fn sample(&self, obs: Tensor<2>, eps: Tensor<2>) -> (Tensor<2>, Tensor<2>) {
        let pre = self.net.forward(obs);
        let log_std = self.bounded_log_std().unsqueeze::<2>();
        let u = pre + log_std.clone().exp() * eps.clone();
        // log(1 - tanh(u)^2) = 2 (ln 2 - u - softplus(-2u)), softplus(x) written as
        // max(x, 0) + ln(1 + e^-|x|) so that it never overflows.
        let x = u.clone().mul_scalar(-2.0);
        let softplus = x.clone().clamp_min(0.0) + x.abs().neg().exp().log1p();
        let log_det = (u.clone().neg() - softplus)
            .add_scalar(std::f64::consts::LN_2)
            .mul_scalar(2.0);
        let gauss =
            eps.powi_scalar(2).mul_scalar(-0.5) - log_std - 0.5 * (2.0 * std::f64::consts::PI).ln();
        (u.tanh(), gauss - log_det)
    }

    /// Draws of the Gaussian [`Actor::log_prob`] scores (around the mean action, with
    /// the spread) for standard normal noise `eps`, [B, 1], clamped to [-1, 1].
    pub fn sample_gaussian(&self, obs: Tensor<2>, eps: Tensor<2>) -> Tensor<2> {
        let log_std = self.bounded_log_std().unsqueeze::<2>();
        (self.mean(obs) + log_std.exp() * eps).clamp(-1.0, 1.0)
    }

    /// The Gaussian's standard deviation (the same in every state).
    pub fn std(&self) -> f64 {
        scalar(self.bounded_log_std().exp().mean())
    }

    /// The log standard deviation within its bounds, [1].
    fn bounded_log_std(&self) -> Tensor<1> {
        self.log_std.val().clamp(LOG_STD.0, LOG_STD.1)
    }

    /// log pi(action | obs), [B, 1].
    pub fn log_prob(&self, obs: Tensor<2>, action: Tensor<2>) -> Tensor<2> {
        let mean = self.mean(obs);
        let log_std = self.bounded_log_std().unsqueeze::<2>();
        let z = (action - mean) / log_std.clone().exp();
        z.powi_scalar(2).mul_scalar(-0.5) - log_std - 0.5 * (2.0 * std::f64::consts::PI).ln()
    }
}

/// Rows of floats as a [rows, cols] tensor.
pub fn matrix(data: Vec<f32>, cols: usize, device: &Device) -> Tensor<2> {
    let rows = data.len() / cols;
    Tensor::from_data(TensorData::new(data, [rows, cols]), device)
}

/// A tensor's values.
pub fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data()
        .convert::<f32>()
        .try_to_vec::<f32>()
        .expect("float tensor")
}

/// A scalar tensor's value.
pub fn scalar(t: Tensor<1>) -> f64 {
    f64::from(values(t)[0])
}

/// Every float parameter's values, in visiting order.
struct Collect(Vec<Tensor<1>>);

impl ModuleVisitor for Collect {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let t = param.val();
        let n = t.shape().num_elements();
        self.0.push(t.reshape([n]));
    }
}

/// target <- tau * online + (1 - tau) * target, parameter by parameter.
struct Polyak {
    online: std::vec::IntoIter<Tensor<1>>,
    tau: f64,
}

impl ModuleMapper for Polyak {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let online = self
            .online
            .next()
            .expect("online and target have the same parameters");
        let tau = self.tau;
        param.map(|t| {
            let dims = t.dims();
            t.mul_scalar(1.0 - tau) + online.reshape(dims).mul_scalar(tau)
        })
    }
}

/// The soft update of a target network (no autodiff) towards `online`.
pub fn soft_update<M: Module>(target: M, online: &M, tau: f64) -> M {
    let mut collect = Collect(Vec::new());
    online.valid().visit(&mut collect);
    target.map(&mut Polyak {
        online: collect.0.into_iter(),
        tau,
    })
}

/// Loads safetensors weights into `model` in place; every parameter must be in the file
/// (`what` names the weights in the error).
pub fn load_safetensors<M: burn::store::ModuleSnapshot>(
    model: &mut M,
    path: &std::path::Path,
    what: &str,
) -> Result<(), String> {
    let mut store = burn::store::SafetensorsStore::from_file(path);
    let result = model
        .load_from(&mut store)
        .map_err(|e| format!("{}: {e}", path.display()))?;
    if result.missing.is_empty() {
        return Ok(());
    }
    let missing: Vec<&str> = result.missing.iter().map(|(p, _)| p.as_str()).collect();
    Err(format!(
        "{}: expected {what}, found none for {}",
        path.display(),
        missing.join(", ")
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn many_actions_per_state_give_the_numbers_of_one_pass_each() {
        let device = Device::flex();
        device.seed(5);
        let critic = Critic::new(6, &device);
        let obs: Vec<f32> = (0..18).map(|i| (i as f32 * 0.37).sin()).collect();
        let actions: Vec<f32> = (0..12).map(|i| (i as f32 * 0.71).cos()).collect();
        let (many1, many2) = critic.forward_actions(
            matrix(obs.clone(), 6, &device),
            matrix(actions.clone(), 4, &device),
        );
        let (many1, many2) = (values(many1), values(many2));
        for state in 0..3 {
            for k in 0..4 {
                let (q1, q2) = critic.forward(
                    matrix(obs[state * 6..(state + 1) * 6].to_vec(), 6, &device),
                    matrix(vec![actions[state * 4 + k]], 1, &device),
                );
                let (q1, q2) = (values(q1)[0], values(q2)[0]);
                assert!(
                    (many1[state * 4 + k] - q1).abs() < 1e-5,
                    "state {state} action {k}"
                );
                assert!(
                    (many2[state * 4 + k] - q2).abs() < 1e-5,
                    "state {state} action {k}"
                );
            }
        }
    }
}
