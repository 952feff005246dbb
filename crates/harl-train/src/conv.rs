//! 2-D convolution for the UNet's training on burn's CPU backend: the forward pass and
//! both backward passes as one autodiff operation over row-wise im2col and matrix products.
//! (The frame encoder, `crate::encoder`, still trains on burn's own: its fixture tests'
//! BPPO probe turned out sensitive to the last bits of the encoder's weights; see the
//! README's "Training speed".)
//!
//! burn's own CPU convolution (burn-flex 0.22) converts every input to channels-last on
//! one thread, gathers its patches one float at a time, and works out the weight
//! gradient as a convolution whose kernel is the whole output gradient; in the UNet's
//! training step that is about a third of the time (README, "Training speed"). Here:
//!
//! - forward, per image and band of output rows: `col[K, L] = im2col(x)` with
//!   `K = C * KH * KW` rows, each a run of whole output rows copied as slices
//!   (stride 1) or gathered (stride 2), then `y[O, L] = W[O, K] * col`;
//! - input gradient: `dcol = W^T * dy`, then col2im adds each row back into its plane;
//! - weight gradient: `dW += dy * col^T`, the patches built again band by band.
//!
//! Images run in parallel on rayon's pool (each thread with its own scratch and weight
//! gradient, summed at the end); a single image runs on the calling thread. A 1x1
//! stride-1 convolution multiplies the planes as they are. Anything else
//! (another backend or dtype, groups, dilation, uneven padding) goes to burn's own
//! `conv2d`, as does every convolution when `HARL_TRAIN_CONV=burn` is set (for
//! comparing the two in one run).

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::NoCheckpointing;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::flex::FlexTensor;
use burn::backend::{Autodiff, Flex};
use burn::nn::PaddingConfig2d;
use burn::nn::conv::Conv2d;
use burn::tensor::{DType, Shape, Tensor, TensorData};
use ndarray::linalg::general_mat_mul;
use ndarray::{ArrayView2, ArrayViewMut2, ShapeBuilder};
use rayon::prelude::*;
use std::sync::OnceLock;

/// The shape of one convolution.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Geometry {
    n: usize,
    c: usize,
    h: usize,
    w: usize,
    o: usize,
    kh: usize,
    kw: usize,
    sh: usize,
    sw: usize,
    ph: usize,
    pw: usize,
    oh: usize,
    ow: usize,
}

/// Floats of one band's patch matrix (1 MiB: it and the weights stay in L2).
const BAND_FLOATS: usize = 1 << 18;

impl Geometry {
    fn new(x: [usize; 4], w: [usize; 4], stride: [usize; 2], pad: [usize; 2]) -> Option<Self> {
        let [n, c, h, wd] = x;
        let [o, ci, kh, kw] = w;
        let [sh, sw] = stride;
        let [ph, pw] = pad;
        if ci != c || sh == 0 || sw == 0 || kh == 0 || kw == 0 {
            return None;
        }
        let (hp, wp) = (h + 2 * ph, wd + 2 * pw);
        if hp < kh || wp < kw {
            return None;
        }
        Some(Self {
            n,
            c,
            h,
            w: wd,
            o,
            kh,
            kw,
            sh,
            sw,
            ph,
            pw,
            oh: (hp - kh) / sh + 1,
            ow: (wp - kw) / sw + 1,
        })
    }

    /// Rows of the patch matrix.
    fn k(&self) -> usize {
        self.c * self.kh * self.kw
    }

    /// Output pixels of an image.
    fn l(&self) -> usize {
        self.oh * self.ow
    }

    fn plane(&self) -> usize {
        self.h * self.w
    }

    /// The input's planes are the patch matrix itself.
    fn pointwise(&self) -> bool {
        self.kh == 1 && self.kw == 1 && self.sh == 1 && self.sw == 1 && self.ph == 0 && self.pw == 0
    }

    /// Output rows of one band.
    fn band(&self) -> usize {
        (BAND_FLOATS / (self.k() * self.ow).max(1)).clamp(1, self.oh)
    }

    /// Output columns `[lo, hi)` whose tap `kx` falls inside the input row.
    fn columns(&self, kx: usize) -> (usize, usize) {
        let lo = self.pw.saturating_sub(kx).div_ceil(self.sw);
        let hi = (self.w + self.pw).saturating_sub(kx).div_ceil(self.sw);
        let hi = hi.min(self.ow);
        (lo.min(hi), hi)
    }

    /// The input row of output row `oy` and tap `ky`, if inside.
    fn row(&self, oy: usize, ky: usize) -> Option<usize> {
        (oy * self.sh + ky)
            .checked_sub(self.ph)
            .filter(|&r| r < self.h)
    }
}

/// Patches of output rows `[r0, r1)` of image `xi` into `col` ([K, (r1 - r0) * OW]).
fn im2col(g: &Geometry, xi: &[f32], r0: usize, r1: usize, col: &mut [f32]) {
    let lb = (r1 - r0) * g.ow;
    let mut rows = col[..g.k() * lb].chunks_exact_mut(lb);
    for plane in xi.chunks_exact(g.plane()) {
        for ky in 0..g.kh {
            for kx in 0..g.kw {
                let row = rows.next().expect("K rows");
                let (lo, hi) = g.columns(kx);
                for (oy, dst) in (r0..r1).zip(row.chunks_exact_mut(g.ow)) {
                    let Some(iy) = g.row(oy, ky) else {
                        dst.fill(0.0);
                        continue;
                    };
                    let src = &plane[iy * g.w..(iy + 1) * g.w];
                    dst[..lo].fill(0.0);
                    dst[hi..].fill(0.0);
                    if lo == hi {
                        continue;
                    }
                    let first = lo * g.sw + kx - g.pw;
                    if g.sw == 1 {
                        dst[lo..hi].copy_from_slice(&src[first..first + hi - lo]);
                    } else {
                        for (d, s) in dst[lo..hi]
                            .iter_mut()
                            .zip(src[first..].iter().step_by(g.sw))
                        {
                            *d = *s;
                        }
                    }
                }
            }
        }
    }
}

/// The adjoint of [`im2col`]: adds each patch row back into image `dxi`.
fn col2im(g: &Geometry, col: &[f32], r0: usize, r1: usize, dxi: &mut [f32]) {
    let lb = (r1 - r0) * g.ow;
    let mut rows = col[..g.k() * lb].chunks_exact(lb);
    for plane in dxi.chunks_exact_mut(g.plane()) {
        for ky in 0..g.kh {
            for kx in 0..g.kw {
                let row = rows.next().expect("K rows");
                let (lo, hi) = g.columns(kx);
                for (oy, src) in (r0..r1).zip(row.chunks_exact(g.ow)) {
                    let (Some(iy), true) = (g.row(oy, ky), lo < hi) else {
                        continue;
                    };
                    let dst = &mut plane[iy * g.w..(iy + 1) * g.w];
                    let first = lo * g.sw + kx - g.pw;
                    if g.sw == 1 {
                        for (d, s) in dst[first..first + hi - lo].iter_mut().zip(&src[lo..hi]) {
                            *d += *s;
                        }
                    } else {
                        for (d, s) in dst[first..].iter_mut().step_by(g.sw).zip(&src[lo..hi]) {
                            *d += *s;
                        }
                    }
                }
            }
        }
    }
}

/// A matrix view: element (i, j) at `data[i * rs + j * cs]`.
#[derive(Clone, Copy)]
struct View<'a> {
    data: &'a [f32],
    rs: usize,
    cs: usize,
}

impl<'a> View<'a> {
    fn array(self, rows: usize, cols: usize) -> ArrayView2<'a, f32> {
        ArrayView2::from_shape((rows, cols).strides((self.rs, self.cs)), self.data)
            .expect("a view inside its slice")
    }
}

/// `dst[m, n]` (row stride `dst_rs`) = (`dst` +, when `add`) `a[m, k] * b[k, n]`.
#[allow(clippy::too_many_arguments)]
fn matmul(
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [f32],
    dst_rs: usize,
    add: bool,
    a: View,
    b: View,
) {
    let mut c = ArrayViewMut2::from_shape((m, n).strides((dst_rs, 1)), dst)
        .expect("a view inside its slice");
    let beta = if add { 1.0 } else { 0.0 };
    general_mat_mul(1.0, &a.array(m, k), &b.array(k, n), beta, &mut c);
}

/// Images in parallel on the pool when there are several.
fn split(g: &Geometry) -> bool {
    g.n >= 2 && rayon::current_num_threads() > 1
}

fn scratch(g: &Geometry) -> Vec<f32> {
    if g.pointwise() {
        Vec::new()
    } else {
        vec![0.0; g.k() * g.band() * g.ow]
    }
}

/// `y = conv(x, w)`: x [N, C, H, W], w [O, C, KH, KW] -> [N, O, OH, OW].
fn forward_f32(g: &Geometry, x: &[f32], w: &[f32]) -> Vec<f32> {
    let (k, l) = (g.k(), g.l());
    let mut y = vec![0.0f32; g.n * g.o * l];
    let images = split(g);
    let weights = View {
        data: w,
        rs: k,
        cs: 1,
    };
    let one = |col: &mut Vec<f32>, (yi, xi): (&mut [f32], &[f32])| {
        if g.pointwise() {
            let b = View {
                data: xi,
                rs: l,
                cs: 1,
            };
            matmul(g.o, l, k, yi, l, false, weights, b);
            return;
        }
        for r0 in (0..g.oh).step_by(g.band()) {
            let r1 = (r0 + g.band()).min(g.oh);
            let lb = (r1 - r0) * g.ow;
            im2col(g, xi, r0, r1, col);
            let b = View {
                data: &col[..k * lb],
                rs: lb,
                cs: 1,
            };
            matmul(g.o, lb, k, &mut yi[r0 * g.ow..], l, false, weights, b);
        }
    };
    let chw = g.c * g.plane();
    if images {
        y.par_chunks_mut(g.o * l)
            .zip(x.par_chunks(chw))
            .for_each_init(|| scratch(g), one);
    } else {
        let mut col = scratch(g);
        for p in y.chunks_mut(g.o * l).zip(x.chunks(chw)) {
            one(&mut col, p);
        }
    }
    y
}

/// The gradients of `y = conv(x, w)` for `x` (when `want_x`) and `w` (when `want_w`).
fn backward_f32(
    g: &Geometry,
    x: &[f32],
    w: &[f32],
    dy: &[f32],
    want_x: bool,
    want_w: bool,
) -> (Option<Vec<f32>>, Option<Vec<f32>>) {
    let (k, l, chw) = (g.k(), g.l(), g.c * g.plane());
    let mut dx = want_x.then(|| vec![0.0f32; g.n * chw]);
    let images = split(g);
    let wt = View {
        data: w,
        rs: 1,
        cs: k,
    };
    // One image: adds its weight gradient into `dw` and writes its input gradient.
    let one =
        |(dw, col): &mut (Vec<f32>, Vec<f32>), xi: &[f32], dyi: &[f32], dxi: Option<&mut [f32]>| {
            if g.pointwise() {
                if want_w {
                    let b = View {
                        data: xi,
                        rs: 1,
                        cs: l,
                    };
                    matmul(
                        g.o,
                        k,
                        l,
                        dw,
                        k,
                        true,
                        View {
                            data: dyi,
                            rs: l,
                            cs: 1,
                        },
                        b,
                    );
                }
                if let Some(dxi) = dxi {
                    matmul(
                        k,
                        l,
                        g.o,
                        dxi,
                        l,
                        false,
                        wt,
                        View {
                            data: dyi,
                            rs: l,
                            cs: 1,
                        },
                    );
                }
                return;
            }
            let mut dxi = dxi;
            for r0 in (0..g.oh).step_by(g.band()) {
                let r1 = (r0 + g.band()).min(g.oh);
                let lb = (r1 - r0) * g.ow;
                let dyb = View {
                    data: &dyi[r0 * g.ow..],
                    rs: l,
                    cs: 1,
                };
                if want_w {
                    im2col(g, xi, r0, r1, col);
                    let b = View {
                        data: &col[..k * lb],
                        rs: 1,
                        cs: lb,
                    };
                    matmul(g.o, k, lb, dw, k, true, dyb, b);
                }
                if let Some(dxi) = dxi.as_deref_mut() {
                    matmul(k, lb, g.o, &mut col[..k * lb], lb, false, wt, dyb);
                    col2im(g, col, r0, r1, dxi);
                }
            }
        };
    let fresh = || (vec![0.0f32; if want_w { g.o * k } else { 0 }], scratch(g));
    let dw = if images {
        let xs = x.par_chunks(chw).zip(dy.par_chunks(g.o * l));
        match dx.as_mut() {
            Some(dx) => xs
                .zip(dx.par_chunks_mut(chw))
                .fold(fresh, |mut s, ((xi, dyi), dxi)| {
                    one(&mut s, xi, dyi, Some(dxi));
                    s
                })
                .map(|s| s.0)
                .reduce(Vec::new, sum),
            None => xs
                .fold(fresh, |mut s, (xi, dyi)| {
                    one(&mut s, xi, dyi, None);
                    s
                })
                .map(|s| s.0)
                .reduce(Vec::new, sum),
        }
    } else {
        let mut s = fresh();
        let mut dxs = dx.as_mut().map(|dx| dx.chunks_mut(chw));
        for (xi, dyi) in x.chunks(chw).zip(dy.chunks(g.o * l)) {
            let dxi = dxs.as_mut().and_then(|it| it.next());
            one(&mut s, xi, dyi, dxi);
        }
        s.0
    };
    (
        dx,
        want_w.then(|| {
            if dw.is_empty() {
                vec![0.0; g.o * k]
            } else {
                dw
            }
        }),
    )
}

/// Adds two partial weight gradients (an empty one is zero).
fn sum(mut a: Vec<f32>, b: Vec<f32>) -> Vec<f32> {
    if a.is_empty() {
        return b;
    }
    for (x, y) in a.iter_mut().zip(&b) {
        *x += *y;
    }
    a
}

/// A CPU tensor of `shape` holding `values`.
pub(crate) fn tensor(values: Vec<f32>, shape: &[usize]) -> FlexTensor {
    FlexTensor::from_data(TensorData::new(values, Shape::from(shape.to_vec())))
}

/// The tensor's floats in row-major order (a view of a larger buffer, as a slice of the
/// batch is, starts at its own offset).
pub(crate) fn floats(t: &FlexTensor) -> std::borrow::Cow<'_, [f32]> {
    match t.as_slice::<f32>() {
        Some(s) => std::borrow::Cow::Borrowed(s),
        None => {
            let c = t.to_contiguous();
            std::borrow::Cow::Owned(c.as_slice::<f32>().expect("contiguous floats").to_vec())
        }
    }
}

#[cfg(test)]
thread_local! {
    /// Runs of harl-train's kernels on this thread (this module's and
    /// [`crate::norm`]'s, forward and backward), for the tests.
    static RUNS: std::cell::Cell<usize> = const { std::cell::Cell::new(0) };
}

/// Counts a kernel run (in tests).
pub(crate) fn count() {
    #[cfg(test)]
    RUNS.with(|r| r.set(r.get() + 1));
}

/// Kernel runs on this thread so far.
#[cfg(test)]
pub(crate) fn runs() -> usize {
    RUNS.with(|r| r.get())
}

fn flex_forward(g: &Geometry, x: &FlexTensor, w: &FlexTensor) -> FlexTensor {
    count();
    let y = forward_f32(g, &floats(x), &floats(w));
    tensor(y, &[g.n, g.o, g.oh, g.ow])
}

#[derive(Debug)]
struct ConvBackward;

impl Backward<Flex, 2> for ConvBackward {
    type State = (FlexTensor, FlexTensor, Geometry);

    fn backward(self, ops: Ops<Self::State, 2>, grads: &mut Gradients, _: &mut Checkpointer) {
        let [node_x, node_w] = ops.parents;
        let dy = grads.consume::<Flex>(&ops.node);
        let (x, w, g) = ops.state;
        count();
        let (dx, dw) = backward_f32(
            &g,
            &floats(&x),
            &floats(&w),
            &floats(&dy),
            node_x.is_some(),
            node_w.is_some(),
        );
        if let (Some(node), Some(dx)) = (node_x, dx) {
            grads.register::<Flex>(node.id, tensor(dx, &[g.n, g.c, g.h, g.w]));
        }
        if let (Some(node), Some(dw)) = (node_w, dw) {
            grads.register::<Flex>(node.id, tensor(dw, &[g.o, g.c, g.kh, g.kw]));
        }
    }
}

type Ad = Autodiff<Flex, NoCheckpointing>;

fn is_f32<const D: usize>(t: &Tensor<D>) -> bool {
    t.dtype() == DType::F32
}

/// burn's own convolution everywhere (`HARL_TRAIN_CONV=burn`).
fn burn_only() -> bool {
    static BURN: OnceLock<bool> = OnceLock::new();
    burn_asked("HARL_TRAIN_CONV", &BURN)
}

/// Whether the environment variable `var` says `burn` (read once into `cell`): a
/// kernel of harl-train's then leaves its work to burn's own, for comparisons.
pub(crate) fn burn_asked(var: &str, cell: &OnceLock<bool>) -> bool {
    *cell.get_or_init(|| std::env::var(var).is_ok_and(|v| v == "burn"))
}

/// `conv(x, w)` without bias, symmetric padding `pad` and `stride` per axis; `None` when
/// the tensors are not float32 on the CPU backend (the caller then uses burn's).
fn try_conv(
    x: &Tensor<4>,
    w: &Tensor<4>,
    stride: [usize; 2],
    pad: [usize; 2],
) -> Option<Tensor<4>> {
    if burn_only() || !is_f32(x) || !is_f32(w) {
        return None;
    }
    let g = Geometry::new(x.dims(), w.dims(), stride, pad)?;
    if let (Ok(xa), Ok(wa)) = (
        x.clone().try_into_primitive::<Ad>(),
        w.clone().try_into_primitive::<Ad>(),
    ) {
        let out = match ConvBackward
            .prepare::<NoCheckpointing>([xa.node(), wa.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(prep) => {
                let y = flex_forward(&g, xa.primitive(), wa.primitive());
                prep.finish((xa.into_primitive(), wa.into_primitive(), g), y)
            }
            OpsKind::UnTracked(prep) => {
                prep.finish(flex_forward(&g, xa.primitive(), wa.primitive()))
            }
        };
        return Some(Tensor::from_primitive::<Ad>(out));
    }
    let xf = x.clone().try_into_primitive::<Flex>().ok()?;
    let wf = w.clone().try_into_primitive::<Flex>().ok()?;
    Some(Tensor::from_primitive::<Flex>(flex_forward(&g, &xf, &wf)))
}

/// `conv.forward(x)`, through this module's kernels where they apply.
pub fn forward(conv: &Conv2d, x: Tensor<4>) -> Tensor<4> {
    let pad = match conv.padding {
        PaddingConfig2d::Valid => Some([0, 0]),
        PaddingConfig2d::Explicit(top, left, bottom, right) if top == bottom && left == right => {
            Some([top, left])
        }
        _ => None,
    };
    let y = match pad {
        Some(pad) if conv.groups == 1 && conv.dilation == [1, 1] => {
            try_conv(&x, &conv.weight.val(), conv.stride, pad)
        }
        _ => None,
    };
    let Some(y) = y else {
        return conv.forward(x);
    };
    match &conv.bias {
        Some(b) => {
            let o = b.val().dims()[0];
            y + b.val().reshape([1, o, 1, 1])
        }
        None => y,
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use burn::nn::conv::Conv2dConfig;
    use burn::tensor::Device;
    use harl::sim::rng::Rng;

    /// A tensor of values uniform in [-1, 1).
    pub(crate) fn random<const D: usize>(
        rng: &mut Rng,
        shape: [usize; D],
        device: &Device,
    ) -> Tensor<D> {
        let n = shape.iter().product();
        let v: Vec<f32> = (0..n).map(|_| rng.range(-1.0, 1.0) as f32).collect();
        Tensor::from_data(TensorData::new(v, shape), device)
    }

    /// Every element within 1e-4 of the largest magnitude in `b`.
    pub(crate) fn close<const D: usize>(a: Tensor<D>, b: Tensor<D>, what: &str) {
        let a = a.into_data().try_to_vec::<f32>().unwrap();
        let b = b.into_data().try_to_vec::<f32>().unwrap();
        assert_eq!(a.len(), b.len(), "{what}");
        let scale = b.iter().fold(1.0f32, |m, v| m.max(v.abs()));
        for (i, (x, y)) in a.iter().zip(&b).enumerate() {
            assert!(
                (x - y).abs() <= 1e-4 * scale,
                "{what}: element {i}: {x} against {y}"
            );
        }
    }

    /// Values and both gradients agree with burn's own convolution over the shapes the
    /// networks use (7x7 stride 2 stems, 3x3 with and without stride, 1x1 projections
    /// with and without stride, odd sizes, one image and several, bias).
    #[test]
    fn matches_burns_convolution_and_its_gradients() {
        let device = Device::flex().autodiff();
        let mut rng = Rng::new(7);
        let cases = [
            // n, c, h, w, o, k, stride, bias
            (3, 1, 20, 18, 4, 7, 2, false),
            (2, 3, 9, 11, 5, 3, 1, false),
            (1, 4, 10, 10, 6, 3, 1, true),
            (4, 5, 9, 8, 3, 3, 2, false),
            (2, 6, 7, 7, 4, 1, 1, false),
            (3, 6, 8, 9, 4, 1, 2, false),
            (2, 2, 4, 5, 3, 3, 1, true),
            // A kernel wider than the input: taps with no output column inside.
            (1, 2, 2, 2, 3, 7, 2, false),
        ];
        for (n, c, h, w, o, k, stride, bias) in cases {
            let what = format!("n {n} c {c} {h}x{w} o {o} k {k} stride {stride}");
            let p = k / 2;
            let conv = Conv2dConfig::new([c, o], [k, k])
                .with_stride([stride, stride])
                .with_padding(PaddingConfig2d::Explicit(p, p, p, p))
                .with_bias(bias)
                .init(&device);
            let x = random(&mut rng, [n, c, h, w], &device).require_grad();
            let y_ref = conv.forward(x.clone());
            let before = runs();
            let y = forward(&conv, x.clone());
            assert_eq!(runs(), before + 1, "{what}: this module's forward");
            close(y.clone(), y_ref.clone(), &format!("{what}: values"));
            // A loss that weighs every output differently.
            let weights = random(&mut rng, y.dims(), &device);
            let g_ref = (y_ref * weights.clone()).sum().backward();
            let g = (y * weights).sum().backward();
            assert_eq!(runs(), before + 2, "{what}: this module's backward");
            let dx = x.grad(&g).expect("input gradient");
            let dx_ref = x.grad(&g_ref).expect("input gradient");
            close(dx, dx_ref, &format!("{what}: input gradient"));
            let dw = conv.weight.val().grad(&g).expect("weight gradient");
            let dw_ref = conv.weight.val().grad(&g_ref).expect("weight gradient");
            close(dw, dw_ref, &format!("{what}: weight gradient"));
        }
    }

    /// Inputs that are views of larger tensors (a slice of the batch starts at an
    /// offset, a transposed one is strided) give burn's values too.
    #[test]
    fn views_of_larger_tensors_read_their_own_elements() {
        let device = Device::flex();
        let mut rng = Rng::new(9);
        let conv = Conv2dConfig::new([3, 4], [3, 3])
            .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
            .init(&device);
        let big = random(&mut rng, [5, 3, 9, 9], &device);
        let slice = big.clone().slice([2..4, 0..3, 0..9, 0..9]);
        close(forward(&conv, slice.clone()), conv.forward(slice), "slice");
        let swapped = big.swap_dims(2, 3);
        close(
            forward(&conv, swapped.clone()),
            conv.forward(swapped),
            "transposed",
        );
    }

    /// Without autodiff the same kernels run, and give burn's values.
    #[test]
    fn plain_tensors_take_the_same_path() {
        let device = Device::flex();
        let mut rng = Rng::new(8);
        let conv = Conv2dConfig::new([3, 4], [3, 3])
            .with_stride([2, 2])
            .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
            .init(&device);
        let x = random(&mut rng, [2, 3, 13, 12], &device);
        let before = runs();
        close(forward(&conv, x.clone()), conv.forward(x), "plain");
        assert_eq!(runs(), before + 1);
    }
}
