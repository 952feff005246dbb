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

    /// log pi(action | obs), [B, 1].
    pub fn log_prob(&self, obs: Tensor<2>, action: Tensor<2>) -> Tensor<2> {
        let mean = self.mean(obs);
        let log_std = self
            .log_std
            .val()
            .clamp(LOG_STD.0, LOG_STD.1)
            .unsqueeze::<2>();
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
