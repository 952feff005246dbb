//! Motion-aware risk, beyond the paper (opt-in: `[risk.motion] enabled = true`, printed by
//! `harl config --preset motion`; README "Motion-aware risk").
//!
//! The paper's factors look at where a pedestrian blob is in the image. This module puts
//! each blob on the ground (a pinhole camera at `camera_height_m`, looking level), follows
//! it from frame to frame, and asks what the method's users ask:
//! - is the pedestrian on the carriageway, judged at its feet (the map's class just
//!   under them, or how far along that row the road begins), not in a band of rows
//!   below, which at close range reaches the road from the sidewalk by perspective;
//! - is it nearer than `ahead_m` (farther ones do not need yielding yet);
//! - does it head for the road: its lateral gap to the road edge, followed over frames,
//!   closes fast enough to reach the road within `horizon_s`;
//! - are its feet hidden by a vehicle that stands on the road (it may stand in the lane
//!   in front of it), unless its head, put at a person's height, places it beyond the
//!   kerb behind a parked one;
//! - is a crossing occluded: crossing pixels next to vehicle pixels within `ahead_m`,
//!   the place an unseen pedestrian steps out from;
//! - did a pedestrian vanish next to a vehicle: it keeps its risk for as long as it
//!   could still be there: the occluder's width at its last lateral speed (at least
//!   `hidden_speed_mps`), plus `memory_margin_s`, at most `memory_max_s`.
//!
//! The three factors keep their names and levels: F_p from the visible pedestrians, F_c
//! from an occluded crossing ahead, F_h from the pedestrians remembered behind an
//! occluder; F_t and the decision are METHOD.md's.

use serde::{Deserialize, Serialize};

use super::blobs::{Blob, ClassGroups, Scene};
use crate::map::ClassMap;

/// The constants of the motion-aware risk (`[risk.motion]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Motion {
    /// Use the motion-aware factors instead of the paper's.
    pub enabled: bool,
    /// Camera height above the road, m (harl's simulator: 2.4), for distances on the
    /// ground plane from image rows (the camera is taken to look level).
    pub camera_height_m: f64,
    /// Pedestrians and occluded crossings farther ahead than this count low, m.
    pub ahead_m: f64,
    /// A foot centre inside the road edge, or outside it by at most this, counts as on the
    /// road, m (negative: at least that far inside).
    pub road_margin_m: f64,
    /// A pedestrian closing on the road edge that reaches it within this counts as on
    /// the road, s.
    pub horizon_s: f64,
    /// Slowest closing speed that counts as heading for the road, m/s.
    pub min_approach_mps: f64,
    /// Largest jump between frames of one pedestrian's ground position, m (plus 3 m/s
    /// times the time between frames).
    pub match_gate_m: f64,
    /// Vehicle pixels this close to a blob or a crossing pixel make it "next to" one.
    pub occluder_gap_px: u32,
    /// An occluded crossing nearer than this is F_c high (farther, medium), m.
    pub occluded_crossing_m: f64,
    /// Lateral speed assumed for a pedestrian that vanished standing, m/s.
    pub hidden_speed_mps: f64,
    /// Added to the time a vanished pedestrian could still be behind its occluder, s.
    pub memory_margin_s: f64,
    /// At most this long a vanished pedestrian is remembered, s.
    pub memory_max_s: f64,
    /// After a pedestrian was seen leaving the road (on it, then off it and walking
    /// away), an occluded crossing counts medium, not high, for this long, s: whoever it
    /// hid has come out.
    pub cleared_s: f64,
    /// Pedestrian blobs of at least this many pixels count (the paper's
    /// `risk.min_blob_pixels` applies when the motion factors are off): one mostly hidden
    /// behind a vehicle shows fewer pixels than the paper's 12.
    pub min_blob_pixels: u32,
    /// A pedestrian whose feet a vehicle on the road hides is put at the distance its
    /// head's top row gives (a pedestrian of `distance.pedestrian_height_m`); when that
    /// is at least this far beyond the road edge the vehicle stands by, it is on the
    /// sidewalk behind a parked vehicle, not on the road, m.
    pub beyond_kerb_m: f64,
}

impl Default for Motion {
    fn default() -> Self {
        Self {
            enabled: false,
            camera_height_m: 2.4,
            ahead_m: 35.0,
            road_margin_m: 0.0,
            horizon_s: 0.0,
            min_approach_mps: 0.4,
            match_gate_m: 1.5,
            occluder_gap_px: 2,
            occluded_crossing_m: 35.0,
            hidden_speed_mps: 1.0,
            memory_margin_s: 0.5,
            memory_max_s: 6.0,
            cleared_s: 8.0,
            min_blob_pixels: 6,
            beyond_kerb_m: 0.5,
        }
    }
}

/// How far along the road from an occluded crossing a pedestrian leaving the road counts
/// as having come from it, m (a crossing's width and a half).
const CROSSING_REACH_M: f64 = 6.0;

/// How far off the road a pedestrian that was on it must be to have left it, m.
const LEFT_ROAD_M: f64 = 1.0;

/// Where a blob stands, put on the ground.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Placed {
    /// Distance ahead of the camera, m.
    pub ahead_m: f64,
    /// Lateral position, m (right positive).
    pub lateral_m: f64,
    /// Lateral gap from the foot centre to the road edge, m: positive outside the road,
    /// negative inside it (infinite when no road is on that row).
    pub off_road_m: f64,
    /// The feet are hidden by a vehicle standing on the road.
    pub behind_vehicle: bool,
    /// A vehicle is next to the blob (it can walk behind it).
    pub by_vehicle: bool,
    /// Width of that vehicle along the row at the blob's feet, m.
    pub vehicle_width_m: f64,
}

/// The ground model of one map: focal length and principal point in map pixels.
#[derive(Debug, Clone, Copy)]
struct Ground {
    f: f64,
    c: f64,
    h: f64,
    /// A pedestrian's height, m.
    person: f64,
}

impl Ground {
    /// Distance of the ground seen at the lower edge of `row`; none above the horizon.
    fn ahead(&self, row: usize) -> Option<f64> {
        let below = row as f64 + 0.5 - self.c;
        (below > 0.5).then(|| self.f * self.h / below)
    }

    /// How far apart two placements are against a gate of `gate` metres: at most 1
    /// within it. `rows` widens the gate by that many image rows' worth of ground at
    /// their distance: far off, one row spans metres, and the lowest row of a partly
    /// hidden pedestrian jumps; a row's error moves the lateral place in proportion.
    fn separation(&self, a: &Placed, b: &Placed, gate: f64, rows: f64) -> f64 {
        let d = a.ahead_m.max(b.ahead_m);
        let widen = rows * d * d / (self.f * self.h);
        let side = a.lateral_m.abs().max(b.lateral_m.abs()) / d;
        let ahead = (a.ahead_m - b.ahead_m) / (gate + widen);
        let lateral = (a.lateral_m - b.lateral_m) / (gate + widen * side);
        ahead.hypot(lateral)
    }

    /// Distance of a pedestrian whose head's top is on `row`; none at or above the
    /// horizon of that height.
    fn head_ahead(&self, row: usize) -> Option<f64> {
        let below = row as f64 + 0.5 - self.c;
        (below > 0.5 && self.h > self.person).then(|| self.f * (self.h - self.person) / below)
    }

    fn metres(&self, px: f64, ahead: f64) -> f64 {
        px * ahead / self.f
    }
}

fn class_at(map: &ClassMap, x: usize, y: usize) -> u8 {
    map.data[y * map.size + x]
}

/// Puts a blob on the ground, or none when its feet are above the horizon.
fn place(map: &ClassMap, groups: &ClassGroups, g: &Ground, b: &Blob, m: &Motion) -> Option<Placed> {
    let gap = m.occluder_gap_px;
    let n = map.size;
    let (left, right, bottom) = (b.left as usize, b.right as usize, b.bottom as usize);
    // A blob cut by the image's side has its feet judged at the edge column.
    let mid = if left == 0 {
        0
    } else if right + 1 >= n {
        n - 1
    } else {
        (left + right) / 2
    };
    let near_vehicle = |x0: usize, x1: usize, y0: usize, y1: usize| {
        let gap = gap as usize;
        let (x0, x1) = (x0.saturating_sub(gap), (x1 + gap).min(n - 1));
        let (y0, y1) = (y0.saturating_sub(gap), (y1 + gap).min(n - 1));
        (y0..=y1).any(|y| (x0..=x1).any(|x| groups.is_vehicle(class_at(map, x, y))))
    };
    let by_vehicle = near_vehicle(left, right, b.top as usize, bottom);
    // One pixel along a row, toward the image's centre or away from it.
    let inward = (mid as f64) < g.c;
    let step = |x: usize, toward_centre: bool| -> Option<usize> {
        if toward_centre == inward {
            (x + 1 < n).then_some(x + 1)
        } else {
            x.checked_sub(1)
        }
    };
    if b.at_bottom_edge || bottom + 1 >= n {
        let ahead = g.ahead(n - 1)?;
        return Some(Placed {
            ahead_m: ahead,
            lateral_m: g.metres(mid as f64 - g.c, ahead),
            off_road_m: 0.0,
            behind_vehicle: false,
            by_vehicle,
            vehicle_width_m: 0.0,
        });
    }
    let row = bottom + 1;
    let (mut road, mut vehicle, mut other) = (0u32, 0u32, 0u32);
    for x in left..=right {
        let c = class_at(map, x, row);
        if groups.is_road(c) {
            road += 1;
        } else if groups.is_vehicle(c) {
            vehicle += 1;
        } else {
            other += 1;
        }
    }
    // Feet hidden by a vehicle: the vehicle's own ground contact below them gives the
    // distance, and the surface it stands on whether the pedestrian may be on the road.
    if vehicle > road && vehicle >= other {
        let mut y = row;
        while y + 1 < n && groups.is_vehicle(class_at(map, mid, y)) {
            y += 1;
        }
        let ahead = g.ahead(y)?;
        let (mut x0, mut x1) = (mid, mid);
        while x0 > 0 && groups.is_vehicle(class_at(map, x0 - 1, row)) {
            x0 -= 1;
        }
        while x1 + 1 < n && groups.is_vehicle(class_at(map, x1 + 1, row)) {
            x1 += 1;
        }
        // The road edge beyond the vehicle, on its contact row, against where the head
        // puts the pedestrian: a parked vehicle hides the feet of one on the sidewalk.
        let mut edge = Some(mid);
        while let Some(x) = edge {
            let c = class_at(map, x, y);
            if !groups.is_road(c) && !groups.is_vehicle(c) {
                break;
            }
            edge = step(x, false);
        }
        let beyond_kerb = match (edge, g.head_ahead(b.top as usize)) {
            (Some(x), Some(head)) => {
                let kerb = g.metres(x as f64 - g.c, ahead).abs();
                let gap = g.metres(mid as f64 - g.c, head).abs() - kerb;
                (gap >= m.beyond_kerb_m).then_some(gap)
            }
            _ => None,
        };
        let behind_vehicle = groups.is_road(class_at(map, mid, y)) && beyond_kerb.is_none();
        return Some(Placed {
            ahead_m: ahead,
            lateral_m: g.metres(mid as f64 - g.c, ahead),
            // On the road as far as can be told behind a vehicle on it; beyond the kerb
            // by the head's lateral place; not known beside a vehicle off the road.
            off_road_m: match beyond_kerb {
                Some(gap) => gap,
                None if behind_vehicle => 0.0,
                None => f64::INFINITY,
            },
            behind_vehicle,
            by_vehicle: true,
            vehicle_width_m: g.metres((x1 - x0 + 1) as f64, ahead),
        });
    }
    let ahead = g.ahead(row)?;
    // The foot centre against the road edge on the row under the feet (the kerb runs
    // along the road, so its lateral place is the same on neighbouring rows): inside
    // the road by so much (negative), or outside (positive), along the row.
    let walk = |want_road: bool, toward_centre: bool| -> Option<usize> {
        let mut x = mid;
        let mut px = 0;
        loop {
            if groups.is_road(class_at(map, x, row)) == want_road {
                return Some(px);
            }
            x = step(x, toward_centre)?;
            px += 1;
        }
    };
    let off_road_m = if groups.is_road(class_at(map, mid, row)) {
        // Inside: how far outward the road goes on (to the image's side, the whole way).
        -g.metres(walk(false, false).unwrap_or(n) as f64, ahead)
    } else {
        walk(true, true).map_or(f64::INFINITY, |px| g.metres(px as f64, ahead))
    };
    Some(Placed {
        ahead_m: ahead,
        lateral_m: g.metres(mid as f64 - g.c, ahead),
        off_road_m,
        behind_vehicle: false,
        by_vehicle,
        vehicle_width_m: 0.0,
    })
}

/// The nearest occluded crossing: a crossing pixel with a vehicle pixel within
/// `gap` along its row; its distance ahead.
fn occluded_crossing(map: &ClassMap, groups: &ClassGroups, g: &Ground, gap: u32) -> Option<f64> {
    let n = map.size;
    let gap = gap as usize;
    for y in (0..n).rev() {
        let row = &map.data[y * n..(y + 1) * n];
        let mut last_vehicle: Option<usize> = None;
        let mut last_crossing: Option<usize> = None;
        for (x, &c) in row.iter().enumerate() {
            if groups.is_vehicle(c) {
                if last_crossing.is_some_and(|lc| x - lc <= gap + 1) {
                    return g.ahead(y);
                }
                last_vehicle = Some(x);
            } else if groups.is_crossing(c) {
                if last_vehicle.is_some_and(|lv| x - lv <= gap + 1) {
                    return g.ahead(y);
                }
                last_crossing = Some(x);
            }
        }
    }
    None
}

/// One pedestrian followed over frames.
#[derive(Debug, Clone)]
struct Track {
    at: Placed,
    /// When it was last seen, s.
    seen_s: f64,
    /// Closing speed on the road edge (positive toward it), m/s, smoothed.
    approach_mps: f64,
    /// Lateral speed, m/s, smoothed.
    lateral_mps: f64,
    /// Seen in this frame.
    matched: bool,
    /// Has been seen on the road.
    was_on_road: bool,
    /// Was first seen where the occluder of the crossing ahead hides pedestrians: on the
    /// road or next to a vehicle, within reach of the occluded crossing.
    emerged: bool,
    /// Until when a vanished one is remembered (behind an occluder), s.
    remember_until_s: f64,
}

/// What the motion-aware tracker decided for one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MotionFactors {
    /// F_p: visible pedestrians.
    pub pedestrian: f64,
    /// F_c: an occluded crossing ahead.
    pub crossing: f64,
    /// F_h: pedestrians remembered behind an occluder.
    pub history: f64,
    /// Whether the crossing ahead counts as occluded.
    pub occluded: bool,
}

/// The motion-aware state of one log.
#[derive(Debug, Clone)]
pub struct MotionTracker {
    m: Motion,
    /// A pedestrian's height, m (`distance.pedestrian_height_m`).
    person_m: f64,
    tracks: Vec<Track>,
    last_s: Option<f64>,
    /// When a pedestrian was last seen leaving the road, s.
    cleared_at_s: Option<f64>,
}

impl MotionTracker {
    /// A tracker that has seen nothing.
    pub fn new(m: &Motion, pedestrian_height_m: f64) -> Self {
        Self {
            m: m.clone(),
            person_m: pedestrian_height_m,
            tracks: Vec::new(),
            last_s: None,
            cleared_at_s: None,
        }
    }

    /// The factors of the frame at `t_s` seconds, given its scene.
    pub fn update(
        &mut self,
        map: &ClassMap,
        groups: &ClassGroups,
        scene: &Scene,
        focal_px: f64,
        levels: [f64; 4],
        t_s: f64,
    ) -> MotionFactors {
        let [none, low, medium, high] = levels;
        let m = &self.m;
        let g = Ground {
            f: focal_px,
            c: (map.size as f64 - 1.0) / 2.0,
            h: m.camera_height_m,
            person: self.person_m,
        };
        let dt = self.last_s.map_or(0.1, |l| (t_s - l).clamp(1e-3, 1.0));
        self.last_s = Some(t_s);
        let placed: Vec<Placed> = scene
            .blobs
            .iter()
            .filter_map(|b| place(map, groups, &g, b, m))
            .collect();

        let occluded = occluded_crossing(map, groups, &g, m.occluder_gap_px);
        // Associate: each blob with the nearest unmatched track within the gate.
        for t in &mut self.tracks {
            t.matched = false;
        }
        let gate = m.match_gate_m + 3.0 * dt;
        let mut pedestrian = if placed.is_empty() { none } else { low };
        for p in &placed {
            let best = self
                .tracks
                .iter_mut()
                .filter(|t| !t.matched)
                .map(|t| (g.separation(&t.at, p, gate, 0.0), t))
                .filter(|(d, _)| *d <= 1.0)
                .min_by(|a, b| a.0.total_cmp(&b.0));
            let on_road_now = p.off_road_m <= m.road_margin_m || p.behind_vehicle;
            // Whether it has been on the road, for the crossing's clearing: seen there,
            // not merely with its feet behind a vehicle.
            let seen_on_road = on_road_now && !p.behind_vehicle;
            let at_the_crossing =
                occluded.is_some_and(|d| (d - p.ahead_m).abs() <= CROSSING_REACH_M);
            let approach = match best {
                Some((_, t)) => {
                    let since = (t_s - t.seen_s).max(1e-3);
                    let closing = if t.at.off_road_m.is_finite() && p.off_road_m.is_finite() {
                        (t.at.off_road_m - p.off_road_m) / since
                    } else {
                        0.0
                    };
                    t.approach_mps = 0.5 * t.approach_mps + 0.5 * closing;
                    t.lateral_mps =
                        0.5 * t.lateral_mps + 0.5 * (p.lateral_m - t.at.lateral_m) / since;
                    if t.emerged
                        && t.was_on_road
                        && p.off_road_m >= LEFT_ROAD_M
                        && t.approach_mps < 0.0
                        && at_the_crossing
                    {
                        self.cleared_at_s = Some(t_s);
                    }
                    t.was_on_road |= seen_on_road;
                    t.at = *p;
                    t.seen_s = t_s;
                    t.matched = true;
                    t.approach_mps
                }
                None => {
                    let emerged = (on_road_now || p.by_vehicle) && at_the_crossing;
                    self.tracks.push(Track {
                        at: *p,
                        seen_s: t_s,
                        approach_mps: 0.0,
                        lateral_mps: 0.0,
                        matched: true,
                        was_on_road: seen_on_road,
                        emerged,
                        remember_until_s: t_s,
                    });
                    0.0
                }
            };
            tracing::trace!(
                "motion {t_s:.3} ahead {:.2} lat {:.2} off {:.2} behind {} by {} approach {approach:.2} occluded {occluded:?}",
                p.ahead_m,
                p.lateral_m,
                p.off_road_m,
                p.behind_vehicle,
                p.by_vehicle
            );
            if p.ahead_m > m.ahead_m {
                continue;
            }
            let heading_in = approach >= m.min_approach_mps
                && p.off_road_m - m.road_margin_m <= approach * m.horizon_s;
            if on_road_now || heading_in {
                pedestrian = high;
            }
        }

        // Vanished ones: remembered while they could still be behind the vehicle they
        // were next to; forgotten at once otherwise.
        let mut history = none;
        self.tracks.retain_mut(|t| {
            if t.matched {
                let speed = t.lateral_mps.abs().max(m.hidden_speed_mps);
                let hidden_for = if t.at.vehicle_width_m > 0.0 {
                    t.at.vehicle_width_m / speed
                } else {
                    // Next to a vehicle whose width at its feet is not known: a car's.
                    2.0 / speed
                };
                t.remember_until_s = t_s + (hidden_for + m.memory_margin_s).min(m.memory_max_s);
                return true;
            }
            let keep = t.at.by_vehicle && t_s <= t.remember_until_s;
            // A blob in view where it was is the same pedestrian, seen in parts or at
            // another row: nothing is hidden.
            let in_view = || {
                placed
                    .iter()
                    .any(|p| g.separation(&t.at, p, 2.0 * gate, 2.0) <= 1.0)
            };
            if keep && t.at.ahead_m <= m.ahead_m && !in_view() {
                let near_road = t.at.off_road_m <= m.road_margin_m + 2.0 || t.at.behind_vehicle;
                history = history.max(if near_road { high } else { medium });
            }
            keep
        });

        let cleared = self.cleared_at_s.is_some_and(|c| t_s - c <= m.cleared_s);
        let crossing = match occluded {
            Some(d) if d <= m.occluded_crossing_m && !cleared => high,
            Some(_) => medium,
            None if scene.crossing_pixels > 0 => low,
            None => none,
        };
        tracing::trace!(
            "motion-frame {t_s:.3} P {pedestrian} C {crossing} H {history} occluded {occluded:?} cleared {cleared}"
        );
        MotionFactors {
            pedestrian,
            crossing,
            history,
            occluded: occluded.is_some(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Config;
    use crate::risk::RiskTracker;

    const ROAD: u8 = 1;
    const SIDEWALK: u8 = 2;
    const PEDESTRIAN: u8 = 12;
    const CROSSING: u8 = 27;
    const VEHICLE: u8 = 15;

    fn motion_config() -> Config {
        let mut c = Config::preset(crate::config::Preset::Motion);
        c.risk.motion.enabled = true;
        c
    }

    /// Road in columns 60..164, sidewalk outside, below the horizon (rows 112..).
    fn street() -> ClassMap {
        let mut m = ClassMap::filled(224, 0);
        m.paint(0, 112, 224, 112, SIDEWALK);
        m.paint(60, 112, 104, 112, ROAD);
        m
    }

    /// A pedestrian 6 px wide, `h` tall, feet on row `feet`, from column `x`.
    fn with_pedestrian(mut m: ClassMap, x: usize, feet: usize, h: usize) -> ClassMap {
        m.paint(x, feet + 1 - h, 6, h, PEDESTRIAN);
        m
    }

    #[test]
    fn a_pedestrian_counts_high_by_where_its_feet_are() {
        let c = motion_config();
        // Feet on the road 20 m ahead (row 111.5 + 112 * 2.4 / 20 = 125).
        let mut t = RiskTracker::new(&c);
        let a = t.update(&with_pedestrian(street(), 100, 125, 10));
        assert_eq!(a.pedestrian, 1.0);
        assert!(a.unsafe_);
        // On the sidewalk beside the road: low.
        let mut t = RiskTracker::new(&c);
        let a = t.update(&with_pedestrian(street(), 30, 125, 10));
        assert_eq!(a.pedestrian, 0.1);
        assert!(!a.unsafe_);
        // On the road but 67 m ahead (row 115.5): beyond ahead_m, low.
        let mut t = RiskTracker::new(&c);
        let a = t.update(&with_pedestrian(street(), 100, 115, 4));
        assert_eq!(a.pedestrian, 0.1);
    }

    #[test]
    fn a_close_pedestrian_on_the_kerb_is_not_on_the_road() {
        // Near the camera the paper's band of rows under a sidewalk pedestrian reaches the
        // road (perspective); its feet are on the sidewalk, 2 px from the road's edge.
        let mut m = ClassMap::filled(224, 0);
        m.paint(0, 112, 224, 112, SIDEWALK);
        for y in 112..224 {
            // The kerb line runs toward the image's lower left corner.
            let edge = 60usize.saturating_sub(y - 112);
            m.paint(edge, y, 164 - edge, 1, ROAD);
        }
        let m = with_pedestrian(m, 17, 150, 30);
        let paper = RiskTracker::new(&Config::default()).update(&m);
        assert_eq!(paper.pedestrian, 1.0, "the paper's band reaches the road");
        let motion = RiskTracker::new(&motion_config()).update(&m);
        assert_eq!(motion.pedestrian, 0.1, "its feet are on the sidewalk");
    }

    #[test]
    fn an_occluded_crossing_ahead_is_high_and_a_far_one_medium() {
        let c = motion_config();
        let crossing_with_van = |top: usize| {
            let mut m = street();
            m.paint(60, top, 104, 4, CROSSING);
            m.paint(120, top - 6, 20, 10, VEHICLE);
            m
        };
        // Crossing rows 126..130: about 17 m ahead.
        let a = RiskTracker::new(&c).update(&crossing_with_van(126));
        assert_eq!(a.crossing, 1.0);
        assert!(a.occluded && a.unsafe_);
        // Rows 114..118: about 40 m ahead, farther than occluded_crossing_m.
        let a = RiskTracker::new(&c).update(&crossing_with_van(114));
        assert_eq!(a.crossing, 0.5);
        // Without the van: a clear crossing, low.
        let mut m = street();
        m.paint(60, 126, 104, 4, CROSSING);
        let a = RiskTracker::new(&c).update(&m);
        assert_eq!((a.crossing, a.occluded), (0.1, false));
    }

    #[test]
    fn a_pedestrian_that_vanished_behind_a_vehicle_is_remembered_for_a_while() {
        let c = motion_config();
        let mut van = street();
        van.paint(100, 110, 30, 20, VEHICLE); // ground contact row 129: about 15 m
        let mut t = RiskTracker::new(&c);
        // Standing on the road beside the van, then gone behind it.
        let beside = with_pedestrian(van.clone(), 94, 129, 14);
        assert_eq!(t.update_at(&beside, 0.0).pedestrian, 1.0);
        assert_eq!(t.update_at(&beside, 0.1).pedestrian, 1.0);
        let gone = t.update_at(&van, 0.2);
        assert_eq!((gone.pedestrian, gone.history), (0.0, 1.0));
        assert!(gone.unsafe_);
        // Its feet were in view, so the van's width there is not known: a car's 2 m at
        // hidden_speed_mps (1 m/s), plus the 0.5 s margin; forgotten after that.
        assert_eq!(t.update_at(&van, 2.5).history, 1.0);
        assert_eq!(t.update_at(&van, 2.7).history, 0.0);
        // One that vanished away from any vehicle is forgotten at once.
        let mut t = RiskTracker::new(&c);
        t.update_at(&with_pedestrian(street(), 30, 125, 10), 0.0);
        assert_eq!(t.update_at(&street(), 0.1).history, 0.0);
    }

    #[test]
    fn a_pedestrian_mostly_hidden_still_counts() {
        // Eight pixels on the road 20 m ahead: fewer than the paper's 12.
        let m = with_pedestrian(street(), 100, 125, 4);
        let m = {
            let mut m = m;
            m.paint(102, 122, 4, 4, ROAD); // keep a column pair: 2 x 4 pixels
            m
        };
        assert_eq!(
            RiskTracker::new(&motion_config()).update(&m).pedestrian,
            1.0
        );
        assert_eq!(
            RiskTracker::new(&Config::default()).update(&m).pedestrian,
            0.0
        );
    }

    #[test]
    fn feet_behind_a_parked_vehicle_are_judged_by_the_head() {
        // A car parked against the right kerb (column 164), its ground contact on row
        // 129 (about 15 m); a pedestrian's head above its roof, top row 115 (a person of
        // 1.7 m about 19.6 m ahead), its feet hidden.
        let parked = |x: usize| {
            let mut m = street();
            m.paint(140, 117, 24, 12, VEHICLE);
            m.paint(x, 115, 6, 2, PEDESTRIAN);
            m
        };
        let c = motion_config();
        // Column 158: about 8.1 m to the side, beyond the kerb's 7.0 m: the sidewalk.
        let a = RiskTracker::new(&c).update(&parked(155));
        assert_eq!((a.pedestrian, a.unsafe_), (0.1, false));
        // Column 142: about 5.3 m to the side, inside the road: it may stand there.
        let a = RiskTracker::new(&c).update(&parked(139));
        assert_eq!((a.pedestrian, a.unsafe_), (1.0, true));
    }

    #[test]
    fn a_far_pedestrian_whose_lowest_row_jumps_leaves_no_memory() {
        // Next to a vehicle on the sidewalk about 30 m ahead, then two rows higher (38 m):
        // one row spans about 5 m of ground there, so it is the same pedestrian.
        let by_van = |x: usize, feet: usize| {
            let mut m = street();
            m.paint(36, 114, 5, 8, VEHICLE);
            m.paint(x, feet - 3, 4, 4, PEDESTRIAN);
            m
        };
        let c = motion_config();
        let mut t = RiskTracker::new(&c);
        assert_eq!(t.update_at(&by_van(31, 120), 0.0).history, 0.0);
        assert_eq!(t.update_at(&by_van(31, 118), 0.1).history, 0.0);
        // A pedestrian much nearer (9 m) is another one: the first counts as hidden
        // behind the vehicle it stood by.
        let mut t = RiskTracker::new(&c);
        t.update_at(&by_van(31, 120), 0.0);
        assert_eq!(t.update_at(&by_van(31, 140), 0.1).history, 0.5);
    }

    #[test]
    fn only_a_pedestrian_that_came_out_from_the_occluder_clears_the_crossing() {
        // A crossing about 15 m ahead with a van on it (occluded); a pedestrian walks
        // along the crossing's rows, 10 px (about 1.5 m) a frame.
        let scene = |x: usize| {
            let mut m = street();
            m.paint(60, 126, 104, 5, CROSSING);
            m.paint(120, 118, 20, 13, VEHICLE);
            with_pedestrian(m, x, 127, 4)
        };
        let walk = |xs: &[usize]| {
            let mut t = RiskTracker::new(&motion_config());
            let mut last = None;
            for (i, &x) in xs.iter().enumerate() {
                last = Some(t.update_at(&scene(x), 0.1 * i as f64));
            }
            last.unwrap()
        };
        // Out from beside the van (on the road next to it), over the road and off it
        // onto the left sidewalk: whoever the van hid has come out.
        let a = walk(&[113, 103, 93, 83, 73, 63, 53, 43]);
        assert!(a.occluded);
        assert_eq!(a.crossing, 0.5);
        // A passer-by from the left sidewalk onto the road and back: the van may still
        // hide someone.
        let a = walk(&[43, 53, 63, 73, 63, 53, 43]);
        assert!(a.occluded);
        assert_eq!(a.crossing, 1.0);
    }

    #[test]
    fn off_by_default_and_on_in_the_preset() {
        assert!(!Config::default().risk.motion.enabled);
        let text = Config::preset(crate::config::Preset::Motion).to_toml();
        let c = Config::from_toml(&text, "preset").unwrap();
        assert!(c.risk.motion.enabled);
        assert_eq!(
            c.risk.motion,
            Motion {
                enabled: true,
                ..Motion::default()
            }
        );
    }
}
