//! The pure rules of METHOD.md section 3: each risk factor, the sigmoid and the decision.

use super::blobs::{Blob, Scene};
use crate::config::Risk;

/// The assessment of one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Assessment {
    /// F_p, pedestrian presence.
    pub pedestrian: f64,
    /// F_c, zebra crossing presence.
    pub crossing: f64,
    /// F_h, pedestrian history.
    pub history: f64,
    /// F_t = F_p + F_c + F_h.
    pub total: f64,
    /// P_t.
    pub probability: f64,
    /// c_t.
    pub unsafe_: bool,
    /// The crossing counted as occluded (F_c at its medium level).
    pub occluded: bool,
    /// The blobs found, for the distance estimate.
    pub blobs: Vec<Blob>,
}

/// F_p: none without blobs; per blob high on the road, low on the sidewalk; the highest.
pub fn pedestrian_factor(blobs: &[Blob], r: &Risk) -> f64 {
    blobs
        .iter()
        .map(|b| {
            if b.on_road() {
                r.level_high
            } else {
                r.level_low
            }
        })
        .fold(r.level_none, f64::max)
}

/// F_c: none below `min_crossing_pixels`; occluded (medium) when vehicles cover at least
/// `occlusion_fraction` of the image, clear (low) otherwise.
pub fn crossing_factor(scene: &Scene, r: &Risk) -> f64 {
    if scene.crossing_pixels < r.min_crossing_pixels {
        r.level_none
    } else if occluded(scene, r) {
        r.level_medium
    } else {
        r.level_low
    }
}

/// A crossing in view with vehicles covering at least `occlusion_fraction` of the image.
pub fn occluded(scene: &Scene, r: &Risk) -> bool {
    scene.crossing_pixels >= r.min_crossing_pixels
        && f64::from(scene.vehicle_pixels) >= r.occlusion_fraction * f64::from(scene.total_pixels)
}

/// F_h from the memory bank (bit i = m_i): medium when m0 = 0 and any of m1..m_k is 1.
pub fn history_factor(bank: u64, lookback: u32, r: &Risk) -> f64 {
    let window = ((1u64 << lookback) - 1) << 1;
    if bank & 1 == 0 && bank & window != 0 {
        r.level_medium
    } else {
        r.level_none
    }
}

/// P_t = 1 / (1 + exp(-k (F_t - F0))).
pub fn probability(total: f64, r: &Risk) -> f64 {
    1.0 / (1.0 + (-r.sigmoid_gain * (total - r.sigmoid_offset)).exp())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn blob(on_road: bool) -> Blob {
        Blob {
            pixels: 20,
            top: 0,
            bottom: 9,
            left: 0,
            right: 1,
            road_below: u32::from(on_road) * 5,
            sidewalk_below: u32::from(!on_road) * 5,
            crossing_below: 0,
            at_bottom_edge: false,
        }
    }

    #[test]
    fn pedestrian_levels() {
        let r = Risk::default();
        assert_eq!(pedestrian_factor(&[], &r), 0.0);
        assert_eq!(pedestrian_factor(&[blob(false)], &r), 0.1);
        assert_eq!(pedestrian_factor(&[blob(true)], &r), 1.0);
        assert_eq!(pedestrian_factor(&[blob(false), blob(true)], &r), 1.0);
        // A tie in the band is not "more road": sidewalk.
        let mut tie = blob(true);
        tie.sidewalk_below = tie.road_below;
        assert_eq!(pedestrian_factor(&[tie], &r), 0.1);
    }

    #[test]
    fn crossing_levels() {
        let r = Risk::default();
        let scene = |crossing, vehicle| Scene {
            blobs: vec![],
            crossing_pixels: crossing,
            vehicle_pixels: vehicle,
            total_pixels: 224 * 224,
        };
        assert_eq!(crossing_factor(&scene(49, 50_000), &r), 0.0);
        assert_eq!(crossing_factor(&scene(50, 0), &r), 0.1);
        // 5% of 50176 pixels is 2508.8: 2508 is clear, 2509 occluded.
        assert_eq!(crossing_factor(&scene(50, 2508), &r), 0.1);
        assert_eq!(crossing_factor(&scene(50, 2509), &r), 0.5);
    }

    #[test]
    fn history_lookback() {
        let r = Risk::default();
        assert_eq!(history_factor(0b10, 1, &r), 0.5); // seen last frame, gone now
        assert_eq!(history_factor(0b11, 1, &r), 0.0); // still seen
        assert_eq!(history_factor(0b100, 1, &r), 0.0); // two frames ago: beyond k = 1
        assert_eq!(history_factor(0b100, 2, &r), 0.5);
        assert_eq!(history_factor(0, 9, &r), 0.0);
    }

    #[test]
    fn sigmoid_threshold() {
        let r = Risk::default();
        let unsafe_at = |f: f64| probability(f, &r) > r.threshold;
        assert!((probability(0.75, &r) - 0.5).abs() < 1e-12);
        assert!(unsafe_at(1.0)); // a pedestrian on the road alone
        assert!(unsafe_at(0.5 + 0.5)); // two medium factors
        assert!(!unsafe_at(0.5)); // one medium factor alone
        assert!(!unsafe_at(0.5 + 0.1 + 0.1));
        assert!(!unsafe_at(0.8)); // still below the threshold of about 0.933
        // P = psi exactly at F0 + ln(psi / (1 - psi)) / k: strictly greater is unsafe.
        let edge = 0.75 + (3.0f64).ln() / 6.0;
        assert!(!unsafe_at(edge - 1e-9));
        assert!(unsafe_at(edge + 1e-9));
    }
}
