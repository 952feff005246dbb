//! The paper's segmentation loss (a weighted sum of cross-entropy and Dice) and the
//! scores of a map against its truth (per-class IoU, pixel accuracy).

use burn::tensor::activation::{log_softmax, softmax};
use burn::tensor::{Device, Tensor, TensorData};

/// Targets of a batch: one-hot planes and which classes occur.
pub struct Targets {
    /// [B, K, S, S], 1 at each pixel's class.
    pub one_hot: Tensor<4>,
    /// [1, K, 1, 1]: 1 for each class with a pixel in the batch.
    pub present: Tensor<4>,
    /// How many classes occur.
    pub present_count: usize,
}

/// The one-hot targets of `maps` (each `side * side` ids below `classes`).
pub fn targets(maps: &[&[u8]], classes: usize, side: usize, device: &Device) -> Targets {
    let plane = side * side;
    let mut data = vec![0f32; maps.len() * classes * plane];
    let mut present = vec![0f32; classes];
    for (b, map) in maps.iter().enumerate() {
        let base = b * classes * plane;
        for (i, &c) in map.iter().enumerate() {
            data[base + c as usize * plane + i] = 1.0;
            present[c as usize] = 1.0;
        }
    }
    let present_count = present.iter().filter(|&&p| p > 0.0).count();
    Targets {
        one_hot: Tensor::from_data(
            TensorData::new(data, [maps.len(), classes, side, side]),
            device,
        ),
        present: Tensor::from_data(TensorData::new(present, [1, classes, 1, 1]), device),
        present_count,
    }
}

/// The loss's two terms, each a scalar tensor.
pub struct Loss {
    /// Mean cross-entropy over pixels.
    pub cross_entropy: Tensor<1>,
    /// Mean soft Dice loss (1 - Dice) over the classes present in the batch.
    pub dice: Tensor<1>,
}

/// Smoothing of the Dice ratio (keeps it defined for a class with no pixels).
const DICE_EPS: f64 = 1.0;

/// The loss of `logits` [B, K, S, S] against `t`.
pub fn loss(logits: Tensor<4>, t: &Targets) -> Loss {
    let [b, _, h, w] = logits.dims();
    let pixels = (b * h * w) as f64;
    let cross_entropy = (log_softmax(logits.clone(), 1) * t.one_hot.clone())
        .sum()
        .neg()
        .div_scalar(pixels);
    let p = softmax(logits, 1);
    let over_pixels = |x: Tensor<4>| x.sum_dim(0).sum_dim(2).sum_dim(3);
    let inter = over_pixels(p.clone() * t.one_hot.clone());
    let card = over_pixels(p + t.one_hot.clone());
    let dice = (inter.mul_scalar(2.0).add_scalar(DICE_EPS)) / card.add_scalar(DICE_EPS);
    let dice = (dice.neg().add_scalar(1.0) * t.present.clone())
        .sum()
        .div_scalar(t.present_count.max(1) as f64);
    Loss {
        cross_entropy,
        dice,
    }
}

/// The loss computed on the host with its gradient: what [`loss`] gives, at a
/// fraction of the cost (burn's element-wise passes and their backward over the
/// [B, K, S, S] logits took about a third of a step; this is two passes over them on
/// one core).
pub struct HostLoss {
    /// Mean cross-entropy over pixels.
    pub cross_entropy: f64,
    /// Mean soft Dice loss over the classes present.
    pub dice: f64,
    /// d(cross_entropy + dice_weight * dice) / d(logits), laid out as the logits.
    pub grad: Vec<f32>,
}

/// The loss and its gradient of `logits` ([B, K, S, S] row-major, `plane` = S * S)
/// against `maps` (B maps of `plane` ids).
pub fn host_loss(
    logits: &[f32],
    maps: &[&[u8]],
    classes: usize,
    plane: usize,
    dice_weight: f64,
) -> HostLoss {
    let b = maps.len();
    assert_eq!(
        logits.len(),
        b * classes * plane,
        "logits of the batch's shape"
    );
    let n = (b * plane) as f64;
    // The softmax, plane by plane (contiguous passes), kept in `p`, which becomes the
    // gradient below.
    let mut p = vec![0f32; logits.len()];
    let mut inter = vec![0f64; classes];
    let mut card = vec![0f64; classes];
    let mut present = vec![false; classes];
    let mut ce = 0f64;
    let mut max = vec![0f32; plane];
    let mut sum = vec![0f32; plane];
    for (bi, map) in maps.iter().enumerate() {
        let z = &logits[bi * classes * plane..][..classes * plane];
        let pb = &mut p[bi * classes * plane..][..classes * plane];
        max.fill(f32::NEG_INFINITY);
        for zk in z.chunks_exact(plane) {
            for (m, &v) in max.iter_mut().zip(zk) {
                *m = m.max(v);
            }
        }
        sum.fill(0.0);
        for (zk, pk) in z.chunks_exact(plane).zip(pb.chunks_exact_mut(plane)) {
            for ((e, &v), (s, &m)) in pk.iter_mut().zip(zk).zip(sum.iter_mut().zip(&max)) {
                *e = (v - m).exp();
                *s += *e;
            }
        }
        for s in sum.iter_mut() {
            *s = 1.0 / *s;
        }
        for (k, pk) in pb.chunks_exact_mut(plane).enumerate() {
            let mut total = 0f32;
            for (e, &inv) in pk.iter_mut().zip(&sum) {
                *e *= inv;
                total += *e;
            }
            card[k] += f64::from(total);
        }
        for (i, &y) in map.iter().enumerate() {
            let y = y as usize;
            let py = pb[y * plane + i];
            inter[y] += f64::from(py);
            card[y] += 1.0;
            present[y] = true;
            ce -= f64::from(py.max(f32::MIN_POSITIVE).ln());
        }
    }
    let m = present.iter().filter(|&&x| x).count().max(1) as f64;
    let mut dice = 0f64;
    // dL/dp_k = a_k + y_k * c_k, from L_dice = (1/m) sum_present (1 - D_k),
    // D_k = (2 I_k + e) / (C_k + e).
    let mut a = vec![0f32; classes];
    let mut c = vec![0f32; classes];
    for k in 0..classes {
        if present[k] {
            let (num, den) = (2.0 * inter[k] + DICE_EPS, card[k] + DICE_EPS);
            dice += 1.0 - num / den;
            a[k] = (dice_weight * num / (den * den) / m) as f32;
            c[k] = (-dice_weight * 2.0 / den / m) as f32;
        }
    }
    dice /= m;
    let inv_n = (1.0 / n) as f32;
    // Through the softmax: dL/dz_k = p_k (g_k - sum_j p_j g_j) + (p_k - y_k) / n.
    let dot = &mut max;
    for (bi, map) in maps.iter().enumerate() {
        let pb = &mut p[bi * classes * plane..][..classes * plane];
        dot.fill(0.0);
        for (pk, &ak) in pb.chunks_exact(plane).zip(&a) {
            for (d, &v) in dot.iter_mut().zip(pk) {
                *d += v * ak;
            }
        }
        for (i, &y) in map.iter().enumerate() {
            let y = y as usize;
            dot[i] += pb[y * plane + i] * c[y];
        }
        for (i, &y) in map.iter().enumerate() {
            let y = y as usize;
            // The true class's extra terms, before its probability is overwritten.
            let py = pb[y * plane + i];
            sum[i] = py * c[y] - inv_n;
        }
        for (pk, &ak) in pb.chunks_exact_mut(plane).zip(&a) {
            for (v, &d) in pk.iter_mut().zip(dot.iter()) {
                *v *= ak - d + inv_n;
            }
        }
        for (i, &y) in map.iter().enumerate() {
            pb[y as usize * plane + i] += sum[i];
        }
    }
    HostLoss {
        cross_entropy: ce / n,
        dice,
        grad: p,
    }
}

/// Pixel counts of predicted against true classes, accumulated over maps.
#[derive(Debug, Clone, PartialEq)]
pub struct Confusion {
    classes: usize,
    /// `true * classes + predicted`.
    counts: Vec<u64>,
}

impl Confusion {
    /// Empty, for `classes` classes.
    pub fn new(classes: usize) -> Self {
        Self {
            classes,
            counts: vec![0; classes * classes],
        }
    }

    /// Adds one map and its prediction (same length).
    pub fn add(&mut self, truth: &[u8], predicted: &[u8]) {
        for (&t, &p) in truth.iter().zip(predicted) {
            self.counts[t as usize * self.classes + p as usize] += 1;
        }
    }

    /// Share of pixels predicted right.
    pub fn pixel_accuracy(&self) -> f64 {
        let total: u64 = self.counts.iter().sum();
        let right: u64 = (0..self.classes)
            .map(|c| self.counts[c * self.classes + c])
            .sum();
        right as f64 / total.max(1) as f64
    }

    /// Per class: intersection over union, `None` for a class neither true nor
    /// predicted anywhere.
    pub fn iou(&self) -> Vec<Option<f64>> {
        (0..self.classes)
            .map(|c| {
                let k = self.classes;
                let tp = self.counts[c * k + c];
                let truth: u64 = self.counts[c * k..(c + 1) * k].iter().sum();
                let predicted: u64 = (0..k).map(|t| self.counts[t * k + c]).sum();
                let union = truth + predicted - tp;
                (union > 0).then(|| tp as f64 / union as f64)
            })
            .collect()
    }

    /// True pixels of class `c`.
    pub fn truth_pixels(&self, c: usize) -> u64 {
        self.counts[c * self.classes..(c + 1) * self.classes]
            .iter()
            .sum()
    }

    /// Mean IoU over the classes with true pixels.
    pub fn mean_iou(&self) -> f64 {
        let iou = self.iou();
        let present: Vec<f64> = (0..self.classes)
            .filter(|&c| self.truth_pixels(c) > 0)
            .filter_map(|c| iou[c])
            .collect();
        present.iter().sum::<f64>() / present.len().max(1) as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn confusion_scores_a_known_case() {
        // Truth 0 0 1 1, predicted 0 1 1 1: class 0 IoU 1/2, class 1 IoU 2/3.
        let mut c = Confusion::new(3);
        c.add(&[0, 0, 1, 1], &[0, 1, 1, 1]);
        let iou = c.iou();
        assert!((iou[0].unwrap() - 0.5).abs() < 1e-12);
        assert!((iou[1].unwrap() - 2.0 / 3.0).abs() < 1e-12);
        assert_eq!(iou[2], None);
        assert!((c.pixel_accuracy() - 0.75).abs() < 1e-12);
        assert!((c.mean_iou() - (0.5 + 2.0 / 3.0) / 2.0).abs() < 1e-12);
    }

    #[test]
    fn the_loss_is_low_for_right_logits_and_high_for_wrong_ones() {
        let device = Device::flex();
        let map: Vec<u8> = vec![0, 1, 1, 0];
        let t = targets(&[&map], 2, 2, &device);
        let logits = |sign: f32| {
            let mut v = Vec::new();
            for c in 0..2u8 {
                for &m in &map {
                    v.push(if m == c { 8.0 * sign } else { -8.0 * sign });
                }
            }
            Tensor::<4>::from_data(TensorData::new(v, [1, 2, 2, 2]), &device)
        };
        let right = loss(logits(1.0), &t);
        let wrong = loss(logits(-1.0), &t);
        let v = |x: Tensor<1>| crate::nets::scalar(x);
        assert!(v(right.cross_entropy.clone()) < 1e-3);
        assert!(v(right.dice.clone()) < 0.2);
        assert!(v(wrong.cross_entropy) > 10.0);
        assert!(v(wrong.dice) > 0.6);
    }

    #[test]
    fn the_host_loss_and_gradient_equal_autodiff() {
        let device = Device::flex().autodiff();
        let (b, k, side) = (2, 4, 3);
        let plane = side * side;
        let mut rng = harl::sim::rng::Rng::new(5);
        let values: Vec<f32> = (0..b * k * plane)
            .map(|_| (rng.uniform() * 6.0 - 3.0) as f32)
            .collect();
        let maps: Vec<Vec<u8>> = (0..b)
            .map(|_| (0..plane).map(|_| rng.below(3) as u8).collect())
            .collect();
        let refs: Vec<&[u8]> = maps.iter().map(|m| &m[..]).collect();
        let logits =
            Tensor::<4>::from_data(TensorData::new(values.clone(), [b, k, side, side]), &device)
                .require_grad();
        let t = targets(&refs, k, side, &device);
        let l = loss(logits.clone(), &t);
        let total = l.cross_entropy.clone() + l.dice.clone().mul_scalar(0.7);
        let grads = total.backward();
        let want: Vec<f32> = logits
            .grad(&grads)
            .unwrap()
            .into_data()
            .try_to_vec::<f32>()
            .unwrap();
        let host = host_loss(&values, &refs, k, plane, 0.7);
        let v = |x: Tensor<1>| crate::nets::scalar(x.detach().without_autodiff());
        assert!((host.cross_entropy - v(l.cross_entropy)).abs() < 1e-5);
        assert!((host.dice - v(l.dice)).abs() < 1e-5);
        for (h, w) in host.grad.iter().zip(&want) {
            assert!((h - w).abs() < 1e-5, "{h} against {w}");
        }
    }
}
