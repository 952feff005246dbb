//! The inference engine seam: one small trait over tract (pure Rust) and onnxruntime
//! (cargo feature `onnxruntime`, on by default; the shared library is loaded at run
//! time). An [`Engine`] is loaded, checked and optimised once and shared; each inference
//! worker opens its own [`Session`]. [`EngineKind::Auto`], the default, takes
//! onnxruntime when [`find_ort_library`] finds its library, and tract otherwise.

use std::path::{Path, PathBuf};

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
    /// onnxruntime when its shared library is found (`--ort-lib`, `ORT_DYLIB_PATH`, or
    /// the onnxruntime wheel of the `python3` on PATH), else tract (default).
    Auto,
    /// tract, pure Rust.
    Tract,
    /// onnxruntime, loaded at run time from its shared library.
    Onnxruntime,
}

/// An onnxruntime shared library and where it was found.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct OrtLibrary {
    /// The library file.
    pub path: PathBuf,
    /// Where it came from: `--ort-lib`, `ORT_DYLIB_PATH` or `the onnxruntime wheel`.
    pub source: &'static str,
}

/// The onnxruntime library to use: `flag` (`--ort-lib`), else `ORT_DYLIB_PATH`, else the
/// `capi/libonnxruntime.so.*` of the onnxruntime package that `python3` on PATH would
/// import (found without importing it).
pub fn find_ort_library(flag: Option<&Path>) -> Option<OrtLibrary> {
    if let Some(path) = flag {
        return Some(OrtLibrary {
            path: path.to_path_buf(),
            source: "--ort-lib",
        });
    }
    if let Some(path) = std::env::var_os("ORT_DYLIB_PATH").filter(|p| !p.is_empty()) {
        return Some(OrtLibrary {
            path: PathBuf::from(path),
            source: "ORT_DYLIB_PATH",
        });
    }
    wheel_library().map(|path| OrtLibrary {
        path,
        source: "the onnxruntime wheel",
    })
}

/// The shared library inside the onnxruntime wheel of `python3` on PATH.
fn wheel_library() -> Option<PathBuf> {
    let script = "import importlib.util as u; s = u.find_spec('onnxruntime'); print(s.submodule_search_locations[0] if s and s.submodule_search_locations else '')";
    let out = std::process::Command::new("python3")
        .args(["-c", script])
        .stdin(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .output()
        .ok()?;
    let package = String::from_utf8(out.stdout).ok()?;
    let capi = Path::new(package.trim()).join("capi");
    let mut libraries: Vec<PathBuf> = std::fs::read_dir(capi)
        .ok()?
        .filter_map(Result::ok)
        .map(|e| e.path())
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("libonnxruntime.so") || n == "onnxruntime.dll")
        })
        .collect();
    // The versioned file (libonnxruntime.so.1.32.0) sorts last.
    libraries.sort();
    libraries.pop()
}

/// A model loaded and checked, with the engine chosen and why.
pub struct Loaded {
    /// The engine, ready for sessions.
    pub engine: Box<dyn Engine>,
    /// The model file's bytes and hash.
    pub file: ModelFile,
    /// How the engine was chosen, in words (for logs and the metadata record).
    pub choice: String,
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

/// Loads `path` with `kind`, checking the model contract. With [`EngineKind::Auto`],
/// onnxruntime when its library is found and loads, tract otherwise (a library that is
/// found but does not load is a warning, not an error).
pub fn load(
    kind: EngineKind,
    path: &Path,
    config: &Config,
    library: Option<&Path>,
) -> Result<Loaded, ModelError> {
    let file = read_model(path)?;
    let tract = |file: ModelFile, choice: String| -> Result<Loaded, ModelError> {
        let engine = Box::new(super::tract::TractEngine::load(path, &file.bytes, config)?);
        Ok(Loaded {
            engine,
            file,
            choice,
        })
    };
    match kind {
        EngineKind::Tract => tract(file, "tract (--engine tract)".into()),
        EngineKind::Onnxruntime => {
            let lib = find_ort_library(library);
            let engine = super::onnxruntime::load(
                path,
                &file.bytes,
                config,
                lib.as_ref().map(|l| l.path.as_path()),
            )?;
            let choice = match &lib {
                Some(l) => format!(
                    "onnxruntime (--engine onnxruntime; {} from {})",
                    l.path.display(),
                    l.source
                ),
                None => "onnxruntime (--engine onnxruntime)".into(),
            };
            Ok(Loaded {
                engine,
                file,
                choice,
            })
        }
        EngineKind::Auto => {
            let Some(lib) = find_ort_library(library) else {
                let choice = "tract (--engine auto: no onnxruntime library found)".to_string();
                tracing::info!("{}: engine {choice}", path.display());
                return tract(file, choice);
            };
            // A library that does not load means tract; a model onnxruntime refuses is the
            // model's fault, and tract would refuse it too: that error stands.
            if let Err(why) = super::onnxruntime::init_library(&lib.path) {
                tracing::warn!(
                    "onnxruntime from {} ({}) cannot run the model, using tract: {why}",
                    lib.path.display(),
                    lib.source
                );
                let choice = format!(
                    "tract (--engine auto: onnxruntime from {} did not load)",
                    lib.source
                );
                return tract(file, choice);
            }
            let engine = super::onnxruntime::load(path, &file.bytes, config, Some(&lib.path))?;
            let choice = format!(
                "onnxruntime (--engine auto: {} from {})",
                lib.path.display(),
                lib.source
            );
            tracing::info!("{}: engine {choice}", path.display());
            Ok(Loaded {
                engine,
                file,
                choice,
            })
        }
    }
}
