//! A time series of bounded size: frames are averaged into buckets, and when the series
//! is full, neighbouring buckets merge and the bucket doubles, so any number of frames
//! ends as at most `cap` points (each the mean of the same number of frames; c_t the
//! share of unsafe frames in it).

/// The values of one frame (or the mean of a bucket).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Point {
    /// Seconds from the series' start (of the bucket's first frame).
    pub t: f64,
    /// Share of unsafe frames (c_t of one frame).
    pub unsafe_: f64,
    /// P_t.
    pub probability: f64,
    /// F_p.
    pub pedestrian: f64,
    /// F_c.
    pub crossing: f64,
    /// F_h.
    pub history: f64,
    /// Speed, m/s.
    pub speed: f64,
    /// The action (NaN when none of the bucket's frames had one).
    pub action: f64,
    /// d_t, m (NaN when no frame of the bucket had one).
    pub distance: f64,
    /// The reward.
    pub reward: f64,
}

/// A running sum of points; NaN-able fields keep their own counts.
#[derive(Debug, Clone, Copy, Default)]
struct Sum {
    t: f64,
    n: u32,
    p: Point,
    actions: u32,
    distances: u32,
}

impl Sum {
    fn add(&mut self, q: &Point, weight: u32) {
        if self.n == 0 {
            self.t = q.t;
        }
        let w = f64::from(weight);
        self.n += weight;
        self.p.unsafe_ += q.unsafe_ * w;
        self.p.probability += q.probability * w;
        self.p.pedestrian += q.pedestrian * w;
        self.p.crossing += q.crossing * w;
        self.p.history += q.history * w;
        self.p.speed += q.speed * w;
        self.p.reward += q.reward * w;
        if q.action.is_finite() {
            self.p.action += q.action * w;
            self.actions += weight;
        }
        if q.distance.is_finite() {
            self.p.distance += q.distance * w;
            self.distances += weight;
        }
    }

    fn mean(&self) -> Point {
        let n = f64::from(self.n.max(1));
        let of = |sum: f64, k: u32| {
            if k == 0 { f64::NAN } else { sum / f64::from(k) }
        };
        Point {
            t: self.t,
            unsafe_: self.p.unsafe_ / n,
            probability: self.p.probability / n,
            pedestrian: self.p.pedestrian / n,
            crossing: self.p.crossing / n,
            history: self.p.history / n,
            speed: self.p.speed / n,
            action: of(self.p.action, self.actions),
            distance: of(self.p.distance, self.distances),
            reward: self.p.reward / n,
        }
    }
}

/// A bounded series.
#[derive(Debug, Clone)]
pub struct Series {
    cap: usize,
    width: u32,
    points: Vec<Point>,
    open: Sum,
    frames: u64,
}

impl Series {
    /// An empty series of at most `cap` (>= 2) points.
    pub fn new(cap: usize) -> Self {
        Self {
            cap: cap.max(2),
            width: 1,
            points: Vec::new(),
            open: Sum::default(),
            frames: 0,
        }
    }

    /// Adds one frame.
    pub fn push(&mut self, p: Point) {
        self.frames += 1;
        self.open.add(&p, 1);
        if self.open.n >= self.width {
            self.points.push(self.open.mean());
            self.open = Sum::default();
            if self.points.len() >= self.cap {
                let width = self.width;
                let merged: Vec<Point> = self
                    .points
                    .chunks(2)
                    .map(|pair| {
                        let mut s = Sum::default();
                        for q in pair {
                            s.add(q, width);
                        }
                        s.mean()
                    })
                    .collect();
                self.points = merged;
                self.width *= 2;
            }
        }
    }

    /// Frames pushed.
    pub fn frames(&self) -> u64 {
        self.frames
    }

    /// Frames per point.
    pub fn width(&self) -> u32 {
        self.width
    }

    /// The points, the open bucket last.
    pub fn points(&self) -> Vec<Point> {
        let mut out = self.points.clone();
        if self.open.n > 0 {
            out.push(self.open.mean());
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(i: u32) -> Point {
        Point {
            t: f64::from(i) * 0.1,
            unsafe_: f64::from(u8::from(i.is_multiple_of(4))),
            speed: f64::from(i),
            action: if i.is_multiple_of(2) { 1.0 } else { f64::NAN },
            distance: f64::NAN,
            ..Point::default()
        }
    }

    #[test]
    fn stays_under_its_cap_and_keeps_the_means() {
        let mut s = Series::new(64);
        for i in 0..1000 {
            s.push(frame(i));
        }
        let p = s.points();
        assert!(p.len() <= 64, "{}", p.len());
        // 64 points of 1, 32 of 2 and 32 more, ...: 512 frames fill 32 points of 16.
        assert_eq!(s.width(), 16);
        // The first bucket holds frames 0..16: mean speed 7.5, a quarter unsafe.
        assert_eq!(p[0].t, 0.0);
        assert!((p[0].speed - 7.5).abs() < 1e-9, "{}", p[0].speed);
        assert!((p[0].unsafe_ - 0.25).abs() < 1e-9);
        assert_eq!(p[0].action, 1.0);
        assert!(p[0].distance.is_nan());
        // Every frame is in some point.
        assert_eq!(s.frames(), 1000);
        let mean = p.iter().take(p.len() - 1).map(|q| q.speed).sum::<f64>() / (p.len() - 1) as f64;
        assert!(mean > 400.0 && mean < 600.0, "{mean}");
    }

    #[test]
    fn a_short_series_is_every_frame() {
        let mut s = Series::new(400);
        for i in 0..361 {
            s.push(frame(i));
        }
        assert_eq!(s.points().len(), 361);
        assert_eq!((s.points()[7].t, s.points()[7].speed), (frame(7).t, 7.0));
    }
}
