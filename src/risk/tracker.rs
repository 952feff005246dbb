//! The risk tracker: a small state machine over frames in log-time order, holding the
//! pedestrian memory bank M = [m0..m_{n-1}] of one log. No I/O.

use super::blobs::{BlobFinder, ClassGroups};
use super::factors::{self, Assessment};
use super::motion::MotionTracker;
use crate::config::Config;
use crate::map::ClassMap;

/// Decides c_t frame by frame. One tracker per log; feed it every frame that has a map,
/// in log-time order.
#[derive(Debug)]
pub struct RiskTracker {
    risk: crate::config::Risk,
    groups: ClassGroups,
    finder: BlobFinder,
    /// Bit i is m_i; starts empty.
    bank: u64,
    mask: u64,
    /// The motion-aware factors, when `[risk.motion]` enables them.
    motion: Option<MotionTracker>,
    /// The focal length at the map's resolution (for the motion-aware ground model), when
    /// the log's calibration gave one; else the configuration's camera.
    focal_px: Option<f64>,
    camera: crate::config::Camera,
    /// The time of the last frame given without one, s.
    clock_s: f64,
}

impl RiskTracker {
    /// A tracker with an empty memory bank.
    pub fn new(config: &Config) -> Self {
        let len = config.risk.history_length;
        Self {
            risk: config.risk.clone(),
            groups: ClassGroups::new(&config.classes),
            finder: BlobFinder::default(),
            bank: 0,
            mask: if len >= 64 {
                u64::MAX
            } else {
                (1u64 << len) - 1
            },
            motion: config.risk.motion.enabled.then(|| {
                MotionTracker::new(&config.risk.motion, config.distance.pedestrian_height_m)
            }),
            focal_px: None,
            camera: config.camera.clone(),
            clock_s: 0.0,
        }
    }

    /// Sets the focal length (fy at the map's resolution) the motion-aware factors use
    /// (the log's calibration, when it has one).
    pub fn set_focal_px(&mut self, focal_px: f64) {
        self.focal_px = Some(focal_px);
    }

    /// The smallest pedestrian blob that counts: the motion factors' own, else the
    /// paper's.
    fn min_blob_pixels(&self) -> u32 {
        match self.motion {
            Some(_) => self.risk.motion.min_blob_pixels,
            None => self.risk.min_blob_pixels,
        }
    }

    /// The memory bank, bit i = m_i.
    pub fn bank(&self) -> u64 {
        self.bank
    }

    /// Assesses the next frame's map and shifts the memory bank; frames taken 0.1 s
    /// apart (the motion-aware factors need times: [`RiskTracker::update_at`]).
    pub fn update(&mut self, map: &ClassMap) -> Assessment {
        self.clock_s += 0.1;
        self.update_at(map, self.clock_s)
    }

    /// Assesses the frame at `t_s` seconds (log time).
    pub fn update_at(&mut self, map: &ClassMap, t_s: f64) -> Assessment {
        let r = &self.risk;
        let scene = self.finder.scan(
            map,
            &self.groups,
            self.min_blob_pixels(),
            r.surface_probe_rows,
        );
        let seen = !scene.blobs.is_empty();
        self.bank = ((self.bank << 1) | u64::from(seen)) & self.mask;
        let (pedestrian, crossing, history, occluded) = match &mut self.motion {
            Some(m) => {
                let f = m.update(
                    map,
                    &self.groups,
                    &scene,
                    self.focal_px.unwrap_or_else(|| {
                        crate::distance::focal_at_map(
                            self.camera.focal_length_px,
                            self.camera.image_height_px,
                            map.size,
                        )
                    }),
                    [r.level_none, r.level_low, r.level_medium, r.level_high],
                    t_s,
                );
                (f.pedestrian, f.crossing, f.history, f.occluded)
            }
            None => (
                factors::pedestrian_factor(&scene.blobs, r),
                factors::crossing_factor(&scene, r),
                factors::history_factor(self.bank, r.history_lookback, r),
                factors::occluded(&scene, r),
            ),
        };
        let total = pedestrian + crossing + history;
        let probability = factors::probability(total, r);
        Assessment {
            pedestrian,
            crossing,
            history,
            total,
            probability,
            unsafe_: probability > r.threshold,
            occluded,
            blobs: scene.blobs,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn with_pedestrian(on_road: bool) -> ClassMap {
        let mut m = ClassMap::filled(224, if on_road { 1 } else { 2 });
        let data = m.data.make_mut();
        for y in 100..120 {
            for x in 50..56 {
                data[y * 224 + x] = 12;
            }
        }
        m
    }

    #[test]
    fn history_fires_once_after_the_pedestrian_vanishes() {
        let mut t = RiskTracker::new(&Config::default());
        let empty = ClassMap::filled(224, 1);
        assert_eq!(t.update(&empty).history, 0.0); // bank starts empty
        let a = t.update(&with_pedestrian(true));
        assert!(a.unsafe_ && a.pedestrian == 1.0 && a.history == 0.0);
        let a = t.update(&empty);
        assert_eq!((a.pedestrian, a.history), (0.0, 0.5));
        assert!(!a.unsafe_, "one medium factor alone is safe");
        assert_eq!(
            t.update(&empty).history,
            0.0,
            "lookback 1: only the previous frame"
        );
    }

    #[test]
    fn longer_lookback_remembers_longer() {
        let mut c = Config::default();
        c.risk.history_lookback = 3;
        let mut t = RiskTracker::new(&c);
        let empty = ClassMap::filled(224, 1);
        t.update(&with_pedestrian(false));
        for _ in 0..3 {
            assert_eq!(t.update(&empty).history, 0.5);
        }
        assert_eq!(t.update(&empty).history, 0.0);
    }

    #[test]
    fn bank_shifts_and_is_bounded() {
        let mut t = RiskTracker::new(&Config::default());
        for _ in 0..12 {
            t.update(&with_pedestrian(false));
        }
        assert_eq!(t.bank(), (1 << 10) - 1);
        t.update(&ClassMap::filled(224, 1));
        assert_eq!(t.bank(), ((1 << 10) - 1) & !1);
    }

    #[test]
    fn occluded_crossing_and_vanished_pedestrian_are_unsafe() {
        let mut t = RiskTracker::new(&Config::default());
        let mut occluded = ClassMap::filled(224, 1);
        for y in 150..160 {
            for x in 0..224 {
                occluded.data.make_mut()[y * 224 + x] = 27;
            }
        }
        for y in 60..100 {
            for x in 100..170 {
                occluded.data.make_mut()[y * 224 + x] = 15; // 2800 px > 5%
            }
        }
        let a = t.update(&occluded);
        assert_eq!((a.crossing, a.unsafe_), (0.5, false));
        let mut with_ped = occluded.clone();
        for y in 100..120 {
            for x in 20..26 {
                with_ped.data.make_mut()[y * 224 + x] = 12;
            }
        }
        t.update(&with_ped);
        let a = t.update(&occluded);
        assert_eq!((a.crossing, a.history), (0.5, 0.5));
        assert!(a.unsafe_);
    }
}
