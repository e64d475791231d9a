//! 2-d convolution kernels: NCHW input, weight `[out, in, kh, kw]`,
//! cross-correlation (kernel not flipped), zero padding — PyTorch's
//! convention (spec §4.5). Forward, input gradient and weight gradient.
//!
//! Algorithm: per image, im2col into a `[C·kh·kw, Ho·Wo]` scratch matrix and
//! one faer GEMM on row-major slices (`tensor::matmul::gemm`):
//! - forward      `Y[n] = W · col(X[n])`               `[O, Ho·Wo]`
//! - weight grad  `dW  += dY[n] · col(X[n])ᵀ`          `[O, C·kh·kw]`
//! - input grad   `dX[n] += col2im(Wᵀ · dY[n])`
//!
//! A 1×1 stride-1 unpadded convolution reads the image directly as its column
//! matrix (no copy). The batch is cut into at most [`MAX_CHUNKS`] chunks whose
//! boundaries depend only on the batch size; rayon runs the chunks, each with
//! its own scratch slice (the caller passes one buffer of
//! [`Conv2dGeom::scratch_len`] elements, e.g. from a pool), and every GEMM
//! inside a chunk is sequential (no nested parallelism). The weight gradient
//! is summed per chunk and the chunk partials are added in index order, so
//! every result is bit-identical whatever the thread count.
//!
//! To add a variant (e.g. a direct SIMD kernel for a hot shape): keep the
//! signatures (destination first, scratch passed in), dispatch on
//! [`Conv2dGeom`], and test it against [`conv2d_naive`] below.

use crate::matmul::{gemm, Acc};
use rayon::prelude::*;

/// The batch is split into at most this many chunks (fixed by the batch size
/// alone, so the weight-gradient sum order never depends on the thread count).
pub const MAX_CHUNKS: usize = 8;

/// Sizes of one convolution: input `[n, c, h, w]`, weight `[o, c, kh, kw]`,
/// output `[n, o, ho, wo]` with `ho = (h + 2·pad − kh) / stride + 1`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Conv2dGeom {
    pub n: usize,
    pub c: usize,
    pub h: usize,
    pub w: usize,
    pub o: usize,
    pub kh: usize,
    pub kw: usize,
    pub stride: usize,
    pub pad: usize,
    pub ho: usize,
    pub wo: usize,
}

impl Conv2dGeom {
    /// Geometry from the input and weight shapes.
    ///
    /// # Panics
    /// If the ranks are not 4, the channel counts differ, the stride is 0, or
    /// the padded input is smaller than the kernel.
    #[track_caller]
    pub fn new(x: &[usize], wt: &[usize], stride: usize, pad: usize) -> Self {
        assert!(
            x.len() == 4 && wt.len() == 4,
            "conv2d: input {x:?} and weight {wt:?} must be [N, C, H, W] and [O, C, kh, kw]"
        );
        assert_eq!(
            x[1], wt[1],
            "conv2d: input {x:?} has {} channels, weight {wt:?} expects {}",
            x[1], wt[1]
        );
        assert!(stride > 0, "conv2d: stride must be positive");
        let (h, w, kh, kw) = (x[2], x[3], wt[2], wt[3]);
        assert!(
            kh > 0 && kw > 0 && h + 2 * pad >= kh && w + 2 * pad >= kw,
            "conv2d: kernel {wt:?} does not fit input {x:?} with padding {pad}"
        );
        Self {
            n: x[0],
            c: x[1],
            h,
            w,
            o: wt[0],
            kh,
            kw,
            stride,
            pad,
            ho: (h + 2 * pad - kh) / stride + 1,
            wo: (w + 2 * pad - kw) / stride + 1,
        }
    }

    /// Output shape `[n, o, ho, wo]`.
    pub fn out_shape(&self) -> [usize; 4] {
        [self.n, self.o, self.ho, self.wo]
    }

    /// Rows of the column matrix: `c · kh · kw`.
    pub fn ck(&self) -> usize {
        self.c * self.kh * self.kw
    }

    /// Output pixels per channel: `ho · wo`.
    pub fn hw_out(&self) -> usize {
        self.ho * self.wo
    }

    /// Whether the input can serve as its own column matrix (1×1, stride 1, no padding).
    pub fn pointwise(&self) -> bool {
        self.kh == 1 && self.kw == 1 && self.stride == 1 && self.pad == 0
    }

    /// Images per chunk (see [`MAX_CHUNKS`]).
    pub fn chunk_len(&self) -> usize {
        self.n.div_ceil(MAX_CHUNKS).max(1)
    }

    /// Number of batch chunks.
    pub fn chunks(&self) -> usize {
        self.n.div_ceil(self.chunk_len())
    }

    /// Elements of the column scratch one chunk uses (at least 1).
    fn col_len(&self) -> usize {
        if self.pointwise() {
            1
        } else {
            self.ck() * self.hw_out()
        }
    }

    /// Scratch elements the forward and backward kernels need.
    pub fn scratch_len(&self) -> usize {
        self.chunks() * self.col_len()
    }

    /// Elements of the per-chunk weight-gradient partials of [`conv2d_backward`].
    pub fn partials_len(&self) -> usize {
        self.chunks() * self.o * self.ck()
    }
}

/// Output columns `[ox0, ox1)` whose input column `ox·s + j − pad` is inside the image.
fn valid_cols(j: usize, g: &Conv2dGeom) -> (usize, usize) {
    let (s, p) = (g.stride, g.pad);
    let lo = if p > j { (p - j).div_ceil(s) } else { 0 };
    let hi = if g.w + p > j {
        ((g.w - 1 + p - j) / s + 1).min(g.wo)
    } else {
        0
    };
    (lo.min(hi), hi)
}

/// Input row of output row `oy` for kernel row `i`, if inside the image.
fn input_row(oy: usize, i: usize, g: &Conv2dGeom) -> Option<usize> {
    (oy * g.stride + i)
        .checked_sub(g.pad)
        .filter(|&iy| iy < g.h)
}

/// Column matrix of one image: `col[(c·kh + i)·kw + j, oy·wo + ox] =
/// x[c, oy·s + i − pad, ox·s + j − pad]` (0 outside the image).
///
/// # Panics
/// If `col` or `x` has the wrong length.
#[track_caller]
pub fn im2col(col: &mut [f32], x: &[f32], g: &Conv2dGeom) {
    let hw = g.hw_out();
    assert_eq!(col.len(), g.ck() * hw, "im2col: column buffer length");
    assert_eq!(x.len(), g.c * g.h * g.w, "im2col: image length");
    for (row, dst) in col.chunks_exact_mut(hw).enumerate() {
        let (c, i, j) = (row / (g.kh * g.kw), row / g.kw % g.kh, row % g.kw);
        let (ox0, ox1) = valid_cols(j, g);
        let img = &x[c * g.h * g.w..(c + 1) * g.h * g.w];
        for (oy, d) in dst.chunks_exact_mut(g.wo).enumerate() {
            let Some(iy) = input_row(oy, i, g) else {
                d.fill(0.0);
                continue;
            };
            let src = &img[iy * g.w..(iy + 1) * g.w];
            d[..ox0].fill(0.0);
            d[ox1..].fill(0.0);
            if ox0 == ox1 {
                continue;
            }
            let ix0 = ox0 * g.stride + j - g.pad;
            if g.stride == 1 {
                d[ox0..ox1].copy_from_slice(&src[ix0..ix0 + ox1 - ox0]);
            } else {
                for (k, v) in d[ox0..ox1].iter_mut().enumerate() {
                    *v = src[ix0 + k * g.stride];
                }
            }
        }
    }
}

/// Adjoint of [`im2col`]: `dx[c, iy, ix] += col[...]` for every column entry
/// that reads that pixel.
///
/// # Panics
/// If `col` or `dx` has the wrong length.
#[track_caller]
pub fn col2im_add(dx: &mut [f32], col: &[f32], g: &Conv2dGeom) {
    let hw = g.hw_out();
    assert_eq!(col.len(), g.ck() * hw, "col2im_add: column buffer length");
    assert_eq!(dx.len(), g.c * g.h * g.w, "col2im_add: image length");
    for (row, src) in col.chunks_exact(hw).enumerate() {
        let (c, i, j) = (row / (g.kh * g.kw), row / g.kw % g.kh, row % g.kw);
        let (ox0, ox1) = valid_cols(j, g);
        if ox0 == ox1 {
            continue;
        }
        let img = &mut dx[c * g.h * g.w..(c + 1) * g.h * g.w];
        for (oy, s) in src.chunks_exact(g.wo).enumerate() {
            let Some(iy) = input_row(oy, i, g) else {
                continue;
            };
            let d = &mut img[iy * g.w..(iy + 1) * g.w];
            let ix0 = ox0 * g.stride + j - g.pad;
            if g.stride == 1 {
                for (a, b) in d[ix0..ix0 + ox1 - ox0].iter_mut().zip(&s[ox0..ox1]) {
                    *a += b;
                }
            } else {
                for (k, b) in s[ox0..ox1].iter().enumerate() {
                    d[ix0 + k * g.stride] += b;
                }
            }
        }
    }
}

#[track_caller]
fn check_lengths(g: &Conv2dGeom, x: usize, w: usize, y: usize, scratch: usize) {
    assert_eq!(x, g.n * g.c * g.h * g.w, "conv2d: input length for {g:?}");
    assert_eq!(w, g.o * g.ck(), "conv2d: weight length for {g:?}");
    assert_eq!(y, g.n * g.o * g.hw_out(), "conv2d: output length for {g:?}");
    assert!(
        scratch >= g.scratch_len(),
        "conv2d: scratch of {scratch} elements, {} needed",
        g.scratch_len()
    );
}

/// `out = conv2d(x, w) + bias`, out `[n, o, ho, wo]` (overwritten).
///
/// `scratch` needs [`Conv2dGeom::scratch_len`] elements (contents ignored).
///
/// # Panics
/// If a slice length does not match `g`.
#[track_caller]
pub fn conv2d_forward(
    out: &mut [f32],
    x: &[f32],
    w: &[f32],
    bias: Option<&[f32]>,
    g: &Conv2dGeom,
    scratch: &mut [f32],
) {
    check_lengths(g, x.len(), w.len(), out.len(), scratch.len());
    if let Some(b) = bias {
        assert_eq!(
            b.len(),
            g.o,
            "conv2d: bias has {} entries for {g:?}",
            b.len()
        );
    }
    if g.n == 0 {
        return;
    }
    let (cl, in_img, out_img) = (g.chunk_len(), g.c * g.h * g.w, g.o * g.hw_out());
    out.par_chunks_mut(cl * out_img)
        .zip(x.par_chunks(cl * in_img))
        .zip(scratch.par_chunks_mut(g.col_len()))
        .for_each(|((out, x), col)| {
            for (y, xi) in out.chunks_exact_mut(out_img).zip(x.chunks_exact(in_img)) {
                let cols: &[f32] = if g.pointwise() {
                    xi
                } else {
                    im2col(col, xi, g);
                    col
                };
                let acc = match bias {
                    Some(b) => {
                        for (row, &bv) in y.chunks_exact_mut(g.hw_out()).zip(b) {
                            row.fill(bv);
                        }
                        Acc::Add
                    }
                    None => Acc::Replace,
                };
                let (m, k, n) = (g.o, g.ck(), g.hw_out());
                gemm(y, acc, w, false, cols, false, m, k, n, 1.0, faer::Par::Seq);
            }
        });
}

/// Gradients of a convolution, accumulated: `dx += ∂L/∂x`, `dw += ∂L/∂w`
/// (either may be skipped), from `dy` `[n, o, ho, wo]`.
///
/// `scratch` needs [`Conv2dGeom::scratch_len`] and `partials`
/// [`Conv2dGeom::partials_len`] elements (contents ignored). The weight
/// gradient is summed per fixed batch chunk, then the chunks in index order.
///
/// # Panics
/// If a slice length does not match `g`.
#[allow(clippy::too_many_arguments)]
#[track_caller]
pub fn conv2d_backward(
    dx: Option<&mut [f32]>,
    dw: Option<&mut [f32]>,
    dy: &[f32],
    x: &[f32],
    w: &[f32],
    g: &Conv2dGeom,
    scratch: &mut [f32],
    partials: &mut [f32],
) {
    check_lengths(g, x.len(), w.len(), dy.len(), scratch.len());
    if let Some(d) = &dx {
        assert_eq!(d.len(), x.len(), "conv2d backward: dx length for {g:?}");
    }
    if let Some(d) = &dw {
        assert_eq!(d.len(), w.len(), "conv2d backward: dw length for {g:?}");
        assert!(
            partials.len() >= g.partials_len(),
            "conv2d backward: partials of {} elements, {} needed",
            partials.len(),
            g.partials_len()
        );
    }
    if g.n == 0 || (dx.is_none() && dw.is_none()) {
        return;
    }
    let (cl, in_img, out_img, wlen) = (g.chunk_len(), g.c * g.h * g.w, g.o * g.hw_out(), w.len());
    let want_dw = dw.is_some();
    // One job per chunk; built sequentially (at most MAX_CHUNKS entries).
    let mut dx_chunks = dx.map(|d| d.chunks_mut(cl * in_img));
    let mut part_chunks = partials[..if want_dw { g.partials_len() } else { 0 }].chunks_mut(wlen);
    let jobs: Vec<_> = dy
        .chunks(cl * out_img)
        .zip(x.chunks(cl * in_img))
        .zip(scratch.chunks_mut(g.col_len()))
        .map(|((dy, x), col)| {
            let dxc = dx_chunks
                .as_mut()
                .map(|it| it.next().expect("one dx chunk per job"));
            let part = if want_dw { part_chunks.next() } else { None };
            (dy, x, col, dxc, part)
        })
        .collect();
    jobs.into_par_iter()
        .for_each(|(dy, x, col, dxc, part)| backward_chunk(dy, x, w, col, dxc, part, g));
    if let Some(dw) = dw {
        for p in partials[..g.partials_len()].chunks_exact(wlen) {
            for (a, b) in dw.iter_mut().zip(p) {
                *a += b;
            }
        }
    }
}

/// One batch chunk of [`conv2d_backward`]: `part` is overwritten with this
/// chunk's weight gradient, `dx` accumulated.
fn backward_chunk(
    dy: &[f32],
    x: &[f32],
    w: &[f32],
    col: &mut [f32],
    mut dx: Option<&mut [f32]>,
    mut part: Option<&mut [f32]>,
    g: &Conv2dGeom,
) {
    let (in_img, out_img) = (g.c * g.h * g.w, g.o * g.hw_out());
    let (o, ck, hw) = (g.o, g.ck(), g.hw_out());
    let seq = faer::Par::Seq;
    if let Some(p) = part.as_deref_mut() {
        p.fill(0.0);
    }
    for (i, dyi) in dy.chunks_exact(out_img).enumerate() {
        let xi = &x[i * in_img..(i + 1) * in_img];
        if let Some(p) = part.as_deref_mut() {
            let cols: &[f32] = if g.pointwise() {
                xi
            } else {
                im2col(col, xi, g);
                col
            };
            // dW [o, ck] += dY[n] [o, hw] · colᵀ [hw, ck]
            gemm(p, Acc::Add, dyi, false, cols, true, o, hw, ck, 1.0, seq);
        }
        if let Some(dx) = dx.as_deref_mut() {
            let dxi = &mut dx[i * in_img..(i + 1) * in_img];
            // dcol [ck, hw] = Wᵀ [ck, o] · dY[n] [o, hw]
            if g.pointwise() {
                gemm(dxi, Acc::Add, w, true, dyi, false, ck, o, hw, 1.0, seq);
            } else {
                gemm(col, Acc::Replace, w, true, dyi, false, ck, o, hw, 1.0, seq);
                col2im_add(dxi, col, g);
            }
        }
    }
}

/// `db[o] += Σ_{n, y, x} dy[n, o, y, x]` (f64 accumulation, sequential, so
/// deterministic).
///
/// # Panics
/// If the lengths do not match `g`.
#[track_caller]
pub fn conv2d_bias_grad(db: &mut [f32], dy: &[f32], g: &Conv2dGeom) {
    assert_eq!(db.len(), g.o, "conv2d bias grad: db length for {g:?}");
    assert_eq!(
        dy.len(),
        g.n * g.o * g.hw_out(),
        "conv2d bias grad: dy length"
    );
    let hw = g.hw_out();
    for (o, d) in db.iter_mut().enumerate() {
        let mut acc = 0f64;
        for img in dy.chunks_exact(g.o * hw) {
            acc += img[o * hw..(o + 1) * hw]
                .iter()
                .map(|&v| v as f64)
                .sum::<f64>();
        }
        *d += acc as f32;
    }
}

/// Reference direct convolution (f64 accumulation), for tests.
pub fn conv2d_naive(x: &[f32], w: &[f32], bias: Option<&[f32]>, g: &Conv2dGeom) -> Vec<f32> {
    let mut out = vec![0.0; g.n * g.o * g.hw_out()];
    for n in 0..g.n {
        for o in 0..g.o {
            for oy in 0..g.ho {
                for ox in 0..g.wo {
                    let mut s = bias.map_or(0.0, |b| b[o] as f64);
                    for c in 0..g.c {
                        for i in 0..g.kh {
                            for j in 0..g.kw {
                                let iy = (oy * g.stride + i) as isize - g.pad as isize;
                                let ix = (ox * g.stride + j) as isize - g.pad as isize;
                                if iy < 0 || ix < 0 || iy >= g.h as isize || ix >= g.w as isize {
                                    continue;
                                }
                                let xv = x[((n * g.c + c) * g.h + iy as usize) * g.w + ix as usize];
                                let wv = w[((o * g.c + c) * g.kh + i) * g.kw + j];
                                s += xv as f64 * wv as f64;
                            }
                        }
                    }
                    out[((n * g.o + o) * g.ho + oy) * g.wo + ox] = s as f32;
                }
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn rnd(len: usize, seed: u64) -> Vec<f32> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..len).map(|_| rng.random_range(-1.0..1.0)).collect()
    }

    /// (input shape, weight shape, stride, pad) covering every kernel the agents use.
    const CASES: [([usize; 4], [usize; 4], usize, usize); 7] = [
        ([2, 3, 9, 8], [4, 3, 3, 3], 2, 1),
        ([3, 2, 7, 7], [5, 2, 3, 3], 1, 1),
        ([2, 4, 5, 6], [3, 4, 1, 1], 1, 0),
        ([2, 2, 15, 13], [3, 2, 7, 7], 2, 3),
        ([2, 3, 10, 9], [2, 3, 4, 4], 2, 1),
        ([1, 2, 6, 6], [2, 2, 2, 3], 3, 2),
        ([9, 2, 5, 5], [3, 2, 3, 3], 2, 0),
    ];

    fn forward(x: &[f32], w: &[f32], b: Option<&[f32]>, g: &Conv2dGeom) -> Vec<f32> {
        let mut out = vec![f32::NAN; g.n * g.o * g.hw_out()];
        let mut scratch = vec![f32::NAN; g.scratch_len()];
        conv2d_forward(&mut out, x, w, b, g, &mut scratch);
        out
    }

    fn backward(dy: &[f32], x: &[f32], w: &[f32], g: &Conv2dGeom) -> (Vec<f32>, Vec<f32>) {
        let (mut dx, mut dw) = (vec![0.0; x.len()], vec![0.0; w.len()]);
        let mut scratch = vec![f32::NAN; g.scratch_len()];
        let mut partials = vec![f32::NAN; g.partials_len()];
        conv2d_backward(
            Some(&mut dx),
            Some(&mut dw),
            dy,
            x,
            w,
            g,
            &mut scratch,
            &mut partials,
        );
        (dx, dw)
    }

    #[test]
    fn forward_matches_direct_convolution() {
        for (k, (xs, ws, s, p)) in CASES.into_iter().enumerate() {
            let g = Conv2dGeom::new(&xs, &ws, s, p);
            let x = rnd(xs.iter().product(), 10 + k as u64);
            let w = rnd(ws.iter().product(), 20 + k as u64);
            let b = rnd(ws[0], 30 + k as u64);
            for bias in [None, Some(&b[..])] {
                let got = forward(&x, &w, bias, &g);
                let want = conv2d_naive(&x, &w, bias, &g);
                for (a, e) in got.iter().zip(&want) {
                    assert!((a - e).abs() < 1e-5, "case {k}: {a} vs {e}");
                }
            }
        }
    }

    /// ⟨dy, conv(x, w)⟩ is bilinear, so the backward kernels must satisfy
    /// ⟨dx, δx⟩ = ⟨dy, conv(δx, w)⟩ and ⟨dw, δw⟩ = ⟨dy, conv(x, δw)⟩.
    #[test]
    fn backward_is_the_adjoint_of_forward() {
        let dot = |a: &[f32], b: &[f32]| -> f64 {
            a.iter().zip(b).map(|(&p, &q)| p as f64 * q as f64).sum()
        };
        for (k, (xs, ws, s, p)) in CASES.into_iter().enumerate() {
            let g = Conv2dGeom::new(&xs, &ws, s, p);
            let x = rnd(xs.iter().product(), 40 + k as u64);
            let w = rnd(ws.iter().product(), 50 + k as u64);
            let dy = rnd(g.n * g.o * g.hw_out(), 60 + k as u64);
            let (dx, dw) = backward(&dy, &x, &w, &g);
            let ddx = rnd(x.len(), 70 + k as u64);
            let ddw = rnd(w.len(), 80 + k as u64);
            let lhs = dot(&dx, &ddx);
            let rhs = dot(&dy, &conv2d_naive(&ddx, &w, None, &g));
            assert!(
                (lhs - rhs).abs() < 1e-4 * (1.0 + rhs.abs()),
                "case {k} dx: {lhs} vs {rhs}"
            );
            let lhs = dot(&dw, &ddw);
            let rhs = dot(&dy, &conv2d_naive(&x, &ddw, None, &g));
            assert!(
                (lhs - rhs).abs() < 1e-4 * (1.0 + rhs.abs()),
                "case {k} dw: {lhs} vs {rhs}"
            );
        }
    }

    #[test]
    fn results_are_bit_identical_across_thread_counts() {
        let xs = [11, 3, 9, 9];
        let ws = [4, 3, 3, 3];
        let g = Conv2dGeom::new(&xs, &ws, 2, 1);
        let x = rnd(xs.iter().product(), 1);
        let w = rnd(ws.iter().product(), 2);
        let dy = rnd(g.n * g.o * g.hw_out(), 3);
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .expect("a local thread pool");
            pool.install(|| (forward(&x, &w, None, &g), backward(&dy, &x, &w, &g)))
        };
        let one = run(1);
        let two = run(2);
        let three = run(3);
        assert!(
            one == two && two == three,
            "conv results depend on the thread count"
        );
    }

    #[test]
    fn bias_grad_sums_over_batch_and_pixels() {
        let g = Conv2dGeom::new(&[2, 1, 3, 3], &[2, 1, 3, 3], 1, 1);
        let dy: Vec<f32> = (0..g.n * g.o * g.hw_out()).map(|i| i as f32).collect();
        let mut db = vec![1.0, 1.0];
        conv2d_bias_grad(&mut db, &dy, &g);
        // channel 0: 0..9 and 18..27; channel 1: 9..18 and 27..36
        assert_eq!(db, vec![1.0 + 36.0 + 198.0, 1.0 + 117.0 + 279.0]);
    }

    #[test]
    #[should_panic(expected = "has 3 channels, weight [16, 4, 3, 3] expects 4")]
    fn channel_mismatch_names_both_shapes() {
        let _ = Conv2dGeom::new(&[32, 3, 56, 56], &[16, 4, 3, 3], 2, 1);
    }

    #[test]
    fn output_size_follows_pytorch() {
        let g = Conv2dGeom::new(&[1, 12, 56, 56], &[32, 12, 3, 3], 2, 1);
        assert_eq!(g.out_shape(), [1, 32, 28, 28]);
        let g = Conv2dGeom::new(&[1, 3, 64, 64], &[8, 3, 7, 7], 2, 0);
        assert_eq!(g.out_shape(), [1, 8, 29, 29]);
        let g = Conv2dGeom::new(&[1, 3, 15, 15], &[8, 3, 4, 4], 2, 1);
        assert_eq!(g.out_shape(), [1, 8, 7, 7]);
    }
}
