//! The labeller's own risk state as policy inputs (`fit --risk-features`; beyond the
//! paper, whose policy reads the encoded frame and the speed only).
//!
//! c_t is what the reward's safety term hangs on, and the encoder's code says little
//! about a pedestrian's few hundred pixels (README, "Features"), so a policy that must
//! infer c_t from the code alone learns it from few episodes. Here harl's risk tracker
//! runs on the frame's semantic map, the frames of an episode in order, exactly as the
//! labeller runs it, and its assessment joins the row: c_t, P_t, F_p, F_c, F_h and the
//! nearness `1 / (1 + d / 10 m)` of the closest pedestrian's pinhole distance (0 with
//! none in view). Then where the pedestrians are across the ego's path, which d_t does
//! not say (in busy scenes someone is nearly always on the road, c_t nearly always on):
//! the nearness of the closest pedestrian whose blob reaches into a corridor straight
//! ahead, for corridors 1.5 m (the car and a margin), 3 m and 4.5 m either side of the
//! camera's axis. A blob's lateral extent is its columns' offsets from the image centre
//! times its pinhole depth over the focal length; this assumes square pixels in the map
//! and a camera looking along the lane (both hold for harl's simulator). Last, where a
//! pedestrian is going: the nearness of the closest one in the 1.5 m corridor or whose
//! sideways motion brings it there within 2 s. Its sideways offset is compared with
//! that of the pedestrian nearest to it in the frame at least 0.25 s earlier (within
//! 1.5 m sideways and 4 m in depth); the offset does not change as the ego drives
//! straight on, so what changes is the pedestrian's own motion.
//!
//! The tracker is causal (it reads the frame and earlier ones), so the collision test
//! runs the same tracker on the maps the policy sees, started afresh with each episode;
//! training starts one afresh at each episode's first frame.
//!
//! The tracker runs with one of the labeller's methods ([`RiskFeatures`]) or with the
//! `[risk]` table of a harl configuration file, so that the rows can carry exactly the
//! c_t the logs were labelled with ([`RiskInputs`]).

use harl::Config;
use harl::config::Risk;
use harl::map::ClassMap;
use harl::risk::RiskTracker;
use sha2::Digest;

/// Floats the risk state adds to a row.
pub const DIM: usize = 6 + CORRIDORS_M.len() + 1;

/// The rows' layout and meaning, part of the feature cache's key and of a policy's
/// configuration: bumped when either changes.
pub const VERSION: u32 = 3;

/// Half-widths of the corridors ahead whose closest pedestrian's nearness joins the row, m.
pub const CORRIDORS_M: [f64; 3] = [1.5, 3.0, 4.5];

/// Sideways motion is measured over at least this long, s.
const MOTION_BASE_S: f64 = 0.25;

/// A pedestrian entering the path within this long counts as in it, s.
const ENTERING_S: f64 = 2.0;

/// Slower sideways motion than this is standing still, m/s.
const STILL_MPS: f64 = 0.3;

/// An earlier pedestrian is the same one only within this far sideways, m, and in
/// depth, m.
const MATCH_SIDEWAYS_M: f64 = 1.5;
const MATCH_DEPTH_M: f64 = 4.0;

/// Earlier frames are kept this long, s.
const PAST_S: f64 = 1.0;

/// A pedestrian seen in a frame: pinhole depth and sideways extent, m.
#[derive(Debug, Clone, Copy)]
struct Seen {
    depth: f64,
    lo: f64,
    hi: f64,
}

impl Seen {
    fn centre(&self) -> f64 {
        (self.lo + self.hi) / 2.0
    }

    /// Sideways gap to the corridor of half-width `half`, 0 inside it.
    fn gap(&self, half: f64) -> f64 {
        if self.lo >= half {
            self.lo - half
        } else if self.hi <= -half {
            -half - self.hi
        } else {
            0.0
        }
    }
}

/// Distance at which the nearness is one half, m.
const NEAR_M: f64 = 10.0;

/// Which of the labeller's risk methods gives the inputs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RiskFeatures {
    /// The paper's factors (harl's default configuration).
    Paper,
    /// The motion-aware factors (`harl config --preset motion`).
    Motion,
}

impl RiskFeatures {
    /// The name, as the flag spells it.
    pub fn name(self) -> &'static str {
        match self {
            Self::Paper => "paper",
            Self::Motion => "motion",
        }
    }

    /// This method's risk settings.
    fn settings(self) -> Risk {
        harl::Config::preset(match self {
            Self::Paper => harl::config::Preset::Paper,
            Self::Motion => harl::config::Preset::Motion,
        })
        .risk
    }
}

/// The `[risk]` table of a harl configuration file, as a policy keeps it.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RiskFile {
    /// The file's name, for messages.
    pub name: String,
    /// Its risk settings.
    pub risk: Risk,
}

/// The settings of the tracker whose floats join the rows.
#[derive(Debug, Clone, PartialEq)]
pub enum RiskInputs {
    /// One of the labeller's methods.
    Preset(RiskFeatures),
    /// The `[risk]` table of a configuration file (`harl label --config FILE`).
    File(Box<RiskFile>),
}

impl RiskInputs {
    /// `paper`, `motion`, or the path of a harl configuration file whose `[risk]` table
    /// the tracker runs with (the flag's value parser).
    pub fn parse(value: &str) -> Result<Self, String> {
        if let Some(k) = [RiskFeatures::Paper, RiskFeatures::Motion]
            .into_iter()
            .find(|k| k.name() == value)
        {
            return Ok(Self::Preset(k));
        }
        let path = std::path::Path::new(value);
        if !path.is_file() {
            return Err(format!(
                "expected paper, motion or a harl configuration file, found {value:?} (no such file)"
            ));
        }
        let config = Config::from_file(path).map_err(|e| e.to_string())?;
        Ok(Self::File(Box::new(RiskFile {
            name: path
                .file_name()
                .map_or_else(|| value.to_string(), |n| n.to_string_lossy().into_owned()),
            risk: config.risk,
        })))
    }

    /// A policy's inputs from its saved config fields.
    pub fn from_saved(preset: Option<RiskFeatures>, file: Option<&RiskFile>) -> Option<Self> {
        match file {
            Some(f) => Some(Self::File(Box::new(f.clone()))),
            None => preset.map(Self::Preset),
        }
    }

    /// The method's name or the file's.
    pub fn name(&self) -> &str {
        match self {
            Self::Preset(k) => k.name(),
            Self::File(f) => &f.name,
        }
    }

    /// The method, when the inputs are one (what a policy's `risk_features` holds).
    pub fn preset(&self) -> Option<RiskFeatures> {
        match self {
            Self::Preset(k) => Some(*k),
            Self::File(_) => None,
        }
    }

    /// The file's table, when the inputs come from one (a policy's `risk_config`).
    pub fn file(&self) -> Option<&RiskFile> {
        match self {
            Self::Preset(_) => None,
            Self::File(f) => Some(f),
        }
    }

    /// The tracker's settings.
    pub fn settings(&self) -> Risk {
        match self {
            Self::Preset(k) => k.settings(),
            Self::File(f) => f.risk.clone(),
        }
    }

    /// What the feature cache's key holds of the inputs: a hash of the tracker's
    /// settings, so that a file with a preset's table shares the preset's rows, and an
    /// edited file, or a preset whose defaults changed, gets new ones.
    pub fn cache_key(&self) -> String {
        let text = toml::to_string(&self.settings()).unwrap_or_default();
        let digest = sha2::Sha256::digest(text.as_bytes());
        format!("sha256:{}", harl::config::hex(&digest))
    }
}

/// One episode's risk tracker.
pub struct RiskState {
    tracker: RiskTracker,
    size: usize,
    focal_px: f64,
    height_m: f64,
    /// Earlier frames' times and pedestrians, oldest first, the last [`PAST_S`].
    past: std::collections::VecDeque<(f64, Vec<Seen>)>,
}

impl RiskState {
    /// A tracker for a new episode: `harl` gives the classes, camera and distance,
    /// `inputs` the risk settings.
    pub fn new(inputs: &RiskInputs, harl: &Config) -> Self {
        let mut config = harl.clone();
        config.risk = inputs.settings();
        let size = config.classes.map_size as usize;
        let focal_px = harl::distance::focal_at_map(
            config.camera.focal_length_px,
            config.camera.image_height_px,
            size,
        );
        let mut tracker = RiskTracker::new(&config);
        tracker.set_focal_px(focal_px);
        Self {
            tracker,
            size,
            focal_px,
            height_m: config.distance.pedestrian_height_m,
            past: std::collections::VecDeque::new(),
        }
    }

    /// The next frame of the episode (its map and log time): its [`DIM`] floats.
    pub fn row(&mut self, map: &[u8], t_ns: u64) -> [f32; DIM] {
        let n = self.size;
        let map = ClassMap::resized(n, n, n, map, n);
        let t = t_ns as f64 * 1e-9;
        let a = self.tracker.update_at(&map, t);
        let nearness =
            harl::distance::estimate(&a.blobs, self.height_m, self.focal_px).map_or(0.0, near);
        let mut row = [0.0; DIM];
        row[..6].copy_from_slice(&[
            f32::from(u8::from(a.unsafe_)),
            a.probability as f32,
            a.pedestrian as f32,
            a.crossing as f32,
            a.history as f32,
            nearness as f32,
        ]);
        let centre = (n as f64 - 1.0) / 2.0;
        let seen: Vec<Seen> = a
            .blobs
            .iter()
            .map(|b| {
                let depth = harl::distance::pinhole(self.height_m, self.focal_px, b.height());
                let metres = |col: f64| (col - centre) * depth / self.focal_px;
                // The blob's columns span [left - 0.5, right + 0.5] around their centres.
                Seen {
                    depth,
                    lo: metres(f64::from(b.left) - 0.5),
                    hi: metres(f64::from(b.right) + 0.5),
                }
            })
            .collect();
        let closest = |keep: &dyn Fn(&Seen) -> bool| {
            seen.iter()
                .filter(|s| keep(s))
                .map(|s| s.depth)
                .reduce(f64::min)
                .map_or(0.0, near) as f32
        };
        for (slot, half) in row[6..6 + CORRIDORS_M.len()].iter_mut().zip(CORRIDORS_M) {
            *slot = closest(&|s| s.gap(half) == 0.0);
        }
        let before = self
            .past
            .iter()
            .rev()
            .find(|(tp, _)| t - tp >= MOTION_BASE_S);
        let path = CORRIDORS_M[0];
        row[DIM - 1] = closest(&|s| {
            if s.gap(path) == 0.0 {
                return true;
            }
            let Some((tp, earlier)) = before else {
                return false;
            };
            let x = s.centre();
            earlier
                .iter()
                .filter(|e| {
                    (e.centre() - x).abs() < MATCH_SIDEWAYS_M
                        && (e.depth - s.depth).abs() < MATCH_DEPTH_M
                })
                .min_by(|a, b| (a.centre() - x).abs().total_cmp(&(b.centre() - x).abs()))
                .is_some_and(|e| {
                    let closing = (e.centre().abs() - x.abs()) / (t - tp);
                    closing > STILL_MPS && s.gap(path) / closing < ENTERING_S
                })
        });
        self.past.push_back((t, seen));
        while self.past.front().is_some_and(|(tp, _)| t - tp > PAST_S) {
            self.past.pop_front();
        }
        row
    }
}

/// `1 / (1 + d / NEAR_M)`: 1 at the camera, one half at [`NEAR_M`], towards 0 far off.
fn near(d: f64) -> f64 {
    1.0 / (1.0 + d.max(0.0) / NEAR_M)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A map of road with a pedestrian standing on it, `h` rows tall, feet at row 180.
    fn road_with_pedestrian(h: usize) -> Vec<u8> {
        road_with_pedestrian_at(h, 110)
    }

    /// The same, its four columns starting at `left`.
    fn road_with_pedestrian_at(h: usize, left: usize) -> Vec<u8> {
        let size = 224;
        let mut m = vec![1u8; size * size];
        for y in 180 - h..180 {
            for x in left..left + 4 {
                m[y * size + x] = 12;
            }
        }
        m
    }

    #[test]
    fn the_corridors_say_how_far_across_the_path_a_pedestrian_is() {
        let harl = Config::default();
        let row = |left| {
            RiskState::new(&RiskInputs::Preset(RiskFeatures::Paper), &harl)
                .row(&road_with_pedestrian_at(40, left), 0)
        };
        // 40 px tall at f = 112 px: 4.76 m deep, 4.25 cm a column.
        let ahead = row(110);
        let nearness = ahead[5];
        assert!(nearness > 0.6, "{ahead:?}");
        assert_eq!(
            ahead[6..9],
            [nearness; 3],
            "straight ahead: in every corridor"
        );
        // Columns 180-183: 2.89 to 3.06 m to the side.
        let aside = row(180);
        assert_eq!(aside[5], nearness, "as near as the one ahead");
        assert_eq!(aside[6..9], [0.0, nearness, nearness], "{aside:?}");
        // Columns 200-203: 3.76 m and more.
        assert_eq!(row(200)[6..9], [0.0, 0.0, nearness]);
        // On the left, mirrored: columns 40-43 end 2.89 m left of the axis.
        assert_eq!(row(40)[6..9], [0.0, nearness, nearness]);
        // Nobody in view: no corridor holds anyone.
        let empty = RiskState::new(&RiskInputs::Preset(RiskFeatures::Paper), &harl)
            .row(&vec![1u8; 224 * 224], 0);
        assert_eq!(empty[6..], [0.0; 4]);
        // In the path: in it already.
        assert_eq!(ahead[9], nearness);
    }

    #[test]
    fn a_pedestrian_heading_for_the_path_counts_as_in_it_and_one_standing_still_does_not() {
        let harl = Config::default();
        // Two frames 0.3 s apart of a pedestrian 4.76 m deep, its columns at `from`,
        // then at `to`: the second frame's last float.
        let entering = |from, to, dt_ns: u64| {
            let mut s = RiskState::new(&RiskInputs::Preset(RiskFeatures::Paper), &harl);
            let first = s.row(&road_with_pedestrian_at(40, from), 1_000_000_000);
            assert_eq!(first[9], 0.0, "nothing to compare the first frame with");
            s.row(&road_with_pedestrian_at(40, to), 1_000_000_000 + dt_ns)
        };
        // From 2.98 m to 2.55 m off the axis in 0.3 s: 1.4 m/s, at the 1.5 m corridor in
        // 0.7 s.
        let walking_in = entering(180, 170, 300_000_000);
        assert!(walking_in[9] > 0.6, "{walking_in:?}");
        assert_eq!(walking_in[6], 0.0, "not in the path yet");
        assert_eq!(walking_in[9], walking_in[5]);
        // The same from the left.
        assert_eq!(entering(40, 50, 300_000_000)[9], walking_in[9]);
        // Standing, walking away, or measured over too short a time: not entering.
        assert_eq!(entering(170, 170, 300_000_000)[9], 0.0);
        assert_eq!(entering(170, 180, 300_000_000)[9], 0.0);
        assert_eq!(entering(180, 170, 100_000_000)[9], 0.0);
        // Too slow to reach the path within 2 s: 0.43 m/s with 1.9 m to go.
        assert_eq!(entering(195, 192, 300_000_000)[9], 0.0);
    }

    #[test]
    fn a_pedestrian_on_the_road_sets_c_t_and_its_nearness() {
        let harl = Config::default();
        let mut s = RiskState::new(&RiskInputs::Preset(RiskFeatures::Paper), &harl);
        let empty = vec![1u8; 224 * 224];
        let row = s.row(&empty, 0);
        assert_eq!(row[0], 0.0, "nobody in view: {row:?}");
        assert_eq!(row[5], 0.0);
        let near = s.row(&road_with_pedestrian(40), 100_000_000);
        assert_eq!(near[0], 1.0, "on the road: {near:?}");
        assert!(near[2] > 0.0, "F_p: {near:?}");
        let mut t = RiskState::new(&RiskInputs::Preset(RiskFeatures::Paper), &harl);
        let far = t.row(&road_with_pedestrian(8), 0);
        assert!(
            far[5] > 0.0 && far[5] < near[5],
            "a smaller blob is further: {far:?} against {near:?}"
        );
    }

    /// A harl configuration file in the system's temporary directory.
    fn config_file(name: &str, text: &str) -> std::path::PathBuf {
        let dir = std::env::temp_dir().join(format!("harl-train-risk-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("temp dir");
        let path = dir.join(name);
        std::fs::write(&path, text).expect("config written");
        path
    }

    #[test]
    fn a_configuration_files_risk_table_drives_the_tracker() {
        let harl = Config::default();
        let strict = config_file("strict.toml", "[risk]\nmin_blob_pixels = 1000\n");
        let inputs = RiskInputs::parse(strict.to_str().expect("utf-8")).expect("parses");
        assert_eq!(inputs.name(), "strict.toml");
        assert_eq!(inputs.preset(), None);
        assert_eq!(inputs.settings().min_blob_pixels, 1000);
        // The 160-pixel pedestrian is one for the paper's method, not for the file's.
        let map = road_with_pedestrian(40);
        let paper = RiskState::new(&RiskInputs::Preset(RiskFeatures::Paper), &harl).row(&map, 0);
        let file = RiskState::new(&inputs, &harl).row(&map, 0);
        assert_eq!(
            (paper[0], file[0]),
            (1.0, 0.0),
            "{paper:?} against {file:?}"
        );

        // The cache key follows the table, not the file's name.
        let same = config_file("same.toml", "[risk]\nmin_blob_pixels = 1000\n");
        let other = config_file("other.toml", "[risk]\nmin_blob_pixels = 999\n");
        let key = |p: &std::path::Path| {
            RiskInputs::parse(p.to_str().expect("utf-8"))
                .expect("parses")
                .cache_key()
        };
        assert_eq!(key(&strict), key(&same));
        assert_ne!(key(&strict), key(&other));
        let paper = RiskInputs::Preset(RiskFeatures::Paper).cache_key();
        assert_ne!(key(&strict), paper);
        // A file holding the paper's table is the paper's method.
        assert_eq!(key(&config_file("paper.toml", "[risk]\n")), paper);
        assert_ne!(RiskInputs::Preset(RiskFeatures::Motion).cache_key(), paper);
    }

    #[test]
    fn a_value_that_is_neither_a_method_nor_a_configuration_is_refused() {
        let missing = RiskInputs::parse("no-such-method").expect_err("refused");
        assert!(
            missing.contains("expected paper, motion or a harl configuration file"),
            "{missing}"
        );
        let bad = config_file("bad.toml", "[risk]\nthreshold = \"high\"\n");
        let err = RiskInputs::parse(bad.to_str().expect("utf-8")).expect_err("refused");
        assert!(err.contains("bad.toml"), "{err}");
        assert!(matches!(
            RiskInputs::parse("motion"),
            Ok(RiskInputs::Preset(RiskFeatures::Motion))
        ));
    }
}
