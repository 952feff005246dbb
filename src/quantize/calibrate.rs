//! Activation ranges from calibration frames, and the uint8 quantization parameters
//! they give.
//!
//! Statistics are gathered in two passes over the frames: [`Range`] (minimum and
//! maximum), then, for the methods that need one, a [`Histogram`] over that range.
//! [`Method`] turns them into the range `[lo, hi]` an activation is quantized over:
//! - `minmax`: the whole observed range;
//! - `percentile`: the range between the `1 - p` and `p` quantiles of the values;
//! - `entropy`: the clipping threshold of the absolute values whose quantized
//!   distribution is closest to the observed one (least Kullback-Leibler divergence,
//!   the method TensorRT made common), over 128 levels a side for signed tensors and
//!   256 for non-negative ones.
//!
//! [`QParams::of_range`] widens the range to hold 0 exactly (a zero-padded convolution
//! and a ReLU need it) and gives the scale and zero point of uint8 asymmetric
//! quantization: `q = clamp(round(x / scale) + zero_point, 0, 255)`.

/// Bins of a calibration histogram.
pub const BINS: usize = 2048;

/// How an activation's range is chosen.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Method {
    /// The minimum and maximum seen.
    Minmax,
    /// The `1 - p` and `p` quantiles (`--percentile`).
    Percentile,
    /// The clipping threshold of least KL divergence.
    Entropy,
}

impl Method {
    /// The method's name, as the flag spells it.
    pub fn name(self) -> &'static str {
        match self {
            Self::Minmax => "minmax",
            Self::Percentile => "percentile",
            Self::Entropy => "entropy",
        }
    }

    /// Whether the method needs the second pass's histogram.
    pub fn needs_histogram(self) -> bool {
        self != Self::Minmax
    }
}

/// The smallest and largest finite value seen.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Range {
    /// Smallest value.
    pub min: f32,
    /// Largest value.
    pub max: f32,
}

impl Default for Range {
    fn default() -> Self {
        Self {
            min: f32::INFINITY,
            max: f32::NEG_INFINITY,
        }
    }
}

impl Range {
    /// Takes in `values` (non-finite values are skipped).
    pub fn add(&mut self, values: &[f32]) {
        for &v in values {
            if v.is_finite() {
                self.min = self.min.min(v);
                self.max = self.max.max(v);
            }
        }
    }

    /// Both ranges in one.
    pub fn merge(&mut self, other: &Range) {
        self.min = self.min.min(other.min);
        self.max = self.max.max(other.max);
    }

    /// Whether any value was seen.
    pub fn seen(&self) -> bool {
        self.min <= self.max
    }

    /// The largest absolute value.
    pub fn abs_max(&self) -> f32 {
        self.min.abs().max(self.max.abs())
    }
}

/// Counts of values in [`BINS`] equal bins, over `[range.min, range.max]` (signed, for
/// percentiles) or over `[0, range.abs_max()]` of the absolute values (for entropy).
#[derive(Debug, Clone, PartialEq)]
pub struct Histogram {
    /// Lower edge of the first bin.
    pub lo: f32,
    /// Upper edge of the last bin.
    pub hi: f32,
    /// Counts.
    pub counts: Vec<u64>,
    abs: bool,
}

impl Histogram {
    /// An empty histogram for `range`: of the values themselves, or of their absolute
    /// values.
    pub fn new(range: &Range, abs: bool) -> Self {
        let (lo, hi) = if abs {
            (0.0, range.abs_max())
        } else {
            (range.min, range.max)
        };
        Self {
            lo,
            hi,
            counts: vec![0; BINS],
            abs,
        }
    }

    /// Counts `values`.
    pub fn add(&mut self, values: &[f32]) {
        let width = self.hi - self.lo;
        if width.is_nan() || width <= 0.0 {
            let finite = values.iter().filter(|v| v.is_finite()).count();
            self.counts[0] += finite as u64;
            return;
        }
        let per = BINS as f32 / width;
        let last = (BINS - 1) as f32;
        for &v in values {
            if !v.is_finite() {
                continue;
            }
            let v = if self.abs { v.abs() } else { v };
            let bin = ((v - self.lo) * per).clamp(0.0, last) as usize;
            self.counts[bin] += 1;
        }
    }

    /// Adds another histogram of the same range.
    pub fn merge(&mut self, other: &Histogram) {
        for (a, b) in self.counts.iter_mut().zip(&other.counts) {
            *a += b;
        }
    }

    fn bin_width(&self) -> f32 {
        (self.hi - self.lo) / BINS as f32
    }

    /// The value below which a share `q` of the counts lies (bin-interpolated).
    pub fn quantile(&self, q: f64) -> f32 {
        let total: u64 = self.counts.iter().sum();
        if total == 0 {
            return self.lo;
        }
        let want = q.clamp(0.0, 1.0) * total as f64;
        let mut below = 0.0;
        for (i, &c) in self.counts.iter().enumerate() {
            let next = below + c as f64;
            if next >= want && c > 0 {
                let within = ((want - below) / c as f64).clamp(0.0, 1.0) as f32;
                return self.lo + (i as f32 + within) * self.bin_width();
            }
            below = next;
        }
        self.hi
    }

    /// The clipping threshold of the absolute values whose quantization to `levels`
    /// levels diverges least (Kullback-Leibler) from the histogram.
    pub fn entropy_threshold(&self, levels: usize) -> f32 {
        let mut h: Vec<f64> = self.counts.iter().map(|&c| c as f64).collect();
        // The first bin holds the exact zeros (a ReLU's, the padding's): every
        // threshold keeps them exact, and their mass would make any clipping look cheap.
        h[0] = 0.0;
        let total: f64 = h.iter().sum();
        if total == 0.0 || levels == 0 || levels >= BINS {
            return self.hi;
        }
        let mut best = (f64::INFINITY, BINS);
        let mut beyond: f64 = h[levels..].iter().sum();
        for i in levels..=BINS {
            // p: the first i bins, what lies beyond folded into the last.
            let mut p: Vec<f64> = h[..i].to_vec();
            p[i - 1] += beyond;
            if i < BINS {
                beyond -= h[i];
            }
            // q: the first i bins merged into `levels` groups, each group's mass
            // spread over its non-empty bins.
            let mut q = vec![0.0f64; i];
            for g in 0..levels {
                let start = g * i / levels;
                let end = ((g + 1) * i / levels).max(start + 1).min(i);
                let mass: f64 = h[start..end].iter().sum();
                let filled = h[start..end].iter().filter(|&&c| c > 0.0).count();
                if filled > 0 {
                    let share = mass / filled as f64;
                    for j in start..end {
                        if h[j] > 0.0 {
                            q[j] = share;
                        }
                    }
                }
            }
            let (ps, qs): (f64, f64) = (p.iter().sum(), q.iter().sum());
            if qs == 0.0 {
                continue;
            }
            let mut kl = 0.0;
            for (&pj, &qj) in p.iter().zip(&q) {
                if pj > 0.0 {
                    let (pn, qn) = (pj / ps, qj / qs);
                    // A bin q leaves empty costs as a tiny q would.
                    kl += pn * (pn / qn.max(1e-12)).ln();
                }
            }
            if kl < best.0 {
                best = (kl, i);
            }
        }
        (best.1 as f32 + 0.5).min(BINS as f32) * self.bin_width()
    }
}

/// The range `[lo, hi]` to quantize an activation over, by `method`; `hist` is the
/// second pass's histogram (signed for percentile, absolute for entropy).
pub fn choose(
    method: Method,
    range: &Range,
    hist: Option<&Histogram>,
    percentile: f64,
) -> (f32, f32) {
    if !range.seen() {
        return (0.0, 0.0);
    }
    let (lo, hi) = match (method, hist) {
        (Method::Minmax, _) | (_, None) => (range.min, range.max),
        (Method::Percentile, Some(h)) => {
            let p = percentile / 100.0;
            let lo = if range.min >= 0.0 {
                0.0
            } else {
                h.quantile(1.0 - p)
            };
            (lo, h.quantile(p))
        }
        (Method::Entropy, Some(h)) => {
            let levels = if range.min >= 0.0 { 256 } else { 128 };
            let t = h.entropy_threshold(levels);
            (range.min.max(-t), range.max.min(t))
        }
    };
    (lo.min(range.max), hi.max(range.min))
}

/// uint8 asymmetric quantization parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct QParams {
    /// Step between levels.
    pub scale: f32,
    /// The level of 0.0.
    pub zero_point: u8,
}

impl QParams {
    /// The parameters for `[lo, hi]`, widened to hold 0; a range of one point gets a
    /// scale of 1 (its values are all 0 after the widening, and any scale keeps them).
    pub fn of_range(lo: f32, hi: f32) -> Self {
        let (lo, hi) = (lo.min(0.0), hi.max(0.0));
        let scale = (hi - lo) / 255.0;
        if scale.is_nan() || scale <= f32::MIN_POSITIVE || !scale.is_finite() {
            return Self {
                scale: 1.0,
                zero_point: 0,
            };
        }
        let zero_point = (-lo / scale).round().clamp(0.0, 255.0) as u8;
        Self { scale, zero_point }
    }

    /// `x` quantized and back.
    pub fn round_trip(&self, x: f32) -> f32 {
        let q = ((x / self.scale).round() + f32::from(self.zero_point)).clamp(0.0, 255.0);
        (q - f32::from(self.zero_point)) * self.scale
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn stats(values: &[f32], abs: bool) -> (Range, Histogram) {
        let mut r = Range::default();
        r.add(values);
        let mut h = Histogram::new(&r, abs);
        h.add(values);
        (r, h)
    }

    #[test]
    fn a_relu_range_keeps_zero_exact_and_uses_all_256_levels() {
        let q = QParams::of_range(0.0, 6.375);
        assert_eq!(q.zero_point, 0);
        assert!((q.scale - 0.025).abs() < 1e-7);
        assert_eq!(q.round_trip(0.0), 0.0);
        assert_eq!(
            q.round_trip(-3.0),
            0.0,
            "negatives clamp to 0, as a ReLU does"
        );
        assert!((q.round_trip(6.375) - 6.375).abs() < 1e-5);
        assert!(
            (q.round_trip(100.0) - 6.375).abs() < 1e-5,
            "saturates at the top"
        );
    }

    #[test]
    fn a_signed_range_puts_zero_on_a_level() {
        let q = QParams::of_range(-1.99, 2.52);
        assert_eq!(q.round_trip(0.0), 0.0);
        assert!(q.zero_point > 100 && q.zero_point < 120, "{q:?}");
        // A range that excludes 0 is widened to hold it.
        let q = QParams::of_range(2.0, 4.0);
        assert_eq!(q.zero_point, 0);
        assert!((q.scale - 4.0 / 255.0).abs() < 1e-7);
        assert_eq!(QParams::of_range(0.0, 0.0).scale, 1.0);
    }

    #[test]
    fn percentile_cuts_the_outliers_minmax_keeps() {
        let mut v: Vec<f32> = (0..100_000).map(|i| (i % 1000) as f32 / 1000.0).collect();
        v.push(50.0);
        let (r, h) = stats(&v, false);
        assert_eq!(choose(Method::Minmax, &r, None, 99.99), (0.0, 50.0));
        let (lo, hi) = choose(Method::Percentile, &r, Some(&h), 99.9);
        assert_eq!(lo, 0.0);
        assert!(hi > 0.95 && hi < 1.05, "{hi}");
    }

    #[test]
    fn entropy_clips_a_long_tail_and_keeps_a_uniform_range() {
        // Uniform on [0, 1]: nothing to clip.
        let v: Vec<f32> = (0..200_000)
            .map(|i| (i % 10_000) as f32 / 10_000.0)
            .collect();
        let (r, h) = stats(&v, true);
        let (_, hi) = choose(Method::Entropy, &r, Some(&h), 99.99);
        assert!(hi > 0.95, "{hi}");
        // Mostly small values and a few far out: the threshold falls well inside.
        let mut v: Vec<f32> = (0..200_000)
            .map(|i| ((i % 1000) as f32 / 1000.0).powi(4))
            .collect();
        v.extend([40.0, -35.0, 38.0]);
        let (r, h) = stats(&v, true);
        let (lo, hi) = choose(Method::Entropy, &r, Some(&h), 99.99);
        assert!(hi < 10.0 && lo > -10.0, "[{lo}, {hi}]");
        assert!(hi >= 0.5, "{hi}");
    }

    #[test]
    fn histograms_merge_and_skip_non_finite_values() {
        let mut r = Range::default();
        r.add(&[1.0, f32::NAN, -2.0, f32::INFINITY]);
        assert_eq!((r.min, r.max), (-2.0, 1.0));
        let mut a = Histogram::new(&r, false);
        a.add(&[-2.0, 1.0, f32::NAN]);
        let mut b = Histogram::new(&r, false);
        b.add(&[0.0]);
        a.merge(&b);
        assert_eq!(a.counts.iter().sum::<u64>(), 3);
        assert_eq!(a.counts[0], 1);
        assert_eq!(a.counts[BINS - 1], 1);
    }
}
