//! The onnxruntime engine, behind the `onnxruntime` cargo feature: the `ort` crate with
//! the shared library loaded at run time (for example the `libonnxruntime.so.1.32.0`
//! that the onnxruntime wheel ships in its `capi/` folder), found by
//! `engine::find_ort_library` (`--ort-lib`, `ORT_DYLIB_PATH`, the wheel).

/// Loads a model with onnxruntime.
#[cfg(not(feature = "onnxruntime"))]
pub fn load(
    path: &std::path::Path,
    _bytes: &[u8],
    _config: &crate::config::Config,
    _library: Option<&std::path::Path>,
) -> Result<Box<dyn super::engine::Engine>, super::engine::ModelError> {
    Err(super::engine::ModelError::new(
        path,
        "this harl was built without the onnxruntime engine (cargo feature `onnxruntime`): build with it, or use --engine tract",
    ))
}

/// Loads the onnxruntime library (once per process): whether `--engine auto` can use it.
#[cfg(not(feature = "onnxruntime"))]
pub fn init_library(_library: &std::path::Path) -> Result<(), String> {
    Err("this harl was built without the onnxruntime engine (cargo feature `onnxruntime`)".into())
}

#[cfg(feature = "onnxruntime")]
pub use with_ort::{init_library, load};

#[cfg(feature = "onnxruntime")]
mod with_ort {
    use std::path::Path;
    use std::sync::Mutex;

    use super::super::engine::{Engine, ModelError, Session, expected_shapes};
    use crate::config::Config;

    /// Only one onnxruntime environment per process.
    static ENVIRONMENT: Mutex<Option<ort::environment::Environment>> = Mutex::new(None);

    fn init(library: Option<&Path>) -> Result<ort::environment::Environment, String> {
        let mut current = ENVIRONMENT
            .lock()
            .map_err(|_| "onnxruntime initialisation panicked".to_string())?;
        if let Some(e) = current.as_ref() {
            return Ok(e.clone());
        }
        // The caller found the library (`engine::find_ort_library`): the one place that
        // looks at --ort-lib, ORT_DYLIB_PATH and the wheel.
        let lib = library.ok_or(
            "no onnxruntime library: give --ort-lib PATH, set ORT_DYLIB_PATH, or pip install onnxruntime (its wheel's capi/libonnxruntime.so.* is found through python3)",
        )?;
        if !lib.exists() {
            return Err(format!(
                "onnxruntime library {} does not exist",
                lib.display()
            ));
        }
        let built = ort::init_from(lib)
            .map_err(|e| format!("cannot load {}: {e}", lib.display()))?
            .with_name("harl")
            .build()
            .map_err(|e| format!("cannot start onnxruntime from {}: {e}", lib.display()))?;
        *current = Some(built.clone());
        Ok(built)
    }

    /// A model checked and held as bytes; each session builds its own onnxruntime session
    /// (the one built to check the model goes to the first worker).
    pub struct OrtEngine {
        env: ort::environment::Environment,
        bytes: Vec<u8>,
        input: [usize; 4],
        input_name: String,
        spare: Mutex<Option<ort::session::Session>>,
    }

    /// The dimensions a model declares (negative: dynamic), where it declares a tensor.
    fn declared(dtype: &ort::value::ValueType) -> Option<Vec<i64>> {
        dtype.tensor_shape().map(|s| s.to_vec())
    }

    /// `found` fits `want` where the model declares a dimension (negative: dynamic).
    fn fits(found: &[i64], want: &[i64]) -> bool {
        found.len() == want.len() && found.iter().zip(want).all(|(f, w)| f == w || *f < 0)
    }

    /// Loads the onnxruntime library (once per process): whether `--engine auto` can use it.
    pub fn init_library(library: &Path) -> Result<(), String> {
        init(Some(library)).map(|_| ())
    }

    /// Loads and checks a model with onnxruntime.
    pub fn load(
        path: &Path,
        bytes: &[u8],
        config: &Config,
        library: Option<&Path>,
    ) -> Result<Box<dyn Engine>, ModelError> {
        let err = |m: String| ModelError::new(path, m);
        let env = init(library).map_err(&err)?;
        let (input, classes) = expected_shapes(config);
        let mut engine = OrtEngine {
            env,
            bytes: bytes.to_vec(),
            input,
            input_name: String::new(),
            spare: Mutex::new(None),
        };
        let session = engine.build().map_err(&err)?;
        let (inputs, outputs) = (session.inputs(), session.outputs());
        if inputs.len() != 1 || outputs.len() != 1 {
            return Err(err(format!(
                "expected one input and one output, found {} and {}",
                inputs.len(),
                outputs.len()
            )));
        }
        let want_in = [1, 1, input[2] as i64, input[3] as i64];
        if let Some(found) = declared(inputs[0].dtype())
            && !fits(&found, &want_in)
        {
            return Err(err(format!(
                "expected input [N, 1, {}, {}], found {found:?}",
                input[2], input[3]
            )));
        }
        engine.input_name = inputs[0].name().to_string();
        let want = vec![1, classes as i64, input[2] as i64, input[3] as i64];
        let static_out = declared(outputs[0].dtype()).filter(|d| d.iter().skip(1).all(|&x| x >= 0));
        let mut s = OrtSession {
            session,
            input,
            input_name: engine.input_name.clone(),
        };
        let shape = match static_out {
            // Declared: compare without running.
            Some(d) => d,
            // Dynamic class or spatial dimensions: run one frame to see them.
            None => {
                let probe = vec![0.0f32; input.iter().product()];
                let mut shape = Vec::new();
                s.run_with(&probe, &mut |found, _| shape = found.to_vec())
                    .map_err(&err)?;
                shape
            }
        };
        if !fits(&shape, &want) {
            return Err(err(format!(
                "expected output [N, {classes}, {}, {}], found {shape:?}",
                input[2], input[3]
            )));
        }
        engine.spare = Mutex::new(Some(s.session));
        Ok(Box::new(engine))
    }

    impl OrtEngine {
        fn build(&self) -> Result<ort::session::Session, String> {
            ort::session::Session::builder(&self.env)
                .map_err(|e| e.to_string())?
                .with_intra_threads(1)
                .map_err(|e| e.to_string())?
                .with_inter_threads(1)
                .map_err(|e| e.to_string())?
                .commit_from_memory(&self.bytes)
                .map_err(|e| format!("expected an ONNX model onnxruntime can load: {e}"))
        }
    }

    impl Engine for OrtEngine {
        fn name(&self) -> &'static str {
            "onnxruntime"
        }

        fn session(&self) -> Result<Box<dyn Session>, ModelError> {
            let spare = self.spare.lock().ok().and_then(|mut s| s.take());
            let session = match spare {
                Some(s) => s,
                None => self.build().map_err(|message| ModelError {
                    file: "model".into(),
                    message,
                })?,
            };
            Ok(Box::new(OrtSession {
                session,
                input: self.input,
                input_name: self.input_name.clone(),
            }))
        }
    }

    struct OrtSession {
        session: ort::session::Session,
        input: [usize; 4],
        input_name: String,
    }

    impl OrtSession {
        /// Runs one frame; `sink` reads the output's shape and data in place.
        fn run_with(
            &mut self,
            input: &[f32],
            sink: &mut dyn FnMut(&[i64], &[f32]),
        ) -> Result<(), String> {
            let tensor = ort::value::Tensor::from_array((self.input, input.to_vec()))
                .map_err(|e| e.to_string())?;
            let outputs = self
                .session
                .run(ort::inputs![self.input_name.as_str() => tensor])
                .map_err(|e| e.to_string())?;
            let (shape, data) = outputs[0]
                .try_extract_tensor::<f32>()
                .map_err(|e| e.to_string())?;
            sink(shape, data);
            Ok(())
        }
    }

    impl Session for OrtSession {
        fn run(&mut self, input: &[f32], sink: &mut dyn FnMut(&[f32])) -> Result<(), String> {
            self.run_with(input, &mut |_, data| sink(data))
        }
    }
}
