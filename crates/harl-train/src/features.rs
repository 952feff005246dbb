//! What the policy reads of a frame: the encoder's code of the (boosted) cube, then the
//! ego speed, as one row of floats; and the cache entries that hold those rows for a
//! labelled log ([`crate::cache`]).
//!
//! Training and evaluation build rows with the same [`Featurizer`], from the same
//! inputs (the UNet's normalised grey frame, the class map, the speed), so the policy
//! sees in the simulator exactly what it trained on.

use std::io::BufReader;
use std::path::{Path, PathBuf};

use burn::module::Module;
use burn::tensor::module::max_pool2d;
use burn::tensor::ops::MaxPoolOptions;
use burn::tensor::{Device, Tensor, TensorData};
use harl::Config;

use crate::attention;
use crate::cache::{self, CacheError, EntryWriter, Meta, Record};
use crate::dataset::{DatasetError, DatasetOptions, DatasetReader, Observation, Transition};
use crate::encoder::{self, AutoEncoder, EncoderConfig};
use crate::inputs::RowLayout;
use crate::nets::values;
use crate::onnx::{self, TractEncoder};
use crate::risk::{self, RiskInputs, RiskState};

/// Frames encoded per forward pass.
pub const BATCH: usize = 16;

/// A frame as the featurizer takes it.
pub struct Frame<'a> {
    /// Normalised grey input, `input * input`.
    pub image: &'a [f32],
    /// Class map, `size * size`.
    pub map: &'a [u8],
    /// Ego speed, m/s.
    pub speed_mps: f64,
    /// The risk tracker's floats for the frame ([`crate::risk`]; empty without
    /// `--risk-features`).
    pub risk: &'a [f32],
}

impl<'a> From<&'a Observation> for Frame<'a> {
    fn from(o: &'a Observation) -> Self {
        Self {
            image: &o.image,
            map: &o.map,
            speed_mps: o.speed_mps,
            risk: &[],
        }
    }
}

/// The frozen encoder with the attention settings: frames in, feature rows out.
pub struct Featurizer {
    model: AutoEncoder,
    tract: TractEncoder,
    threads: usize,
    /// The encoder's shape.
    pub config: EncoderConfig,
    /// sha256 of the encoder's weights file.
    pub encoder_sha256: String,
    /// Whether the cube is boosted by the class masks.
    pub attention: bool,
    /// The risk tracker's inputs after the speed, if any.
    pub risk: Option<RiskInputs>,
    harl: Config,
    device: Device,
}

impl Featurizer {
    /// The encoder saved in `dir` (`harl-train encoder` output).
    pub fn load(dir: &Path, attention: bool, harl: Config) -> Result<Self, String> {
        let (config, weights) = read_encoder_dir(dir)?;
        let device = Device::flex();
        let model = encoder::load(AutoEncoder::new(&config, &device), &weights)?.valid();
        let tract = TractEncoder::new(&onnx::export(&model, &config), &config)?;
        let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
        let encoder_sha256 = cache::file_sha256(&weights).map_err(|e| e.to_string())?;
        if config.input != harl.model.input_size as usize {
            return Err(format!(
                "{}: expected an encoder for {0}x{0} frames (model.input_size), found one for {1}x{1}",
                dir.display(),
                config.input
            ));
        }
        Ok(Self {
            model,
            tract,
            threads,
            config,
            encoder_sha256,
            attention,
            risk: None,
            harl,
            device,
        })
    }

    /// The same featurizer with the risk tracker's inputs after the speed.
    pub fn with_risk(mut self, risk: Option<RiskInputs>) -> Self {
        self.risk = risk;
        self
    }

    /// A risk tracker for a new episode, when rows carry one's inputs.
    pub fn risk_state(&self) -> Option<RiskState> {
        self.risk.as_ref().map(|k| RiskState::new(k, &self.harl))
    }

    /// The row's tail after the speed: the frame's risk floats, checked.
    fn push_risk(&self, f: &Frame<'_>, out: &mut Vec<f32>) -> Result<(), String> {
        let want = self.layout().risk;
        if f.risk.len() != want {
            return Err(format!(
                "expected {want} risk inputs for a frame, found {}",
                f.risk.len()
            ));
        }
        out.extend_from_slice(f.risk);
        Ok(())
    }

    /// Floats per row: the code (pooled to `feature_grid`), the gain grid, the speed,
    /// then the risk inputs if any.
    pub fn dim(&self) -> usize {
        self.layout().width()
    }

    /// Floats of each part of a row ([`crate::inputs`]).
    pub fn layout(&self) -> RowLayout {
        RowLayout::of(&self.config, self.risk.is_some())
    }

    /// The gain of each cube cell of a frame: the attention's, or ones for the plain
    /// cube.
    fn gain(&self, map: &[u8]) -> Vec<f32> {
        let cube = self.config.cube();
        if !self.attention {
            return vec![1.0; cube * cube];
        }
        let size = self.harl.classes.map_size as usize;
        attention::gain(map, size, cube, &self.harl.classes, &self.harl.attention)
    }

    fn push_gain_grid(&self, gain: &[f32], out: &mut Vec<f32>) {
        if self.config.gain_grid > 0 {
            let c = &self.config;
            out.extend(attention::pooled(gain, c.cube(), c.gain_grid));
        }
    }

    /// One row per frame, concatenated: the encoder run by tract on the available
    /// cores, a frame at a time each.
    pub fn rows(&self, frames: &[Frame<'_>]) -> Result<Vec<f32>, String> {
        let dim = self.dim();
        let per = frames.len().div_ceil(self.threads.max(1)).max(1);
        let parts: Vec<Result<Vec<f32>, String>> = std::thread::scope(|scope| {
            let handles: Vec<_> = frames
                .chunks(per)
                .map(|chunk| {
                    scope.spawn(move || {
                        let mut session = self.tract.session()?;
                        let mut out = Vec::with_capacity(chunk.len() * dim);
                        for f in chunk {
                            let gain = self.gain(f.map);
                            session.run(f.image, &gain, &mut out)?;
                            self.push_gain_grid(&gain, &mut out);
                            out.push(f.speed_mps as f32);
                            self.push_risk(f, &mut out)?;
                        }
                        Ok(out)
                    })
                })
                .collect();
            handles
                .into_iter()
                .map(|h| {
                    h.join()
                        .unwrap_or_else(|_| Err("an encoder thread panicked".into()))
                })
                .collect()
        });
        let mut rows = Vec::with_capacity(frames.len() * dim);
        for p in parts {
            rows.extend(p?);
        }
        Ok(rows)
    }

    /// The same rows computed by burn, the encoder's own implementation: the reference
    /// the tract graph is tested against.
    pub fn rows_burn(&self, frames: &[Frame<'_>]) -> Vec<f32> {
        let c = &self.config;
        let (side, cube) = (c.input, c.cube());
        let images: Vec<&[f32]> = frames.iter().map(|f| f.image).collect();
        let x = encoder::frames(&images, side, &self.device);
        let gains: Vec<Vec<f32>> = frames.iter().map(|f| self.gain(f.map)).collect();
        let mut z = self.model.cube(x);
        if self.attention {
            let g: Tensor<4> = Tensor::from_data(
                TensorData::new(gains.concat(), [frames.len(), 1, cube, cube]),
                &self.device,
            );
            z = z * g;
        }
        let k = c.grid / c.feature_grid;
        let code = max_pool2d(self.model.code(z, c.grid), MaxPoolOptions::new([k, k]));
        let code = values(code);
        let n = c.feature_code_dim();
        let mut out = Vec::with_capacity(frames.len() * self.dim());
        for (i, f) in frames.iter().enumerate() {
            out.extend_from_slice(&code[i * n..(i + 1) * n]);
            self.push_gain_grid(&gains[i], &mut out);
            out.push(f.speed_mps as f32);
            out.extend_from_slice(f.risk);
        }
        out
    }
}

/// DIR/config.toml of a directory `harl-train COMMAND` writes: its path and text.
pub fn read_config(dir: &Path, command: &str) -> Result<(PathBuf, String), String> {
    let cp = dir.join("config.toml");
    let text = std::fs::read_to_string(&cp).map_err(|e| {
        format!(
            "{}: cannot read: {e} (expected a directory written by `harl-train {command}`)",
            cp.display()
        )
    })?;
    Ok((cp, text))
}

/// The config and weights of an encoder directory, checked.
pub fn read_encoder_dir(dir: &Path) -> Result<(EncoderConfig, PathBuf), String> {
    let (cp, text) = read_config(dir, "encoder")?;
    let file: EncoderFile = toml::from_str(&text).map_err(|e| {
        format!(
            "{}: expected an encoder configuration, found {}",
            cp.display(),
            e.message()
        )
    })?;
    if file.format != ENCODER_FORMAT {
        return Err(format!(
            "{}: expected encoder format {ENCODER_FORMAT}, found {} (written by another version of harl-train)",
            cp.display(),
            file.format
        ));
    }
    file.encoder
        .validate()
        .map_err(|e| format!("{}: {e}", cp.display()))?;
    Ok((file.encoder, dir.join("encoder.safetensors")))
}

/// The format of ENC_DIR; bumped when its layout changes.
pub const ENCODER_FORMAT: u32 = 1;

/// ENC_DIR/config.toml.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct EncoderFile {
    /// [`ENCODER_FORMAT`].
    pub format: u32,
    /// harl-train's version that wrote it.
    pub version: String,
    /// The shape.
    pub encoder: EncoderConfig,
    /// How it was trained.
    pub training: serde_json::Value,
}

/// Why features cannot be made.
#[derive(Debug, thiserror::Error)]
pub enum FeatureError {
    /// A log cannot be read as training data.
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    /// The cache cannot be read or written.
    #[error(transparent)]
    Cache(#[from] CacheError),
    /// A log cannot be opened.
    #[error("{0}")]
    Open(String),
    /// The encoder failed on a frame.
    #[error("{0}")]
    Encoder(String),
}

impl FeatureError {
    /// The exit status: 3 for a bad log, 1 for the cache's own files.
    pub fn exit_code(&self) -> i32 {
        match self {
            Self::Dataset(_) | Self::Open(_) => 3,
            Self::Cache(_) | Self::Encoder(_) => 1,
        }
    }
}

fn options_key(options: &DatasetOptions, featurizer: &Featurizer) -> String {
    let config = toml::to_string(&options.config).unwrap_or_default();
    let encoder = toml::to_string(&featurizer.config).unwrap_or_default();
    let key = format!("gap_s={} config={config} encoder={encoder}", options.gap_s);
    match &featurizer.risk {
        // Entries without risk inputs keep the key they had before there were any.
        None => key,
        Some(r) => format!("{key} risk={} risk_v={}", r.cache_key(), risk::VERSION),
    }
}

/// The cache entries of `logs` (built where missing), in order. `progress` hears of
/// every frame encoded.
pub fn entries(
    logs: &[PathBuf],
    featurizer: &Featurizer,
    options: &DatasetOptions,
    dir: &Path,
    progress: &mut dyn FnMut(&str, u64),
) -> Result<Vec<Meta>, FeatureError> {
    let opts = options_key(options, featurizer);
    let mut metas = Vec::new();
    for log in logs {
        let name = log.display().to_string();
        let sha = cache::file_sha256(log).map_err(|e| FeatureError::Open(e.to_string()))?;
        let key = cache::key(
            &sha,
            &featurizer.encoder_sha256,
            featurizer.attention,
            &opts,
        );
        if let Some(meta) = cache::lookup(dir, &key)? {
            metas.push(meta);
            continue;
        }
        let meta = build_entry(log, &name, &key, &sha, featurizer, options, dir, progress)?;
        metas.push(meta);
    }
    Ok(metas)
}

#[expect(
    clippy::too_many_arguments,
    reason = "one call site; the entry's parts"
)]
fn build_entry(
    log: &Path,
    name: &str,
    key: &str,
    sha: &str,
    featurizer: &Featurizer,
    options: &DatasetOptions,
    dir: &Path,
    progress: &mut dyn FnMut(&str, u64),
) -> Result<Meta, FeatureError> {
    let file = std::fs::File::open(log)
        .map_err(|e| FeatureError::Open(format!("{name}: cannot open: {e}")))?;
    let mut writer = EntryWriter::create(dir, key, featurizer.dim())?;
    let mut reader = DatasetReader::new(options);
    let mut state = Builder {
        writer: &mut writer,
        featurizer,
        queue: Vec::new(),
        risks: Vec::new(),
        risk: None,
        episode: None,
        last: None,
        next_row: 0,
        error: None,
    };
    reader.read_log(BufReader::new(file), name, &mut |t: Transition| {
        if state.error.is_none()
            && let Err(e) = state.push(t, &mut |n| progress(name, n))
        {
            state.error = Some(e);
        }
    })?;
    if state.error.is_none()
        && let Err(e) = state.flush(&mut |n| progress(name, n))
    {
        state.error = Some(e);
    }
    if let Some(e) = state.error {
        return Err(e);
    }
    let report = reader.finish();
    let meta = Meta {
        key: key.to_string(),
        log: name.to_string(),
        log_sha256: sha.to_string(),
        encoder_sha256: featurizer.encoder_sha256.clone(),
        attention: featurizer.attention,
        feature_dim: featurizer.dim(),
        frames: 0,
        transitions: 0,
        episodes: report.episode_count(),
        report: serde_json::to_value(&report).unwrap_or_default(),
    };
    Ok(writer.finish(meta)?)
}

/// Gives each distinct frame a row, encodes frames in batches, writes records.
struct Builder<'a> {
    writer: &'a mut EntryWriter,
    featurizer: &'a Featurizer,
    queue: Vec<Observation>,
    /// The risk inputs of the queued frames, in order (none without them).
    risks: Vec<[f32; risk::DIM]>,
    /// The current episode's risk tracker.
    risk: Option<RiskState>,
    /// The episode of the last transition.
    episode: Option<u64>,
    /// (log time, row) of the newest frame: a transition's state is the previous one's
    /// next state.
    last: Option<(u64, u32)>,
    next_row: u32,
    error: Option<FeatureError>,
}

impl Builder<'_> {
    fn row_of(&mut self, obs: &Observation) -> u32 {
        if let Some((t, row)) = self.last
            && t == obs.log_time
        {
            return row;
        }
        let row = self.next_row;
        self.next_row += 1;
        // Frames get rows in log order within an episode: the tracker sees them so.
        if let Some(r) = self.risk.as_mut() {
            self.risks.push(r.row(&obs.map, obs.log_time));
        }
        self.queue.push(obs.clone());
        self.last = Some((obs.log_time, row));
        row
    }

    fn push(&mut self, t: Transition, progress: &mut dyn FnMut(u64)) -> Result<(), FeatureError> {
        if self.episode != Some(t.episode) {
            self.episode = Some(t.episode);
            self.risk = self.featurizer.risk_state();
        }
        let obs = self.row_of(&t.obs);
        let next = if t.terminal {
            obs
        } else {
            self.row_of(&t.next)
        };
        self.writer.push_record(&Record {
            obs,
            next,
            action: t.action as f32,
            reward: t.reward as f32,
            episode: t.episode as u32,
            terminal: t.terminal,
        })?;
        if self.queue.len() >= BATCH {
            self.flush(progress)?;
        }
        Ok(())
    }

    fn flush(&mut self, progress: &mut dyn FnMut(u64)) -> Result<(), FeatureError> {
        if self.queue.is_empty() {
            return Ok(());
        }
        let frames: Vec<Frame<'_>> = self
            .queue
            .iter()
            .enumerate()
            .map(|(i, o)| Frame {
                risk: self.risks.get(i).map_or(&[], |r| &r[..]),
                ..Frame::from(o)
            })
            .collect();
        let rows = self
            .featurizer
            .rows(&frames)
            .map_err(FeatureError::Encoder)?;
        for row in rows.chunks_exact(self.featurizer.dim()) {
            self.writer.push_row(row)?;
        }
        progress(self.queue.len() as u64);
        self.queue.clear();
        self.risks.clear();
        Ok(())
    }
}
