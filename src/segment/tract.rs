//! The tract engine: the model is loaded, its input shape pinned to [1, 1, S, S] and
//! optimised once into a plan shared by all workers; each worker runs its own state on
//! one thread. (A batch-1 plan: batched plans fall back to a slower path in tract.)

use std::path::Path;
use std::sync::Arc;

use tract_onnx::prelude::*;
use tract_onnx::tract_hir::infer::Factoid;

use super::engine::{Engine, ModelError, Session, expected_shapes};
use crate::config::Config;

/// A checked, optimised tract plan.
pub struct TractEngine {
    plan: Arc<TypedSimplePlan>,
    input: [usize; 4],
}

/// The first line of an error (tract's errors carry their cause chain on the next lines).
pub(crate) fn first_line(e: impl std::fmt::Display) -> String {
    e.to_string().lines().next().unwrap_or_default().to_string()
}

/// A known dimension of an inference fact, if any.
fn known(fact: &InferenceFact, i: usize) -> Option<i64> {
    fact.shape.dim(i)?.concretize()?.to_i64().ok()
}

impl TractEngine {
    /// Loads and checks a model: one input [N or 1, 1, S, S], one output [N, classes, S, S].
    pub fn load(path: &Path, bytes: &[u8], config: &Config) -> Result<Self, ModelError> {
        Self::load_batched(path, bytes, config, 1)
    }

    /// As [`TractEngine::load`], with the plan pinned to `batch` frames a run (a
    /// session's input and output then hold `batch` frames; for `harl bench`).
    pub fn load_batched(
        path: &Path,
        bytes: &[u8],
        config: &Config,
        batch: usize,
    ) -> Result<Self, ModelError> {
        let err = |m: String| ModelError::new(path, m);
        let (mut input, classes) = expected_shapes(config);
        input[0] = batch.max(1);
        let model = tract_onnx::onnx()
            .model_for_read(&mut &bytes[..])
            .map_err(|e| {
                err(format!(
                    "expected an ONNX model, found something tract cannot read: {}",
                    first_line(e)
                ))
            })?;
        if model.inputs.len() != 1 || model.outputs.len() != 1 {
            return Err(err(format!(
                "expected one input and one output, found {} and {}",
                model.inputs.len(),
                model.outputs.len()
            )));
        }
        let fact = model.input_fact(0).map_err(|e| err(first_line(e)))?;
        if let Some(rank) = fact.shape.rank().concretize()
            && rank != 4
        {
            return Err(err(format!(
                "expected a rank-4 input [N, 1, {0}, {0}], found rank {rank}",
                input[2]
            )));
        }
        for (i, want, what) in [
            (1, 1, "input channels (grey)"),
            (2, input[2], "input rows"),
            (3, input[3], "input columns"),
        ] {
            if let Some(found) = known(fact, i)
                && found != want as i64
            {
                return Err(err(format!("expected {want} {what}, found {found}")));
            }
        }
        let typed = model
            .with_input_fact(0, f32::fact(input).into())
            .and_then(|m| m.into_optimized())
            .map_err(|e| {
                err(format!(
                    "cannot prepare the model for input {input:?}: {}",
                    first_line(e)
                ))
            })?;
        let out = typed.output_fact(0).map_err(|e| err(first_line(e)))?;
        let shape: Option<Vec<usize>> = out.shape.as_concrete().map(|s| s.to_vec());
        let want = vec![input[0], classes, input[2], input[3]];
        if shape.as_ref() != Some(&want) {
            let found = shape.map_or_else(|| format!("{:?}", out.shape), |s| format!("{s:?}"));
            return Err(err(format!(
                "expected output [N, {classes}, {}, {}] (classes.count = {classes}), found {found}",
                input[2], input[3]
            )));
        }
        let plan = typed.into_runnable().map_err(|e| err(first_line(e)))?;
        Ok(Self { plan, input })
    }
}

/// Spreads tract's matrix products over `threads` threads process-wide (one: inline).
#[cfg(feature = "tract-multithread")]
pub fn set_matmul_threads(threads: usize) {
    use tract_linalg::multithread::{Executor, set_default_executor};
    set_default_executor(if threads <= 1 {
        Executor::SingleThread
    } else {
        Executor::multithread_with_name(threads, "harl-tract-mm")
    });
}

impl Engine for TractEngine {
    fn name(&self) -> &'static str {
        "tract"
    }

    fn session(&self) -> Result<Box<dyn Session>, ModelError> {
        let state = TypedSimpleState::new(&self.plan).map_err(|e| ModelError {
            file: "model".into(),
            message: first_line(e),
        })?;
        Ok(Box::new(TractSession {
            state,
            input: self.input,
        }))
    }
}

struct TractSession {
    state: TypedSimpleState,
    input: [usize; 4],
}

impl Session for TractSession {
    fn run(&mut self, input: &[f32], sink: &mut dyn FnMut(&[f32])) -> Result<(), String> {
        let tensor = Tensor::from_shape(&self.input, input).map_err(first_line)?;
        let out = self.state.run(tvec!(tensor.into())).map_err(first_line)?;
        let logits = out.first().ok_or("the model returned no output")?;
        let plain = logits.try_as_plain_ram().map_err(first_line)?;
        sink(plain.as_slice::<f32>().map_err(first_line)?);
        Ok(())
    }
}
