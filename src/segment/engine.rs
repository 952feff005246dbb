//! The inference engine seam: one small trait over tract (the default) and onnxruntime
//! (cargo feature `onnxruntime`). An [`Engine`] is loaded, checked and optimised once and
//! shared; each inference worker opens its own [`Session`].

use std::path::Path;

use sha2::{Digest, Sha256};

use crate::config::Config;

/// Why a model cannot be used. Exit status 2: a flag names a file that does not fit.
#[derive(Debug, thiserror::Error)]
#[error("{file}: {message}")]
pub struct ModelError {
    /// The model file.
    pub file: String,
    /// What was expected and what was found.
    pub message: String,
}

impl ModelError {
    /// An error about `file`.
    pub fn new(file: &Path, message: impl Into<String>) -> Self {
        Self {
            file: file.display().to_string(),
            message: message.into(),
        }
    }
}

/// A loaded model, shared by all workers.
pub trait Engine: Send + Sync {
    /// The engine's name (`tract`, `onnxruntime`).
    fn name(&self) -> &'static str;
    /// A session for one worker thread.
    fn session(&self) -> Result<Box<dyn Session>, ModelError>;
}

/// One worker's inference state.
pub trait Session: Send {
    /// Runs one frame: `input` is [1, 1, S, S] normalised grey; `sink` reads the
    /// [classes, S, S] logits where the engine left them (no copy).
    fn run(&mut self, input: &[f32], sink: &mut dyn FnMut(&[f32])) -> Result<(), String>;

    /// Runs one frame and returns a copy of its logits (for probabilities).
    fn logits(&mut self, input: &[f32]) -> Result<Vec<f32>, String> {
        let mut out = Vec::new();
        self.run(input, &mut |l| out.extend_from_slice(l))?;
        Ok(out)
    }
}

/// The engines harl can be built with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum EngineKind {
    /// tract, pure Rust (default).
    Tract,
    /// onnxruntime, loaded at run time from its shared library.
    Onnxruntime,
}

/// What the model file is and where it came from.
#[derive(Debug, Clone)]
pub struct ModelFile {
    /// The file's bytes.
    pub bytes: Vec<u8>,
    /// Lower-case hex sha256 of the bytes.
    pub sha256: String,
}

/// Reads a model file and hashes it.
pub fn read_model(path: &Path) -> Result<ModelFile, ModelError> {
    let bytes = std::fs::read(path)
        .map_err(|e| ModelError::new(path, format!("cannot read the model: {e}")))?;
    if bytes.is_empty() {
        return Err(ModelError::new(
            path,
            "expected an ONNX model, found an empty file",
        ));
    }
    let sha256 = crate::config::hex(&Sha256::digest(&bytes));
    Ok(ModelFile { bytes, sha256 })
}

/// The input and output shape harl expects of a model under `config`.
pub fn expected_shapes(config: &Config) -> ([usize; 4], usize) {
    let s = config.model.input_size as usize;
    ([1, 1, s, s], config.classes.count as usize)
}

/// Loads `path` with `kind`, checking the model contract.
pub fn load(
    kind: EngineKind,
    path: &Path,
    config: &Config,
    library: Option<&Path>,
) -> Result<(Box<dyn Engine>, ModelFile), ModelError> {
    let file = read_model(path)?;
    let engine: Box<dyn Engine> = match kind {
        EngineKind::Tract => Box::new(super::tract::TractEngine::load(path, &file.bytes, config)?),
        EngineKind::Onnxruntime => super::onnxruntime::load(path, &file.bytes, config, library)?,
    };
    Ok((engine, file))
}
