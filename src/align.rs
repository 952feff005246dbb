//! Alignment of the input channels to camera frames by log_time.
//!
//! Messages of different channels arrive interleaved and somewhat out of order. The
//! [`Aligner`] keeps each channel's recent samples sorted and releases a frame once the
//! log has moved `reorder_window` past the latest time the frame can depend on, so every
//! sample that arrives at most a window late is seen. Speed and acceleration are
//! interpolated linearly; maps, actions, distances and collisions match the nearest
//! message within `match_tolerance`. Memory holds one window of samples, whatever the
//! log's length.

use std::collections::VecDeque;

use crate::config::Config;
use crate::decode::{CameraFrame, Decoded, Role};
use crate::distance::focal_at_map;
use crate::map::ClassMap;

fn ns(seconds: f64) -> u64 {
    (seconds * 1e9).round() as u64
}

/// A decoded input message with its channel role and log_time.
#[derive(Debug, Clone)]
pub struct Event {
    /// The message's log_time, ns.
    pub log_time: u64,
    /// Its channel's role.
    pub role: Role,
    /// The decoded value.
    pub value: Decoded,
}

/// A camera frame with everything matched to it.
#[derive(Debug, Clone)]
pub struct AlignedFrame {
    /// The frame (its log_time and image).
    pub frame: CameraFrame,
    /// Frame number in log-time order, from 0.
    pub index: u64,
    /// dt_t in seconds.
    pub dt: f64,
    /// The log's own semantic map for this frame, if any.
    pub map: Option<ClassMap>,
    /// v_t, if a sample was within the gap.
    pub speed: Option<f64>,
    /// a_t, if a sample was within the gap.
    pub acceleration: Option<f64>,
    /// The action, if one matched.
    pub action: Option<f64>,
    /// A measured pedestrian distance, if one matched.
    pub distance: Option<f64>,
    /// A collision event matched.
    pub collided: bool,
    /// Vertical focal length at the map's resolution.
    pub focal_px: f64,
}

/// Counts of what the aligner could not use.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct AlignStats {
    /// Frames that arrived after later frames had been released.
    pub late_frames: u64,
}

type Samples<T> = VecDeque<(u64, T)>;

fn insert_sorted<T>(samples: &mut Samples<T>, t: u64, value: T) {
    if samples.back().is_none_or(|(last, _)| *last <= t) {
        samples.push_back((t, value));
    } else {
        let at = samples.partition_point(|(s, _)| *s <= t);
        samples.insert(at, (t, value));
    }
}

/// The value at `t` by linear interpolation between the latest sample at or before `t`
/// and the earliest at or after it, each used only within `gap`; one usable sample gives
/// its own value; none gives `None`.
pub fn interpolate(samples: &Samples<f64>, t: u64, gap: u64) -> Option<f64> {
    let after = samples.partition_point(|(s, _)| *s < t);
    let next = samples.get(after).filter(|(s, _)| s - t <= gap);
    if let Some(&(s, v)) = next
        && s == t
    {
        return Some(v);
    }
    let prev = after
        .checked_sub(1)
        .and_then(|i| samples.get(i))
        .filter(|(s, _)| t - s <= gap);
    match (prev, next) {
        (Some(&(t0, v0)), Some(&(t1, v1))) => {
            let w = (t - t0) as f64 / (t1 - t0) as f64;
            Some(v0 + (v1 - v0) * w)
        }
        (Some(&(_, v)), None) | (None, Some(&(_, v))) => Some(v),
        (None, None) => None,
    }
}

/// Index of the sample nearest to `t` within `tolerance` (the earlier one on a tie).
fn nearest<T>(samples: &Samples<T>, t: u64, tolerance: u64) -> Option<usize> {
    let after = samples.partition_point(|(s, _)| *s < t);
    let candidates = [after.checked_sub(1), Some(after)];
    candidates
        .into_iter()
        .flatten()
        .filter_map(|i| samples.get(i).map(|(s, _)| (i, s.abs_diff(t))))
        .filter(|&(_, d)| d <= tolerance)
        .min_by_key(|&(_, d)| d)
        .map(|(i, _)| i)
}

/// Aligns channels to camera frames; see the module docs.
#[derive(Debug)]
pub struct Aligner {
    window: u64,
    gap: u64,
    tolerance: u64,
    single_dt: f64,
    map_size: usize,
    default_focal: f64,
    frames: Samples<CameraFrame>,
    maps: Samples<ClassMap>,
    speed: Samples<f64>,
    acceleration: Samples<f64>,
    action: Samples<f64>,
    distance: Samples<f64>,
    collision: Samples<f64>,
    calibration: Samples<(f64, u32)>,
    max_seen: u64,
    previous_frame: Option<u64>,
    next_index: u64,
    stats: AlignStats,
}

impl Aligner {
    /// An aligner with the configuration's window, gap and tolerance.
    pub fn new(config: &Config) -> Self {
        let a = &config.align;
        let map_size = config.classes.map_size as usize;
        Self {
            window: ns(a.reorder_window_s),
            gap: ns(a.max_sample_gap_s),
            tolerance: ns(a.match_tolerance_s),
            single_dt: a.single_frame_dt_s,
            map_size,
            default_focal: focal_at_map(
                config.camera.focal_length_px,
                config.camera.image_height_px,
                map_size,
            ),
            frames: VecDeque::new(),
            maps: VecDeque::new(),
            speed: VecDeque::new(),
            acceleration: VecDeque::new(),
            action: VecDeque::new(),
            distance: VecDeque::new(),
            collision: VecDeque::new(),
            calibration: VecDeque::new(),
            max_seen: 0,
            previous_frame: None,
            next_index: 0,
            stats: AlignStats::default(),
        }
    }

    /// What could not be used so far.
    pub fn stats(&self) -> AlignStats {
        self.stats
    }

    /// How far past a frame the log must have moved before the frame is released.
    fn horizon(&self) -> u64 {
        self.window + self.gap.max(self.tolerance)
    }

    /// Adds one event and appends the frames it makes ready to `out`.
    pub fn push(&mut self, event: Event, out: &mut Vec<AlignedFrame>) {
        let t = event.log_time;
        self.max_seen = self.max_seen.max(t);
        match event.value {
            Decoded::Frame(frame) => {
                if self.previous_frame.is_some_and(|p| t < p) {
                    self.stats.late_frames += 1;
                } else {
                    insert_sorted(&mut self.frames, t, frame);
                }
            }
            Decoded::Map(map) => insert_sorted(&mut self.maps, t, map),
            Decoded::Calibration { fy, height } => {
                insert_sorted(&mut self.calibration, t, (fy, height))
            }
            Decoded::Scalar(x) => {
                let samples = match event.role {
                    Role::Speed => &mut self.speed,
                    Role::Acceleration => &mut self.acceleration,
                    Role::Action => &mut self.action,
                    Role::Distance => &mut self.distance,
                    Role::Collision => &mut self.collision,
                    Role::Camera | Role::Semantic | Role::Calibration => return,
                };
                insert_sorted(samples, t, x);
            }
        }
        let horizon = self.horizon();
        while let Some(&(front, _)) = self.frames.front() {
            if front.saturating_add(horizon) > self.max_seen {
                break;
            }
            self.release(out);
        }
        // Samples older than any frame still to come can be dropped, frames or not.
        let watermark = self.max_seen.saturating_sub(horizon);
        let oldest_needed = self
            .frames
            .front()
            .map_or(watermark, |(f, _)| (*f).min(watermark));
        self.prune(oldest_needed);
    }

    /// Releases every frame still held (end of the log).
    pub fn finish(&mut self, out: &mut Vec<AlignedFrame>) {
        while !self.frames.is_empty() {
            self.release(out);
        }
    }

    fn prune(&mut self, frame_time: u64) {
        let keep_from = frame_time.saturating_sub(self.gap.max(self.tolerance));
        fn drop_before<T>(samples: &mut Samples<T>, t: u64) {
            while samples.front().is_some_and(|(s, _)| *s < t) {
                samples.pop_front();
            }
        }
        drop_before(&mut self.maps, keep_from);
        drop_before(&mut self.speed, keep_from);
        drop_before(&mut self.acceleration, keep_from);
        drop_before(&mut self.action, keep_from);
        drop_before(&mut self.distance, keep_from);
        drop_before(&mut self.collision, keep_from);
        // Keep the latest calibration at or before the frame: it stays in force.
        while self.calibration.len() > 1 && self.calibration[1].0 <= frame_time {
            self.calibration.pop_front();
        }
    }

    fn release(&mut self, out: &mut Vec<AlignedFrame>) {
        let Some((t, frame)) = self.frames.pop_front() else {
            return;
        };
        let dt_ns = match (self.previous_frame, self.frames.front()) {
            (Some(p), _) => Some(t - p),
            (None, Some((n, _))) => Some(n - t),
            (None, None) => None,
        };
        let dt = dt_ns.map_or(self.single_dt, |d| d as f64 / 1e9);
        let tol = self.tolerance;
        let map = nearest(&self.maps, t, tol).map(|i| self.maps[i].1.clone());
        let pick = |s: &Samples<f64>| nearest(s, t, tol).map(|i| s[i].1);
        let focal_px = self
            .calibration
            .iter()
            .rev()
            .find(|(s, _)| *s <= t)
            .or(self.calibration.front())
            .map_or(self.default_focal, |&(_, (fy, h))| {
                focal_at_map(fy, h, self.map_size)
            });
        out.push(AlignedFrame {
            frame,
            index: self.next_index,
            dt,
            map,
            speed: interpolate(&self.speed, t, self.gap),
            acceleration: interpolate(&self.acceleration, t, self.gap),
            action: pick(&self.action),
            distance: pick(&self.distance),
            collided: self
                .collision
                .iter()
                .any(|&(s, c)| s.abs_diff(t) <= tol && c != 0.0),
            focal_px,
        });
        self.next_index += 1;
        self.previous_frame = Some(t);
        self.prune(t);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::decode::FrameImage;

    const S: u64 = 1_000_000_000;
    const MS: u64 = 1_000_000;

    fn frame(t: u64) -> Event {
        Event {
            log_time: t,
            role: Role::Camera,
            value: Decoded::Frame(CameraFrame {
                log_time: t,
                image: FrameImage::Compressed {
                    format: "png".into(),
                    data: Default::default(),
                },
            }),
        }
    }

    fn scalar(role: Role, t: u64, x: f64) -> Event {
        Event {
            log_time: t,
            role,
            value: Decoded::Scalar(x),
        }
    }

    fn samples(points: &[(u64, f64)]) -> Samples<f64> {
        points.iter().copied().collect()
    }

    #[test]
    fn interpolation_rules() {
        let s = samples(&[(0, 0.0), (100 * MS, 10.0)]);
        assert_eq!(interpolate(&s, 25 * MS, S / 2), Some(2.5));
        assert_eq!(interpolate(&s, 100 * MS, S / 2), Some(10.0));
        // Only one side within the gap: that sample.
        let s = samples(&[(0, 1.0), (2 * S, 5.0)]);
        assert_eq!(interpolate(&s, 400 * MS, S / 2), Some(1.0));
        assert_eq!(interpolate(&s, 1_600 * MS, S / 2), Some(5.0));
        // Neither side within 0.5 s: none.
        assert_eq!(interpolate(&s, S, S / 2), None);
        assert_eq!(interpolate(&samples(&[]), S, S / 2), None);
        // Exactly at the gap still counts.
        assert_eq!(interpolate(&samples(&[(0, 3.0)]), S / 2, S / 2), Some(3.0));
    }

    #[test]
    fn out_of_order_samples_within_the_window_are_used() {
        let mut a = Aligner::new(&Config::default());
        let mut out = Vec::new();
        a.push(frame(10 * S), &mut out);
        // The sample after the frame arrives before the one before it.
        a.push(scalar(Role::Speed, 10 * S + 100 * MS, 6.0), &mut out);
        a.push(scalar(Role::Speed, 10 * S - 100 * MS, 4.0), &mut out);
        a.push(scalar(Role::Acceleration, 10 * S, -1.0), &mut out);
        assert!(out.is_empty(), "held until the window passes");
        a.push(scalar(Role::Speed, 12 * S, 6.0), &mut out);
        assert_eq!(out.len(), 1);
        assert_eq!(out[0].speed, Some(5.0));
        assert_eq!(out[0].acceleration, Some(-1.0));
        assert_eq!(out[0].dt, 0.1, "a single frame gets single_frame_dt");
    }

    #[test]
    fn dt_and_frame_order() {
        let mut a = Aligner::new(&Config::default());
        let mut out = Vec::new();
        for t in [0, 100, 250, 200] {
            a.push(frame(S + t * MS), &mut out);
        }
        a.finish(&mut out);
        let times: Vec<u64> = out.iter().map(|f| (f.frame.log_time - S) / MS).collect();
        assert_eq!(times, vec![0, 100, 200, 250]);
        let dts: Vec<f64> = out.iter().map(|f| (f.dt * 1e3).round()).collect();
        assert_eq!(
            dts,
            vec![100.0, 100.0, 100.0, 50.0],
            "first frame: time to the next"
        );
        assert_eq!(
            out.iter().map(|f| f.index).collect::<Vec<_>>(),
            vec![0, 1, 2, 3]
        );
    }

    #[test]
    fn frame_later_than_the_window_is_counted() {
        let mut a = Aligner::new(&Config::default());
        let mut out = Vec::new();
        a.push(frame(10 * S), &mut out);
        a.push(scalar(Role::Speed, 20 * S, 1.0), &mut out);
        assert_eq!(out.len(), 1);
        a.push(frame(9 * S), &mut out);
        a.finish(&mut out);
        assert_eq!(out.len(), 1);
        assert_eq!(a.stats().late_frames, 1);
    }

    #[test]
    fn event_channels_match_within_tolerance() {
        let mut a = Aligner::new(&Config::default());
        let mut out = Vec::new();
        a.push(frame(S), &mut out);
        a.push(frame(2 * S), &mut out);
        a.push(scalar(Role::Distance, S + 30 * MS, 7.0), &mut out);
        a.push(scalar(Role::Collision, 2 * S + 80 * MS, 1.0), &mut out);
        a.push(scalar(Role::Action, 2 * S - 10 * MS, -0.5), &mut out);
        a.finish(&mut out);
        assert_eq!(
            (out[0].distance, out[0].collided, out[0].action),
            (Some(7.0), false, None)
        );
        assert_eq!(
            (out[1].distance, out[1].collided, out[1].action),
            (None, false, Some(-0.5))
        );
    }

    #[test]
    fn memory_stays_bounded_without_frames() {
        let mut a = Aligner::new(&Config::default());
        let mut out = Vec::new();
        for i in 0..100_000u64 {
            a.push(scalar(Role::Speed, i * 10 * MS, 1.0), &mut out);
        }
        // 1.5 s of 100 Hz samples, give or take.
        assert!(a.speed.len() <= 202, "{}", a.speed.len());
    }

    #[test]
    fn calibration_scales_focal_length() {
        let mut a = Aligner::new(&Config::default());
        let mut out = Vec::new();
        a.push(
            Event {
                log_time: S,
                role: Role::Calibration,
                value: Decoded::Calibration {
                    fy: 1000.0,
                    height: 1000,
                },
            },
            &mut out,
        );
        a.push(frame(S), &mut out);
        a.finish(&mut out);
        assert!((out[0].focal_px - 224.0).abs() < 1e-9);
        let mut b = Aligner::new(&Config::default());
        b.push(frame(S), &mut out);
        b.finish(&mut out);
        assert_eq!(out[1].focal_px, 112.0);
    }
}
