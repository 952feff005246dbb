//! The labeller's own risk state as policy inputs (`fit --risk-features`; beyond the
//! paper, whose policy reads the encoded frame and the speed only).
//!
//! c_t is what the reward's safety term hangs on, and the encoder's code says little
//! about a pedestrian's few hundred pixels (README, "Features"), so a policy that must
//! infer c_t from the code alone learns it from few episodes. Here harl's risk tracker
//! runs on the frame's semantic map, the frames of an episode in order, exactly as the
//! labeller runs it, and its assessment joins the row: c_t, P_t, F_p, F_c, F_h and the
//! nearness `1 / (1 + d / 10 m)` of the closest pedestrian's pinhole distance (0 with
//! none in view). The tracker is causal (it reads the frame and earlier ones), so the
//! collision test runs the same tracker on the maps the policy sees, started afresh
//! with each episode; training starts one afresh at each episode's first frame.

use harl::Config;
use harl::map::ClassMap;
use harl::risk::RiskTracker;

/// Floats the risk state adds to a row.
pub const DIM: usize = 6;

/// The rows' layout and meaning, part of the feature cache's key: bumped when either
/// changes.
pub const VERSION: u32 = 1;

/// Distance at which the nearness is one half, m.
const NEAR_M: f64 = 10.0;

/// Which of the labeller's risk methods gives the inputs.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize, clap::ValueEnum,
)]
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

    /// `harl` (classes, camera, distance) with this method's risk settings.
    fn config(self, harl: &Config) -> Config {
        let mut c = harl.clone();
        let preset = harl::Config::preset(match self {
            Self::Paper => harl::config::Preset::Paper,
            Self::Motion => harl::config::Preset::Motion,
        });
        c.risk = preset.risk;
        c
    }
}

/// One episode's risk tracker.
pub struct RiskState {
    tracker: RiskTracker,
    size: usize,
    focal_px: f64,
    height_m: f64,
}

impl RiskState {
    /// A tracker for a new episode.
    pub fn new(kind: RiskFeatures, harl: &Config) -> Self {
        let config = kind.config(harl);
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
        }
    }

    /// The next frame of the episode (its map and log time): its [`DIM`] floats.
    pub fn row(&mut self, map: &[u8], t_ns: u64) -> [f32; DIM] {
        let n = self.size;
        let map = ClassMap::resized(n, n, n, map, n);
        let a = self.tracker.update_at(&map, t_ns as f64 * 1e-9);
        let nearness = harl::distance::estimate(&a.blobs, self.height_m, self.focal_px)
            .map_or(0.0, |d| 1.0 / (1.0 + d.max(0.0) / NEAR_M));
        [
            f32::from(u8::from(a.unsafe_)),
            a.probability as f32,
            a.pedestrian as f32,
            a.crossing as f32,
            a.history as f32,
            nearness as f32,
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A map of road with a pedestrian standing on it, `h` rows tall, feet at row 180.
    fn road_with_pedestrian(h: usize) -> Vec<u8> {
        let size = 224;
        let mut m = vec![1u8; size * size];
        for y in 180 - h..180 {
            for x in 110..114 {
                m[y * size + x] = 12;
            }
        }
        m
    }

    #[test]
    fn a_pedestrian_on_the_road_sets_c_t_and_its_nearness() {
        let harl = Config::default();
        let mut s = RiskState::new(RiskFeatures::Paper, &harl);
        let empty = vec![1u8; 224 * 224];
        let row = s.row(&empty, 0);
        assert_eq!(row[0], 0.0, "nobody in view: {row:?}");
        assert_eq!(row[5], 0.0);
        let near = s.row(&road_with_pedestrian(40), 100_000_000);
        assert_eq!(near[0], 1.0, "on the road: {near:?}");
        assert!(near[2] > 0.0, "F_p: {near:?}");
        let mut t = RiskState::new(RiskFeatures::Paper, &harl);
        let far = t.row(&road_with_pedestrian(8), 0);
        assert!(
            far[5] > 0.0 && far[5] < near[5],
            "a smaller blob is further: {far:?} against {near:?}"
        );
    }
}
