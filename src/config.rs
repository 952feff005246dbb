//! Configuration as data: one serde tree holding every constant of METHOD.md and every
//! topic of INTERFACE.md, defaults in one place ([`Config::default`]), printed by
//! `harl config`, validated by [`Config::validate`] before any work starts.

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

/// A configuration error: the key and what is wrong with it. Exit status 2.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("{path}: cannot read configuration: {source}")]
    Read {
        /// The configuration file.
        path: String,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The TOML is malformed or names an unknown key.
    #[error("{path}: {message}")]
    Parse {
        /// The configuration file.
        path: String,
        /// The parser's message, naming the key.
        message: String,
    },
    /// A value is out of its allowed range.
    #[error("configuration: `{key}` {expected}, found {found}")]
    Invalid {
        /// Dotted key, for example `risk.sigmoid_gain`.
        key: &'static str,
        /// What the key must be.
        expected: String,
        /// The value found.
        found: String,
    },
}

/// The whole configuration of a labelling run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    /// Input and output channel topics.
    pub topics: Topics,
    /// Field paths of the scalar inputs.
    pub fields: Fields,
    /// Time alignment of the channels to camera frames.
    pub align: Align,
    /// Camera geometry used when the log has no calibration.
    pub camera: Camera,
    /// Class taxonomy and the class groups the risk tracker sees.
    pub classes: Classes,
    /// Risk factors and the decision (METHOD.md section 3).
    pub risk: Risk,
    /// Pedestrian distance (METHOD.md section 4).
    pub distance: Distance,
    /// Reward weights (METHOD.md section 5).
    pub reward: Reward,
    /// Spatial attention weights for the trainer (METHOD.md section 6).
    pub attention: Attention,
    /// The segmentation model's input contract (used with `--model`).
    pub model: Model,
    /// How the output log is written.
    pub output: Output,
    /// What `harl quality` counts as a frame that needs yielding.
    pub quality: crate::quality::Definition,
}

/// Channel topics (INTERFACE.md).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Topics {
    /// Camera frames: foxglove.CompressedImage or foxglove.RawImage.
    pub camera: String,
    /// Ground-truth semantic maps (optional channel).
    pub semantic: String,
    /// foxglove.CameraCalibration (optional channel).
    pub calibration: String,
    /// Ego speed.
    pub speed: String,
    /// Longitudinal acceleration.
    pub acceleration: String,
    /// Action taken (optional channel).
    pub action: String,
    /// Collision events (optional channel).
    pub collision: String,
    /// Measured pedestrian distance (optional channel).
    pub distance: String,
    /// Output: the reward labels.
    pub reward: String,
    /// Output: the semantic maps, when asked for.
    pub semantic_out: String,
    /// Output: the image annotations (`--annotate`).
    pub annotations_out: String,
}

impl Default for Topics {
    fn default() -> Self {
        Self {
            camera: "/camera/image".into(),
            semantic: "/camera/semantic".into(),
            calibration: "/camera/calibration".into(),
            speed: "/vehicle/speed".into(),
            acceleration: "/imu".into(),
            action: "/vehicle/control".into(),
            collision: "/sim/collision".into(),
            distance: "/sim/pedestrian_distance".into(),
            reward: "/harl/reward".into(),
            semantic_out: "/harl/semantic".into(),
            annotations_out: "/harl/annotations".into(),
        }
    }
}

/// Dotted field paths into the scalar channels' messages (protobuf or JSON).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Fields {
    /// Speed in m/s.
    pub speed: String,
    /// Longitudinal acceleration in m/s^2.
    pub acceleration: String,
    /// Action in [-1, 1].
    pub action: String,
    /// Collision flag (bool).
    pub collision: String,
    /// Distance to the pedestrian in metres.
    pub distance: String,
}

impl Default for Fields {
    fn default() -> Self {
        Self {
            speed: "speed_mps".into(),
            acceleration: "linear_acceleration.x".into(),
            action: "action".into(),
            collision: "collided".into(),
            distance: "distance_m".into(),
        }
    }
}

/// Alignment of the scalar and map channels to camera frames by log_time.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Align {
    /// Messages may arrive this much out of log_time order (seconds).
    pub reorder_window_s: f64,
    /// A speed or acceleration sample further than this from a frame is not used (seconds).
    pub max_sample_gap_s: f64,
    /// Semantic maps, actions, distances and collisions match the frame with the nearest
    /// log_time within this tolerance (seconds).
    pub match_tolerance_s: f64,
    /// dt of a log with a single frame (seconds).
    pub single_frame_dt_s: f64,
}

impl Default for Align {
    fn default() -> Self {
        Self {
            reorder_window_s: 1.0,
            max_sample_gap_s: 0.5,
            match_tolerance_s: 0.05,
            single_frame_dt_s: 0.1,
        }
    }
}

/// Camera geometry for logs without a calibration channel.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Camera {
    /// Vertical focal length fy in pixels, at `image_height_px`.
    pub focal_length_px: f64,
    /// Image height the focal length refers to.
    pub image_height_px: u32,
}

impl Default for Camera {
    fn default() -> Self {
        // A 224-pixel image with a 90 degree field of view: f = 112 / tan(45 deg).
        Self {
            focal_length_px: 112.0,
            image_height_px: 224,
        }
    }
}

/// The class taxonomy and the groups the risk tracker sees (METHOD.md section 2).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Classes {
    /// Number of classes in the taxonomy (ids 0..count).
    pub count: u32,
    /// Every map is brought to map_size x map_size by nearest-neighbour sampling.
    pub map_size: u32,
    /// Pedestrian classes.
    pub pedestrian: Vec<u8>,
    /// Classes that count as road surface.
    pub road_surface: Vec<u8>,
    /// Sidewalk classes.
    pub sidewalk: Vec<u8>,
    /// Zebra crossing classes.
    pub crossing: Vec<u8>,
    /// Vehicle classes.
    pub vehicle: Vec<u8>,
}

impl Default for Classes {
    fn default() -> Self {
        Self {
            count: 28,
            map_size: 224,
            pedestrian: vec![12],
            road_surface: vec![1, 24, 27],
            sidewalk: vec![2],
            crossing: vec![27],
            vehicle: vec![14, 15, 16, 17, 18, 19],
        }
    }
}

/// Risk factors and the safety decision (METHOD.md section 3).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Risk {
    /// Level "none".
    pub level_none: f64,
    /// Level "low".
    pub level_low: f64,
    /// Level "medium".
    pub level_medium: f64,
    /// Level "high".
    pub level_high: f64,
    /// Smallest 8-connected pedestrian component that counts as a pedestrian.
    pub min_blob_pixels: u32,
    /// Rows below a blob inspected for road or sidewalk.
    pub surface_probe_rows: u32,
    /// Fewer crossing pixels than this: no crossing.
    pub min_crossing_pixels: u32,
    /// Vehicle share of the image from which a crossing counts as occluded.
    pub occlusion_fraction: f64,
    /// Cells of the pedestrian memory bank (m0..m_{n-1}).
    pub history_length: u32,
    /// F_h fires when m0 = 0 and any of m1..m_k = 1, k = history_lookback.
    pub history_lookback: u32,
    /// Sigmoid gain k.
    pub sigmoid_gain: f64,
    /// Sigmoid offset F0.
    pub sigmoid_offset: f64,
    /// Threshold psi: c_t = 1 when P_t > psi.
    pub threshold: f64,
    /// The motion-aware factors, beyond the paper (off by default).
    pub motion: crate::risk::Motion,
}

impl Default for Risk {
    fn default() -> Self {
        Self {
            level_none: 0.0,
            level_low: 0.1,
            level_medium: 0.5,
            level_high: 1.0,
            min_blob_pixels: 12,
            surface_probe_rows: 10,
            min_crossing_pixels: 50,
            occlusion_fraction: 0.05,
            history_length: 10,
            history_lookback: 1,
            sigmoid_gain: 6.0,
            sigmoid_offset: 0.75,
            threshold: 0.75,
            motion: crate::risk::Motion::default(),
        }
    }
}

/// A distance in metres, or "none" (METHOD.md section 4, `unseen_hazard_distance_m`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum OptionalMetres {
    /// A distance in metres.
    Metres(f64),
    /// The literal string "none".
    Keyword(NoneKeyword),
}

/// The literal `"none"`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum NoneKeyword {
    /// "none"
    None,
}

impl OptionalMetres {
    /// The distance, if one is set.
    pub fn metres(self) -> Option<f64> {
        match self {
            Self::Metres(m) => Some(m),
            Self::Keyword(NoneKeyword::None) => None,
        }
    }
}

/// Distance to the pedestrian (METHOD.md section 4).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Distance {
    /// H, the assumed pedestrian height in metres.
    pub pedestrian_height_m: f64,
    /// Distance used by the safety term of an unsafe frame with no pedestrian in view.
    pub unseen_hazard_distance_m: OptionalMetres,
}

impl Default for Distance {
    fn default() -> Self {
        Self {
            pedestrian_height_m: 1.7,
            unseen_hazard_distance_m: OptionalMetres::Metres(15.0),
        }
    }
}

/// Reward weights (METHOD.md section 5).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Reward {
    /// zeta: speed-near-pedestrian penalty weight.
    pub zeta: f64,
    /// eta: collision penalty.
    pub eta: f64,
    /// eps: distance offset in metres.
    pub eps: f64,
    /// mu: efficiency weight in s/m.
    pub mu: f64,
    /// xi: smoothness weight.
    pub xi: f64,
}

impl Default for Reward {
    fn default() -> Self {
        Self {
            zeta: 0.1,
            eta: 10.0,
            eps: 1.0,
            mu: 0.05,
            xi: 0.5,
        }
    }
}

/// Spatial attention weights used by the trainer's encoder (METHOD.md section 6).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Attention {
    /// Weight of the pedestrian mask.
    pub w_ped: f64,
    /// Weight of the crossing mask.
    pub w_cross: f64,
    /// Weight of the vehicle mask.
    pub w_veh: f64,
}

impl Default for Attention {
    fn default() -> Self {
        Self {
            w_ped: 1.0,
            w_cross: 0.75,
            w_veh: 0.5,
        }
    }
}

/// The segmentation model's input: grey by luma weights, bilinear resize to
/// `input_size`, x / 255, then (x - mean) / std. Its output has `classes.count` planes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Model {
    /// Side of the square model input in pixels.
    pub input_size: u32,
    /// Mean subtracted after scaling to [0, 1].
    pub mean: f64,
    /// Standard deviation divided by after subtracting the mean.
    pub std: f64,
    /// Luma weights of red, green and blue (ITU-R BT.601 by default).
    pub luma: [f64; 3],
}

impl Default for Model {
    fn default() -> Self {
        Self {
            input_size: 224,
            mean: 0.449,
            std: 0.226,
            luma: [0.299, 0.587, 0.114],
        }
    }
}

/// Chunk compression of the output log.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Compression {
    /// zstd chunks (the MCAP tools' default).
    Zstd,
    /// lz4 chunks.
    Lz4,
    /// Uncompressed chunks.
    None,
}

/// How the output log is written.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Output {
    /// Chunk compression.
    pub compression: Compression,
    /// Compression level (zstd 1..=19; lz4 ignores it).
    pub compression_level: u32,
    /// Target uncompressed chunk size in bytes.
    pub chunk_size: u64,
    /// Copy the input's chunks as stored (their compression kept; harl's channels in
    /// chunks of their own, with the compression above). `false` re-writes every
    /// message into new chunks.
    pub copy_chunks: bool,
    /// The label channel's encoding: `protobuf` (harl.v1.RewardLabel) or `cdr` (the
    /// ROS 2 message harl_msgs/msg/RewardLabel).
    pub label_encoding: crate::label_codec::LabelEncoding,
}

impl Default for Output {
    fn default() -> Self {
        Self {
            compression: Compression::Zstd,
            compression_level: 3,
            chunk_size: 1024 * 1024,
            copy_chunks: true,
            label_encoding: crate::label_codec::LabelEncoding::Protobuf,
        }
    }
}

fn invalid(key: &'static str, expected: &str, found: impl std::fmt::Display) -> ConfigError {
    ConfigError::Invalid {
        key,
        expected: expected.to_string(),
        found: found.to_string(),
    }
}

fn positive(key: &'static str, v: f64) -> Result<(), ConfigError> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(invalid(key, "must be a finite number > 0", v))
    }
}

fn non_negative(key: &'static str, v: f64) -> Result<(), ConfigError> {
    if v.is_finite() && v >= 0.0 {
        Ok(())
    } else {
        Err(invalid(key, "must be a finite number >= 0", v))
    }
}

/// A starting configuration for `harl config --preset`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Preset {
    /// The paper's method with harl's default topics (the default configuration).
    Paper,
    /// The paper's method with the motion-aware risk factors switched on
    /// (`[risk.motion]`, README "Motion-aware risk").
    Motion,
    /// The usual ROS 2 topics and message fields (sensor_msgs Image and CameraInfo,
    /// nav_msgs Odometry, sensor_msgs Imu, std_msgs Float64 and Bool), labels as a ROS 2
    /// message.
    Ros2,
}

impl Config {
    /// The configuration a preset starts from.
    pub fn preset(preset: Preset) -> Self {
        let mut c = Self::default();
        if preset == Preset::Ros2 {
            c.topics.camera = "/camera/image_raw".into();
            c.topics.semantic = "/camera/semantic".into();
            c.topics.calibration = "/camera/camera_info".into();
            c.topics.speed = "/odom".into();
            c.topics.acceleration = "/imu/data".into();
            c.fields.speed = "twist.twist.linear.x".into();
            c.fields.acceleration = "linear_acceleration.x".into();
            c.fields.action = "data".into();
            c.fields.collision = "data".into();
            c.fields.distance = "data".into();
            c.output.label_encoding = crate::label_codec::LabelEncoding::Cdr;
        }
        if preset == Preset::Motion {
            c.risk.motion.enabled = true;
        }
        c
    }

    /// Parses a TOML document (`source` names it in errors) and validates it.
    pub fn from_toml(text: &str, source: &str) -> Result<Self, ConfigError> {
        let config: Config = toml::from_str(text).map_err(|e| ConfigError::Parse {
            path: source.to_string(),
            message: e.to_string().trim_end().replace('\n', " "),
        })?;
        config.validate()?;
        Ok(config)
    }

    /// Reads, parses and validates a configuration file.
    pub fn from_file(path: &std::path::Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.display().to_string(),
            source,
        })?;
        Self::from_toml(&text, &path.display().to_string())
    }

    /// The configuration as TOML, every key present.
    pub fn to_toml(&self) -> String {
        toml::to_string(self).unwrap_or_else(|e| format!("# cannot serialize: {e}\n"))
    }

    /// sha256 of the canonical TOML form, written into the `harl` metadata record.
    pub fn sha256(&self) -> String {
        hex(&Sha256::digest(self.to_toml().as_bytes()))
    }

    /// Checks every value's range; the first offending key is named.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let t = &self.topics;
        for (key, topic) in [
            ("topics.camera", &t.camera),
            ("topics.speed", &t.speed),
            ("topics.acceleration", &t.acceleration),
            ("topics.reward", &t.reward),
            ("topics.semantic_out", &t.semantic_out),
            ("topics.annotations_out", &t.annotations_out),
        ] {
            if topic.is_empty() {
                return Err(invalid(key, "must be a non-empty topic", "\"\""));
            }
        }
        if t.reward == t.semantic_out {
            return Err(invalid(
                "topics.semantic_out",
                "must differ from topics.reward",
                &t.semantic_out,
            ));
        }
        if t.annotations_out == t.reward || t.annotations_out == t.semantic_out {
            return Err(invalid(
                "topics.annotations_out",
                "must differ from topics.reward and topics.semantic_out",
                &t.annotations_out,
            ));
        }
        let f = &self.fields;
        for (key, path) in [
            ("fields.speed", &f.speed),
            ("fields.acceleration", &f.acceleration),
            ("fields.action", &f.action),
            ("fields.collision", &f.collision),
            ("fields.distance", &f.distance),
        ] {
            if path.is_empty() || path.split('.').any(str::is_empty) {
                return Err(invalid(key, "must be a dotted field path like `a.b`", path));
            }
        }
        let a = &self.align;
        non_negative("align.reorder_window_s", a.reorder_window_s)?;
        positive("align.max_sample_gap_s", a.max_sample_gap_s)?;
        non_negative("align.match_tolerance_s", a.match_tolerance_s)?;
        positive("align.single_frame_dt_s", a.single_frame_dt_s)?;
        if a.reorder_window_s > 3600.0 {
            return Err(invalid(
                "align.reorder_window_s",
                "must be at most 3600 s",
                a.reorder_window_s,
            ));
        }
        positive("camera.focal_length_px", self.camera.focal_length_px)?;
        if self.camera.image_height_px == 0 {
            return Err(invalid("camera.image_height_px", "must be > 0", 0));
        }
        let c = &self.classes;
        if !(1..=256).contains(&c.count) {
            return Err(invalid("classes.count", "must be in 1..=256", c.count));
        }
        if !(8..=4096).contains(&c.map_size) {
            return Err(invalid(
                "classes.map_size",
                "must be in 8..=4096",
                c.map_size,
            ));
        }
        for (key, group) in [
            ("classes.pedestrian", &c.pedestrian),
            ("classes.road_surface", &c.road_surface),
            ("classes.sidewalk", &c.sidewalk),
            ("classes.crossing", &c.crossing),
            ("classes.vehicle", &c.vehicle),
        ] {
            if let Some(bad) = group.iter().find(|&&id| u32::from(id) >= c.count) {
                return Err(invalid(
                    key,
                    &format!("must hold class ids below classes.count = {}", c.count),
                    bad,
                ));
            }
        }
        if c.pedestrian.is_empty() {
            return Err(invalid(
                "classes.pedestrian",
                "must name at least one class",
                "[]",
            ));
        }
        let r = &self.risk;
        for (key, v) in [
            ("risk.level_none", r.level_none),
            ("risk.level_low", r.level_low),
            ("risk.level_medium", r.level_medium),
            ("risk.level_high", r.level_high),
        ] {
            non_negative(key, v)?;
        }
        if r.min_blob_pixels == 0 {
            return Err(invalid("risk.min_blob_pixels", "must be >= 1", 0));
        }
        if r.surface_probe_rows == 0 {
            return Err(invalid("risk.surface_probe_rows", "must be >= 1", 0));
        }
        if !(0.0..=1.0).contains(&r.occlusion_fraction) {
            return Err(invalid(
                "risk.occlusion_fraction",
                "must be in [0, 1]",
                r.occlusion_fraction,
            ));
        }
        if !(2..=64).contains(&r.history_length) {
            return Err(invalid(
                "risk.history_length",
                "must be in 2..=64",
                r.history_length,
            ));
        }
        if r.history_lookback == 0 || r.history_lookback >= r.history_length {
            return Err(invalid(
                "risk.history_lookback",
                &format!("must be in 1..={}", r.history_length - 1),
                r.history_lookback,
            ));
        }
        positive("risk.sigmoid_gain", r.sigmoid_gain)?;
        let mo = &r.motion;
        for (key, v) in [
            ("risk.motion.camera_height_m", mo.camera_height_m),
            ("risk.motion.ahead_m", mo.ahead_m),
            ("risk.motion.match_gate_m", mo.match_gate_m),
            ("risk.motion.hidden_speed_mps", mo.hidden_speed_mps),
        ] {
            positive(key, v)?;
        }
        for (key, v) in [
            ("risk.motion.horizon_s", mo.horizon_s),
            ("risk.motion.min_approach_mps", mo.min_approach_mps),
            ("risk.motion.occluded_crossing_m", mo.occluded_crossing_m),
            ("risk.motion.memory_margin_s", mo.memory_margin_s),
            ("risk.motion.memory_max_s", mo.memory_max_s),
            ("risk.motion.cleared_s", mo.cleared_s),
            ("risk.motion.beyond_kerb_m", mo.beyond_kerb_m),
        ] {
            non_negative(key, v)?;
        }
        if mo.min_blob_pixels == 0 {
            return Err(invalid("risk.motion.min_blob_pixels", "must be >= 1", 0));
        }
        if !mo.road_margin_m.is_finite() {
            return Err(invalid(
                "risk.motion.road_margin_m",
                "must be a finite number",
                mo.road_margin_m,
            ));
        }
        if !r.sigmoid_offset.is_finite() {
            return Err(invalid(
                "risk.sigmoid_offset",
                "must be finite",
                r.sigmoid_offset,
            ));
        }
        if !(r.threshold > 0.0 && r.threshold < 1.0) {
            return Err(invalid("risk.threshold", "must be in (0, 1)", r.threshold));
        }
        positive(
            "distance.pedestrian_height_m",
            self.distance.pedestrian_height_m,
        )?;
        if let Some(m) = self.distance.unseen_hazard_distance_m.metres() {
            non_negative("distance.unseen_hazard_distance_m", m)?;
        }
        let w = &self.reward;
        non_negative("reward.zeta", w.zeta)?;
        non_negative("reward.eta", w.eta)?;
        positive("reward.eps", w.eps)?;
        non_negative("reward.mu", w.mu)?;
        non_negative("reward.xi", w.xi)?;
        let at = &self.attention;
        non_negative("attention.w_ped", at.w_ped)?;
        non_negative("attention.w_cross", at.w_cross)?;
        non_negative("attention.w_veh", at.w_veh)?;
        let m = &self.model;
        if !(8..=4096).contains(&m.input_size) {
            return Err(invalid(
                "model.input_size",
                "must be in 8..=4096",
                m.input_size,
            ));
        }
        if !m.mean.is_finite() {
            return Err(invalid("model.mean", "must be finite", m.mean));
        }
        positive("model.std", m.std)?;
        if m.luma.iter().any(|w| !(0.0..=1.0).contains(w))
            || (m.luma.iter().sum::<f64>() - 1.0).abs() > 1e-6
        {
            return Err(invalid(
                "model.luma",
                "must be three weights in [0, 1] summing to 1",
                format!("{:?}", m.luma),
            ));
        }
        if !(1..=19).contains(&self.output.compression_level) {
            return Err(invalid(
                "output.compression_level",
                "must be in 1..=19",
                self.output.compression_level,
            ));
        }
        if !(1024..=(1 << 30)).contains(&self.output.chunk_size) {
            return Err(invalid(
                "output.chunk_size",
                "must be in 1024..=1073741824 bytes",
                self.output.chunk_size,
            ));
        }
        positive("quality.ahead_m", self.quality.ahead_m)?;
        if !(self.quality.horizon_s.is_finite() && self.quality.horizon_s >= 0.0) {
            return Err(invalid(
                "quality.horizon_s",
                "must be a number of seconds, 0 or more",
                self.quality.horizon_s,
            ));
        }
        Ok(())
    }
}

/// Lower-case hex of a byte string.
pub fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_round_trips_through_toml() {
        let text = Config::default().to_toml();
        let back = Config::from_toml(&text, "default").expect("default parses");
        assert_eq!(back, Config::default());
        assert!(text.contains("sigmoid_gain = 6.0"), "{text}");
        assert!(text.contains("unseen_hazard_distance_m = 15.0"), "{text}");
    }

    #[test]
    fn partial_file_overrides_one_key() {
        let c = Config::from_toml("[risk]\nhistory_lookback = 3\n", "t").expect("parses");
        assert_eq!(c.risk.history_lookback, 3);
        assert_eq!(c.risk.sigmoid_gain, 6.0);
    }

    #[test]
    fn unknown_key_is_named() {
        let e = Config::from_toml("[risk]\nsigmoid_gian = 3.0\n", "x.toml").unwrap_err();
        assert!(e.to_string().contains("sigmoid_gian"), "{e}");
    }

    #[test]
    fn out_of_range_value_is_named() {
        let e = Config::from_toml("[risk]\nthreshold = 1.5\n", "x.toml").unwrap_err();
        assert!(e.to_string().contains("risk.threshold"), "{e}");
        let e = Config::from_toml("[risk]\nhistory_lookback = 10\n", "x.toml").unwrap_err();
        assert!(e.to_string().contains("risk.history_lookback"), "{e}");
        let e = Config::from_toml("[classes]\nvehicle = [40]\n", "x.toml").unwrap_err();
        assert!(e.to_string().contains("classes.vehicle"), "{e}");
    }

    #[test]
    fn unseen_hazard_distance_accepts_none() {
        let c = Config::from_toml("[distance]\nunseen_hazard_distance_m = \"none\"\n", "t")
            .expect("parses");
        assert_eq!(c.distance.unseen_hazard_distance_m.metres(), None);
        assert!(
            Config::from_toml("[distance]\nunseen_hazard_distance_m = \"far\"\n", "t").is_err()
        );
    }

    #[test]
    fn paper_road_surface_option() {
        let c = Config::from_toml("[classes]\nroad_surface = [1]\n", "t").expect("parses");
        assert_eq!(c.classes.road_surface, vec![1]);
    }

    #[test]
    fn hash_changes_with_a_constant() {
        let mut c = Config::default();
        let h = c.sha256();
        c.reward.zeta = 0.2;
        assert_ne!(h, c.sha256());
        assert_eq!(h.len(), 64);
    }
}
