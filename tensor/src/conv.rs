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
//! matrix (no copy).
//!
//! Small outputs (FiLM's and the third encoder conv's 7×7) make these GEMMs
//! thin: 49 columns per image, and a weight gradient whose inner dimension is
//! 49. So images are taken [`Conv2dGeom::group`] at a time: their column
//! matrices sit side by side in one `[C·kh·kw, G·Ho·Wo]` matrix, and each
//! GEMM covers the whole group (the output or `dY` goes through a
//! `[O, G·Ho·Wo]` staging matrix, copied to or from NCHW). The group size
//! depends only on the geometry, so the sums stay in a fixed order.
//!
//! The batch is cut into at most [`MAX_CHUNKS`] chunks whose boundaries
//! depend only on the batch size; rayon runs the chunks, each with
//! its own scratch slice (the caller passes one buffer of
//! [`Conv2dGeom::scratch_len`] elements, e.g. from a pool), and every GEMM
//! inside a chunk is sequential (no nested parallelism). The weight gradient
//! is summed per chunk and the chunk partials are added in index order, so
//! every result is bit-identical whatever the thread count.
//!
//! 3×3 stride-1 pad-1 convolutions with enough channels and images (FiLM's
//! 64 → 64 at 7×7) run as Winograd F(2×2, 3×3) instead, in
//! [`crate::winograd`], with the same chunks and the same fixed sum order.
//! On AVX-512 the forward of a 3×3 stride-2 pad-1 convolution (the
//! encoder's) skips im2col: [`crate::direct`] reads the input's phase
//! planes in place ([`Conv2dGeom::direct`]); its backward stays here.
//!
//! To add a variant (e.g. a direct SIMD kernel for a hot shape): keep the
//! signatures (destination first, scratch passed in), dispatch on
//! [`Conv2dGeom`], and test it against [`conv2d_naive`] below.

#[cfg(all(target_arch = "x86_64", target_feature = "avx2"))]
use crate::lanes::{lane_mask, load_lanes, store_lanes};
use crate::matmul::{gemm_in, Acc};
use rayon::prelude::*;
use wide::f32x8;

/// The batch is split into at most this many chunks (fixed by the batch size
/// alone, so the weight-gradient sum order never depends on the thread count).
pub const MAX_CHUNKS: usize = 8;

/// Columns one GEMM should get at least: images are grouped until their
/// outputs reach this many pixels (see [`Conv2dGeom::group`]). Chosen by
/// measurement (`film/fwd_bwd/1280`, DEVELOPERS.md); the kernel policy's
/// `cols=N` overrides it for such measurements (`cols=1` = one image per
/// GEMM, the kernels before grouping).
pub const GROUP_COLS: usize = 256;

/// Sizes of one convolution: input `[n, c, h, w]`, weight `[o, c, kh, kw]`,
/// output `[n, o, ho, wo]` with `ho = (h + 2·pad − kh) / stride + 1`; and
/// the kernels it runs on (the process's policy unless
/// [`Conv2dGeom::with_kernels`] said otherwise), which its scratch sizes
/// follow.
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
    pub kernels: crate::policy::Kernels,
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
            kernels: crate::policy::Kernels::current(),
        }
    }

    /// The same convolution on explicit kernels (a test of every variant
    /// in one process). The direct forward still needs its shape and a CPU
    /// with AVX-512F ([`Conv2dGeom::direct`]).
    ///
    /// # Panics
    /// If this CPU cannot execute `kernels.gemm` or its precision's
    /// kernel, or `conv_cols` is 0.
    #[track_caller]
    pub fn with_kernels(self, kernels: crate::policy::Kernels) -> Self {
        assert!(
            crate::policy::cpu_runs(kernels.gemm)
                && kernels.isa().is_none_or(crate::sgemm::cpu_runs_isa)
                && kernels.conv_cols >= 1,
            "Conv2dGeom::with_kernels({kernels}): this CPU cannot execute it"
        );
        Self { kernels, ..self }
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

    /// Images per chunk (see [`MAX_CHUNKS`]); at least
    /// [`crate::winograd::LANES`] on the Winograd path, whose vectors hold
    /// one image per lane.
    pub fn chunk_len(&self) -> usize {
        let even = self.n.div_ceil(MAX_CHUNKS).max(1);
        if self.winograd() {
            even.max(crate::winograd::LANES)
        } else {
            even
        }
    }

    /// Number of batch chunks.
    pub fn chunks(&self) -> usize {
        self.n.div_ceil(self.chunk_len())
    }

    /// Images per GEMM: enough that the group's output pixels reach
    /// [`GROUP_COLS`], at most a chunk; 1 when one image already has that many.
    pub fn group(&self) -> usize {
        self.group_for(self.kernels.conv_cols)
    }

    fn group_for(&self, cols: usize) -> usize {
        let hw = self.hw_out().max(1);
        if hw >= cols {
            1
        } else {
            cols.div_ceil(hw).min(self.chunk_len())
        }
    }

    /// Elements of the column scratch one chunk uses (at least 1): the
    /// group's column matrix (none for a single pointwise image, which is its
    /// own), the phase planes of one image, and for a group the `[O, G·hw]`
    /// staging matrix of its outputs or output gradients.
    fn col_len(&self) -> usize {
        if self.winograd() {
            return self.wino_scratch();
        }
        if self.direct() {
            // The forward's direct kernel, the backward's im2col.
            return self.direct_scratch().max(self.im2col_len());
        }
        self.im2col_len()
    }

    /// [`Conv2dGeom::col_len`] of the im2col kernels.
    fn im2col_len(&self) -> usize {
        let gr = self.group();
        let cols = gr * self.hw_out();
        if gr == 1 {
            if self.pointwise() {
                1
            } else {
                self.ck() * self.hw_out() + self.phase_len()
            }
        } else {
            self.ck() * cols + self.phase_len() + self.o * cols
        }
    }

    /// Scratch elements the forward and backward kernels need.
    pub fn scratch_len(&self) -> usize {
        self.chunks() * self.col_len()
    }

    /// Scratch elements of the `_pre` kernels ([`InputAffine`]): the above
    /// plus, per chunk, room for the transformed images of one GEMM (the
    /// whole chunk on the Winograd path).
    pub fn scratch_len_pre(&self) -> usize {
        self.chunks() * (self.col_len() + self.stage_len())
    }

    /// Elements of one chunk's staging buffer for an [`InputAffine`].
    fn stage_len(&self) -> usize {
        let img = self.c * self.h * self.w;
        if self.winograd() {
            self.chunk_len() * img
        } else {
            self.group() * img
        }
    }

    /// Elements of the per-chunk weight-gradient partials of [`conv2d_backward`].
    pub fn partials_len(&self) -> usize {
        self.chunks() * self.partial_len()
    }

    /// Elements of one chunk's weight-gradient partial (the Winograd path
    /// keeps it in transformed form).
    fn partial_len(&self) -> usize {
        if self.winograd() {
            self.wino_partial()
        } else {
            self.o * self.ck()
        }
    }
}

/// Phase (residue class) and shift of kernel tap `t` along one axis: input
/// index `s·o + t − pad = s·(o + shift) + phase`.
fn tap(t: usize, g: &Conv2dGeom) -> (usize, isize) {
    let d = t as isize - g.pad as isize;
    let s = g.stride as isize;
    (d.rem_euclid(s) as usize, d.div_euclid(s))
}

/// Output indices `[lo, hi)` (of `n_out`) whose source `o + shift` lies in `[0, n_src)`.
fn valid_range(shift: isize, n_src: usize, n_out: usize) -> (usize, usize) {
    let lo = (-shift).clamp(0, n_out as isize) as usize;
    let hi = (n_src as isize - shift).clamp(0, n_out as isize) as usize;
    (lo, hi.max(lo))
}

impl Conv2dGeom {
    /// Side lengths of one phase plane: `ceil(h / s)`, `ceil(w / s)`.
    fn phase_dims(&self) -> (usize, usize) {
        (self.h.div_ceil(self.stride), self.w.div_ceil(self.stride))
    }

    /// Elements of the phase planes of one image (0 for stride 1, which
    /// reads the image itself, and for the direct 3×3/2 path).
    fn phase_len(&self) -> usize {
        if self.stride == 1 || self.is_k3s2p1_even() {
            0
        } else {
            let (hp, wp) = self.phase_dims();
            self.c * self.stride * self.stride * hp * wp
        }
    }
}

/// Phase planes of one image: `p[((c·s + py)·s + px), a, b] = x[c, s·a + py,
/// s·b + px]` (0 past the edge), so every stride-`s` kernel tap reads a
/// contiguous run of one plane. Stride 1 is the image itself.
fn to_phases<'a>(buf: &'a mut [f32], x: &'a [f32], g: &Conv2dGeom) -> &'a [f32] {
    let s = g.stride;
    if s == 1 {
        return x;
    }
    let (hp, wp) = g.phase_dims();
    let plane = hp * wp;
    let buf = &mut buf[..g.phase_len()];
    for c in 0..g.c {
        let img = &x[c * g.h * g.w..(c + 1) * g.h * g.w];
        let planes = &mut buf[c * s * s * plane..(c + 1) * s * s * plane];
        // Input rows in order (a sequential read stream); each row is split
        // into its `s` column phases.
        for (y, row) in img.chunks_exact(g.w).enumerate() {
            let (py, a) = (y % s, y / s);
            if s == 2 {
                let (e, o) = planes[py * 2 * plane..(py * 2 + 2) * plane].split_at_mut(plane);
                let (e, o) = (&mut e[a * wp..(a + 1) * wp], &mut o[a * wp..(a + 1) * wp]);
                let pairs = row.chunks_exact(2);
                if let Some(&last) = pairs.remainder().first() {
                    (e[wp - 1], o[wp - 1]) = (last, 0.0);
                }
                for ((ev, ov), p) in e.iter_mut().zip(o.iter_mut()).zip(pairs) {
                    (*ev, *ov) = (p[0], p[1]);
                }
                continue;
            }
            for px in 0..s {
                let dst = &mut planes[(py * s + px) * plane + a * wp..][..wp];
                for (b, d) in dst.iter_mut().enumerate() {
                    let xi = s * b + px;
                    *d = if xi < g.w { row[xi] } else { 0.0 };
                }
            }
        }
        // Phase rows past the bottom edge read padding.
        for py in 0..s {
            for a in g.h.saturating_sub(py).div_ceil(s)..hp {
                for px in 0..s {
                    planes[(py * s + px) * plane + a * wp..][..wp].fill(0.0);
                }
            }
        }
    }
    buf
}

/// Adjoint of [`to_phases`]: `dx[c, y, x] (+)= p[...]` for every pixel; with
/// `overwrite` the image gradient is written instead of added to.
fn from_phases_add(dx: &mut [f32], planes: &[f32], g: &Conv2dGeom, overwrite: bool) {
    let s = g.stride;
    let (hp, wp) = g.phase_dims();
    let plane = hp * wp;
    for c in 0..g.c {
        let img = &mut dx[c * g.h * g.w..(c + 1) * g.h * g.w];
        let planes = &planes[c * s * s * plane..(c + 1) * s * s * plane];
        for (y, row) in img.chunks_exact_mut(g.w).enumerate() {
            let (py, a) = (y % s, y / s);
            if s == 2 {
                let e = &planes[(py * 2) * plane + a * wp..][..wp];
                let o = &planes[(py * 2 + 1) * plane + a * wp..][..wp];
                let mut pairs = row.chunks_exact_mut(2);
                for ((d, &ev), &ov) in (&mut pairs).zip(e).zip(o) {
                    if overwrite {
                        d[0] = ev;
                        d[1] = ov;
                    } else {
                        d[0] += ev;
                        d[1] += ov;
                    }
                }
                if let Some(d) = pairs.into_remainder().first_mut() {
                    let v = e[g.w / 2];
                    *d = if overwrite { v } else { *d + v };
                }
                continue;
            }
            for (xi, d) in row.iter_mut().enumerate() {
                let v = planes[((py * s) + xi % s) * plane + a * wp + xi / s];
                *d = if overwrite { v } else { *d + v };
            }
        }
    }
}

/// Column matrix of one image from its phase planes (see [`to_phases`]):
/// `col[(c·kh + i)·kw + j, oy·wo + ox] = x[c, oy·s + i − pad, ox·s + j − pad]`
/// (0 outside the image). Row `r` starts at `col[r·ld]` (`ld ≥ ho·wo`, so
/// several images can sit side by side).
fn im2col_planes(col: &mut [f32], ld: usize, planes: &[f32], g: &Conv2dGeom) {
    let (s, wo) = (g.stride, g.wo);
    let (hp, wp) = if s == 1 { (g.h, g.w) } else { g.phase_dims() };
    let plane = hp * wp;
    for c in 0..g.c {
        for i in 0..g.kh {
            let (py, da) = tap(i, g);
            let (oy0, oy1) = valid_range(da, hp, g.ho);
            for j in 0..g.kw {
                let (px, db) = tap(j, g);
                let (ox0, ox1) = valid_range(db, wp, wo);
                let row = (c * g.kh + i) * g.kw + j;
                let dst = &mut col[row * ld..row * ld + g.hw_out()];
                let src = &planes[((c * s + py) * s + px) * plane..][..plane];
                dst[..oy0 * wo].fill(0.0);
                dst[oy1 * wo..].fill(0.0);
                if oy0 == oy1 {
                    continue;
                }
                if wp == wo {
                    // Rows of the plane and of the output have the same width,
                    // so the whole tap is one shifted contiguous copy; the
                    // columns that wrapped around to the neighbouring row are
                    // the padded ones and are zeroed after.
                    let (d0, d1, s0) = flat_span(oy0, oy1, da, db, wo, plane);
                    dst[oy0 * wo + d0..oy0 * wo + d1].copy_from_slice(&src[s0..s0 + d1 - d0]);
                    // The part of the span outside the plane (only at its ends).
                    dst[oy0 * wo..oy0 * wo + d0].fill(0.0);
                    dst[oy0 * wo + d1..oy1 * wo].fill(0.0);
                    zero_edge_columns(&mut dst[oy0 * wo..oy1 * wo], wo, ox0, ox1);
                    continue;
                }
                for oy in oy0..oy1 {
                    let d = &mut dst[oy * wo..(oy + 1) * wo];
                    let a = (oy as isize + da) as usize;
                    let r = &src[a * wp..(a + 1) * wp];
                    d[..ox0].fill(0.0);
                    d[ox1..].fill(0.0);
                    let b0 = (ox0 as isize + db) as usize;
                    d[ox0..ox1].copy_from_slice(&r[b0..b0 + ox1 - ox0]);
                }
            }
        }
    }
}

/// For a tap whose rows `[oy0, oy1)` read a plane of the output's width:
/// the offsets `[d0, d1)`, relative to output pixel `oy0·wo`, whose flat
/// source index `(oy + da)·wo + ox + db` lies inside the plane, and the
/// source index of `d0`.
fn flat_span(
    oy0: usize,
    oy1: usize,
    da: isize,
    db: isize,
    wo: usize,
    plane: usize,
) -> (usize, usize, usize) {
    let f0 = (oy0 as isize + da) * wo as isize + db;
    let len = ((oy1 - oy0) * wo) as isize;
    let d0 = (-f0).clamp(0, len);
    let d1 = (plane as isize - f0).clamp(d0, len);
    (d0 as usize, d1 as usize, (f0 + d0) as usize)
}

/// Zero columns `[0, ox0)` and `[ox1, wo)` of every `wo`-wide row of `rows`
/// (a column at a time: the runs are one or two values, too short for `memset`).
fn zero_edge_columns(rows: &mut [f32], wo: usize, ox0: usize, ox1: usize) {
    for col in (0..ox0).chain(ox1..wo) {
        for v in rows[col..].iter_mut().step_by(wo) {
            *v = 0.0;
        }
    }
}

/// Adjoint of [`im2col_planes`]: `planes[...] += col[...]` (planes must be
/// zeroed or hold a gradient already). Entries of `col` that read padding
/// may be zeroed (it is scratch).
fn col2im_planes_add(planes: &mut [f32], col: &mut [f32], ld: usize, g: &Conv2dGeom) {
    let (s, wo) = (g.stride, g.wo);
    let (hp, wp) = if s == 1 { (g.h, g.w) } else { g.phase_dims() };
    let plane = hp * wp;
    for c in 0..g.c {
        for i in 0..g.kh {
            let (py, da) = tap(i, g);
            let (oy0, oy1) = valid_range(da, hp, g.ho);
            for j in 0..g.kw {
                let (px, db) = tap(j, g);
                let (ox0, ox1) = valid_range(db, wp, wo);
                let row = (c * g.kh + i) * g.kw + j;
                let src = &mut col[row * ld..row * ld + g.hw_out()];
                let dst = &mut planes[((c * s + py) * s + px) * plane..][..plane];
                if oy0 == oy1 {
                    continue;
                }
                if wp == wo {
                    // One contiguous add per tap, as in `im2col_planes`; the
                    // padded columns (scratch) are zeroed first so the wrapped
                    // ones add nothing.
                    zero_edge_columns(&mut src[oy0 * wo..oy1 * wo], wo, ox0, ox1);
                    let (d0, d1, s0) = flat_span(oy0, oy1, da, db, wo, plane);
                    add_run(
                        &mut dst[s0..s0 + d1 - d0],
                        &src[oy0 * wo + d0..oy0 * wo + d1],
                    );
                    continue;
                }
                for oy in oy0..oy1 {
                    let a = (oy as isize + da) as usize;
                    let b0 = (ox0 as isize + db) as usize;
                    let d = &mut dst[a * wp + b0..a * wp + b0 + ox1 - ox0];
                    add_run(d, &src[oy * wo + ox0..oy * wo + ox1]);
                }
            }
        }
    }
}

/// `d += s` over a short run (8-lane adds, scalar tail).
#[inline]
fn add_run(d: &mut [f32], s: &[f32]) {
    let mut dc = d.chunks_exact_mut(8);
    let mut sc = s.chunks_exact(8);
    for (a, b) in (&mut dc).zip(&mut sc) {
        let v = f32x8::from(<[f32; 8]>::try_from(&*a).expect("8 lanes"))
            + f32x8::from(<[f32; 8]>::try_from(b).expect("8 lanes"));
        a.copy_from_slice(&v.to_array());
    }
    for (a, &b) in dc.into_remainder().iter_mut().zip(sc.remainder()) {
        *a += b;
    }
}

impl Conv2dGeom {
    /// The encoder's geometry — 3×3, stride 2, pad 1, even width — which has
    /// a direct im2col (no phase planes): each input row is split once into
    /// its three tap rows.
    pub(crate) fn is_k3s2p1_even(&self) -> bool {
        self.kh == 3
            && self.kw == 3
            && self.stride == 2
            && self.pad == 1
            && self.w.is_multiple_of(2)
    }
}

/// [`im2col`] for [`Conv2dGeom::is_k3s2p1_even`]: output row `oy` of kernel
/// row `i` reads input row `y = 2·oy + i − 1`, whose even columns are tap
/// `j = 1`, odd columns tap 2, and odd columns shifted right by one tap 0.
fn im2col_k3s2p1(col: &mut [f32], ld: usize, x: &[f32], g: &Conv2dGeom) {
    let (wo, hw) = (g.wo, g.hw_out());
    assert!(
        x.len() == g.c * g.h * g.w
            && g.w == 2 * wo
            && ld >= hw
            && col.len() >= (g.ck() - 1) * ld + hw,
        "im2col_k3s2p1: image {} for {g:?}, columns {} with row stride {ld}",
        x.len(),
        col.len()
    );
    // First output column of the last (possibly partial) 8-lane block of a row.
    let last_block = (wo.max(1) - 1) / 8 * 8;
    for c in 0..g.c {
        // Output rows outer, kernel rows inner: input rows are read in
        // increasing order (2·oy − 1, 2·oy, 2·oy + 1), a stream the hardware
        // prefetcher follows.
        for oy in 0..g.ho {
            for i in 0..3 {
                let at = ((c * 3 + i) * 3) * ld + oy * wo;
                let y = (2 * oy + i).wrapping_sub(1);
                if y >= g.h {
                    for j in 0..3 {
                        col[at + j * ld..at + j * ld + wo].fill(0.0);
                    }
                    continue;
                }
                let src = (c * g.h + y) * g.w;
                // Whole-vector stores may run past this output row while they
                // stay inside this image's tap row: the values they overwrite
                // belong to later output rows, written after this one.
                let spill = oy * wo + last_block + 8 <= hw;
                // SAFETY: the assert above bounds tap row `j`'s `wo` values at
                // `at + j·ld` (row `(c·3 + i)·3 + j < ck`, `oy·wo + wo ≤ hw`)
                // and the input row at `src`; with `spill` the last block's
                // 8 lanes end inside the tap row (`≤ hw`).
                unsafe {
                    split_taps_raw(
                        col.as_mut_ptr().add(at),
                        ld,
                        x.as_ptr().add(src),
                        x.len() - src,
                        wo,
                        spill,
                    );
                }
            }
        }
    }
}

/// One input row of a 3×3/2 pad-1 conv into its three taps, the tap rows
/// `j` at `d + j·ld`: `d1[ox] = row[2·ox]`, `d2[ox] = row[2·ox + 1]`,
/// `d0[ox] = row[2·ox − 1]` (0 for `ox = 0`), for `ox < wo`; `avail ≥ 2·wo`
/// values at `row` are readable. Eight outputs at a time on x86-64 with AVX2
/// (two loads deinterleaved by shuffles; tap 0 is tap 2 moved one lane up,
/// with the last odd value of the previous eight carried in); elsewhere
/// element by element. Both move the same values.
///
/// With `spill` the AVX2 path stores whole vectors at the end of each tap
/// row, overwriting up to 7 values past its `wo` (the caller makes sure they
/// are written again later), and reads whole vectors past the row's end
/// where `avail` allows; the extra values land only in those spilled lanes. So a
/// row of 28 takes four plain loads and stores per tap instead of ending
/// in masked loads and split stores.
///
/// # Safety
/// `row..row + avail` readable; `d + j·ld ..+ wo` writable for `j` in 0..3
/// (with `spill`, up to the end of the last 8-lane block: `..+ 8·⌈wo/8⌉`),
/// none of it overlapping `row`.
#[allow(unused_variables)]
unsafe fn split_taps_raw(
    d: *mut f32,
    ld: usize,
    row: *const f32,
    avail: usize,
    wo: usize,
    spill: bool,
) {
    debug_assert!(avail >= 2 * wo);
    #[cfg(all(target_arch = "x86_64", target_feature = "avx2"))]
    // SAFETY: AVX2 is enabled at compile time. Loads: whole vectors only
    // where `2·ox + 16 ≤ avail`, else masked to the `2·n` inputs left. Stores:
    // whole vectors where `n = 8` or `spill` allows, else the `n` lanes left.
    unsafe {
        use std::arch::x86_64::*;
        let up = _mm256_setr_epi32(7, 0, 1, 2, 3, 4, 5, 6);
        let top = _mm256_set1_epi32(7);
        let (d0, d1, d2) = (d, d.add(ld), d.add(2 * ld));
        let mut carry = _mm256_setzero_ps();
        let mut ox = 0;
        while ox < wo {
            let n = (wo - ox).min(8);
            let src = row.add(2 * ox);
            let (a, b) = if 2 * ox + 16 <= avail {
                (_mm256_loadu_ps(src), _mm256_loadu_ps(src.add(8)))
            } else {
                (
                    load_lanes(src, (2 * n).min(8)),
                    load_lanes(src.add(8), (2 * n).saturating_sub(8)),
                )
            };
            // [a0 a2 b0 b2 | a4 a6 b4 b6] → [a0 a2 a4 a6 b0 b2 b4 b6].
            let even = _mm256_castpd_ps(_mm256_permute4x64_pd::<0b11_01_10_00>(_mm256_castps_pd(
                _mm256_shuffle_ps::<0b10_00_10_00>(a, b),
            )));
            let odd = _mm256_castpd_ps(_mm256_permute4x64_pd::<0b11_01_10_00>(_mm256_castps_pd(
                _mm256_shuffle_ps::<0b11_01_11_01>(a, b),
            )));
            // Tap 0: the odd values one lane up, lane 0 the carried one.
            let tap0 = _mm256_blend_ps::<1>(_mm256_permutevar8x32_ps(odd, up), carry);
            carry = _mm256_permutevar8x32_ps(odd, top);
            if n == 8 || spill {
                _mm256_storeu_ps(d0.add(ox), tap0);
                _mm256_storeu_ps(d1.add(ox), even);
                _mm256_storeu_ps(d2.add(ox), odd);
            } else {
                store_lanes(d0.add(ox), tap0, n);
                store_lanes(d1.add(ox), even, n);
                store_lanes(d2.add(ox), odd, n);
            }
            ox += 8;
        }
    }
    #[cfg(not(all(target_arch = "x86_64", target_feature = "avx2")))]
    // SAFETY: the caller's bounds, value by value.
    unsafe {
        let (d0, d1, d2) = (d, d.add(ld), d.add(2 * ld));
        for ox in 0..wo {
            *d1.add(ox) = *row.add(2 * ox);
            *d2.add(ox) = *row.add(2 * ox + 1);
            *d0.add(ox) = if ox == 0 { 0.0 } else { *row.add(2 * ox - 1) };
        }
    }
}

/// The lengths [`merge_taps`] works on: three taps of
/// `wo` values and a row of `2·wo`; returns `wo`.
#[track_caller]
fn check_taps(op: &str, d0: &[f32], d1: &[f32], d2: &[f32], row: &[f32]) -> usize {
    let wo = d0.len();
    assert!(
        d1.len() == wo && d2.len() == wo && row.len() == 2 * wo,
        "{op}: taps of {wo}, {} and {} for a row of {}",
        d1.len(),
        d2.len(),
        row.len()
    );
    wo
}

/// Adjoint of [`im2col_k3s2p1`]: `dx += col2im(col)`, or with `overwrite`
/// `dx = col2im(col)` without a zeroing pass (tap 0 of column 0 reads
/// padding and is skipped).
///
/// Which writes come first, in this loop order (kernel row `i` outer): even
/// input rows are touched once (by `i = 1`); an odd row `2·oy + 1` first by
/// `i = 0` of output row `oy + 1`, then by `i = 2` of `oy` — only `i = 2`
/// of the last output row is the first touch. Within a row, even columns get
/// tap 1 once, odd columns tap 2 and then tap 0 of the next output column.
fn col2im_k3s2p1(dx: &mut [f32], col: &[f32], ld: usize, g: &Conv2dGeom, overwrite: bool) {
    let (wo, hw) = (g.wo, g.hw_out());
    for c in 0..g.c {
        let img = &mut dx[c * g.h * g.w..(c + 1) * g.h * g.w];
        for i in 0..3 {
            let r0 = (c * 3 + i) * 3;
            let t0 = &col[r0 * ld..r0 * ld + hw];
            let t1 = &col[(r0 + 1) * ld..(r0 + 1) * ld + hw];
            let t2 = &col[(r0 + 2) * ld..(r0 + 2) * ld + hw];
            for oy in 0..g.ho {
                let y = (2 * oy + i).wrapping_sub(1);
                if y >= g.h {
                    continue;
                }
                let seg = oy * wo..(oy + 1) * wo;
                let (d0, d1, d2) = (&t0[seg.clone()], &t1[seg.clone()], &t2[seg]);
                let row = &mut img[y * g.w..(y + 1) * g.w];
                let first = overwrite && (i != 2 || oy + 1 >= g.ho);
                merge_taps(row, d0, d1, d2, first);
            }
        }
    }
}

/// The adjoint of [`split_taps_raw`] on one input row: `row[2·ox] (+)= d1[ox]`,
/// `row[2·ox + 1] (+)= d2[ox]`, then `row[2·ox − 1] += d0[ox]` for `ox ≥ 1`
/// (tap 0 of output column ox reads input column 2·ox − 1); `first`
/// writes instead of adding the first two. On x86-64 with AVX2, eight
/// output columns at a time: the taps are interleaved into sixteen input
/// columns and added in the same order as the scalar loop (`(row + d2) +
/// d0`; the even lanes add −0.0, which changes no value, signed zeros
/// included), so both give the same bits.
fn merge_taps(row: &mut [f32], d0: &[f32], d1: &[f32], d2: &[f32], first: bool) {
    let wo = check_taps("merge_taps", d0, d1, d2, row);
    #[cfg(all(target_arch = "x86_64", target_feature = "avx2"))]
    // SAFETY: AVX2 is enabled at compile time; every load reads inside
    // `d0`, `d1`, `d2` or `row` and every store writes inside `row` (lengths
    // checked above; the masks cover only the `n ≤ 8` columns left, their
    // `2·n` inputs, and the `n − 1` values of `d0` after column `ox`).
    unsafe {
        use std::arch::x86_64::*;
        let neg0 = _mm256_set1_ps(-0.0);
        let mut ox = 0;
        while ox < wo {
            let n = (wo - ox).min(8);
            let (e, o) = (
                load_lanes(d1.as_ptr().add(ox), n),
                load_lanes(d2.as_ptr().add(ox), n),
            );
            // d0[ox + 1 + k] where it exists, −0.0 (the identity) elsewhere.
            let s = if wo - ox > 8 {
                _mm256_loadu_ps(d0.as_ptr().add(ox + 1))
            } else {
                let m0 = lane_mask(wo - ox - 1);
                _mm256_blendv_ps(
                    neg0,
                    _mm256_maskload_ps(d0.as_ptr().add(ox + 1), m0),
                    _mm256_castsi256_ps(m0),
                )
            };
            // [e0 o0 e1 o1 | e4 o4 e5 o5], [e2 o2 e3 o3 | e6 o6 e7 o7] → rows.
            let (lo, hi) = (_mm256_unpacklo_ps(e, o), _mm256_unpackhi_ps(e, o));
            let a0 = _mm256_permute2f128_ps::<0x20>(lo, hi);
            let a1 = _mm256_permute2f128_ps::<0x31>(lo, hi);
            let (zlo, zhi) = (_mm256_unpacklo_ps(neg0, s), _mm256_unpackhi_ps(neg0, s));
            let b0 = _mm256_permute2f128_ps::<0x20>(zlo, zhi);
            let b1 = _mm256_permute2f128_ps::<0x31>(zlo, zhi);
            let p = row.as_mut_ptr().add(2 * ox);
            let (n0, n1) = ((2 * n).min(8), (2 * n).saturating_sub(8));
            let (v0, v1) = if first {
                (_mm256_add_ps(a0, b0), _mm256_add_ps(a1, b1))
            } else {
                (
                    _mm256_add_ps(_mm256_add_ps(load_lanes(p, n0), a0), b0),
                    _mm256_add_ps(_mm256_add_ps(load_lanes(p.add(8), n1), a1), b1),
                )
            };
            store_lanes(p, v0, n0);
            store_lanes(p.add(8), v1, n1);
            ox += 8;
        }
    }
    #[cfg(not(all(target_arch = "x86_64", target_feature = "avx2")))]
    merge_taps_scalar(row, d0, d1, d2, first);
}

/// [`merge_taps`] element by element (the reference its test compares with,
/// and the path of builds without AVX2).
#[cfg(any(test, not(all(target_arch = "x86_64", target_feature = "avx2"))))]
fn merge_taps_scalar(row: &mut [f32], d0: &[f32], d1: &[f32], d2: &[f32], first: bool) {
    if first {
        for ((p, &e), &o) in row.chunks_exact_mut(2).zip(d1).zip(d2) {
            p[0] = e;
            p[1] = o;
        }
    } else {
        for ((p, &e), &o) in row.chunks_exact_mut(2).zip(d1).zip(d2) {
            p[0] += e;
            p[1] += o;
        }
    }
    for (p, &v) in row[1..].chunks_exact_mut(2).zip(&d0[1..]) {
        p[0] += v;
    }
}

/// Column matrix of one image: `col[(c·kh + i)·kw + j, oy·wo + ox] =
/// x[c, oy·s + i − pad, ox·s + j − pad]` (0 outside the image). `phases`
/// is scratch of at least `c·s²·⌈h/s⌉·⌈w/s⌉` elements (unused for stride 1).
///
/// # Panics
/// If `col`, `x` or `phases` has the wrong length.
#[track_caller]
pub fn im2col(col: &mut [f32], x: &[f32], phases: &mut [f32], g: &Conv2dGeom) {
    assert_eq!(
        col.len(),
        g.ck() * g.hw_out(),
        "im2col: column buffer length"
    );
    assert_eq!(x.len(), g.c * g.h * g.w, "im2col: image length");
    assert!(
        phases.len() >= g.phase_len(),
        "im2col: phase scratch length"
    );
    im2col_into(col, g.hw_out(), x, phases, g);
}

/// [`im2col`] into a matrix of row stride `ld` (several images side by side:
/// `col` starts at this image's first column).
fn im2col_into(col: &mut [f32], ld: usize, x: &[f32], phases: &mut [f32], g: &Conv2dGeom) {
    if g.is_k3s2p1_even() {
        im2col_k3s2p1(col, ld, x, g);
        return;
    }
    let planes = to_phases(phases, x, g);
    im2col_planes(col, ld, planes, g);
}

/// Column matrix `[rows, G·hw]` of a group: image `j`'s `[rows, hw]` block
/// (`x[j]`, or its im2col) at columns `j·hw..`.
fn group_columns(col: &mut [f32], xs: &[f32], phases: &mut [f32], g: &Conv2dGeom) {
    let (in_img, hw) = (g.c * g.h * g.w, g.hw_out());
    let cols = xs.len() / in_img * hw;
    for (j, xi) in xs.chunks_exact(in_img).enumerate() {
        if g.pointwise() {
            scatter_columns(&mut col[..g.c * cols], cols, j * hw, xi, hw);
        } else {
            im2col_into(&mut col[j * hw..], cols, xi, phases, g);
        }
    }
}

/// `m[r, at..at + hw] = img[r, ..]` for every row r: an image's `[rows, hw]`
/// block into a matrix of row stride `ld`.
fn scatter_columns(m: &mut [f32], ld: usize, at: usize, img: &[f32], hw: usize) {
    for (dst, src) in m.chunks_exact_mut(ld).zip(img.chunks_exact(hw)) {
        dst[at..at + hw].copy_from_slice(src);
    }
}

/// The adjoint of [`scatter_columns`]: `img[r, ..] (+)= m[r, at..at + hw]`.
fn gather_columns(img: &mut [f32], acc: Acc, m: &[f32], ld: usize, at: usize, hw: usize) {
    for (dst, src) in img.chunks_exact_mut(hw).zip(m.chunks_exact(ld)) {
        let src = &src[at..at + hw];
        match acc {
            Acc::Replace => dst.copy_from_slice(src),
            Acc::Add => add_run(dst, src),
        }
    }
}

/// Adjoint of [`im2col`]: `dx[c, iy, ix] += col[...]` for every column entry
/// that reads that pixel (`phases` as in [`im2col`]). `col` is scratch: its
/// entries that read padding are zeroed.
///
/// # Panics
/// If `col`, `dx` or `phases` has the wrong length.
#[track_caller]
pub fn col2im_add(dx: &mut [f32], col: &mut [f32], phases: &mut [f32], g: &Conv2dGeom) {
    assert_eq!(
        col.len(),
        g.ck() * g.hw_out(),
        "col2im_add: column buffer length"
    );
    assert_eq!(dx.len(), g.c * g.h * g.w, "col2im_add: image length");
    assert!(
        phases.len() >= g.phase_len(),
        "col2im_add: phase scratch length"
    );
    col2im_into(dx, col, g.hw_out(), phases, g, false);
}

/// [`col2im_add`] with a row stride `ld`; `overwrite` writes `dx` instead.
fn col2im_into(
    dx: &mut [f32],
    col: &mut [f32],
    ld: usize,
    phases: &mut [f32],
    g: &Conv2dGeom,
    overwrite: bool,
) {
    if g.is_k3s2p1_even() {
        col2im_k3s2p1(dx, col, ld, g, overwrite);
        return;
    }
    if g.stride == 1 {
        if overwrite {
            dx.fill(0.0);
        }
        col2im_planes_add(dx, col, ld, g);
        return;
    }
    let planes = &mut phases[..g.phase_len()];
    planes.fill(0.0);
    col2im_planes_add(planes, col, ld, g);
    from_phases_add(dx, planes, g, overwrite);
}

/// A per-channel `relu(x·scale + shift)` applied to the input images as the
/// kernels read them: a batch norm + ReLU folded into the convolution that
/// follows it, so the activation is never written to memory. Padding stays
/// zero (it pads the activation, not x). The transform is
/// [`crate::norm::bn_apply`]'s, so the kernels see the same bits the unfused
/// ops would write.
#[derive(Clone, Copy, Debug)]
pub struct InputAffine<'a> {
    /// `[C]` per input channel.
    pub scale: &'a [f32],
    /// `[C]` per input channel.
    pub shift: &'a [f32],
}

/// The images `xs` as the kernels should read them: `xs` itself, or its
/// [`InputAffine`] transform written into `stage`.
fn staged<'s>(
    xs: &'s [f32],
    stage: &'s mut [f32],
    pre: Option<InputAffine<'_>>,
    g: &Conv2dGeom,
) -> &'s [f32] {
    match pre {
        None => xs,
        Some(a) => {
            let out = &mut stage[..xs.len()];
            crate::norm::affine_relu_images(out, xs, a.scale, a.shift, g.c, g.h * g.w);
            out
        }
    }
}

#[track_caller]
fn check_pre(g: &Conv2dGeom, pre: Option<InputAffine<'_>>, scratch: usize) {
    if let Some(a) = pre {
        assert!(
            a.scale.len() == g.c && a.shift.len() == g.c,
            "conv2d: input affine scale {} / shift {} entries for {} input channels",
            a.scale.len(),
            a.shift.len(),
            g.c
        );
        assert!(
            scratch >= g.scratch_len_pre(),
            "conv2d: scratch of {scratch} elements, {} needed with an input affine",
            g.scratch_len_pre()
        );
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
    conv2d_forward_pre(out, x, None, w, bias, g, scratch);
}

/// [`conv2d_forward`] of `pre(x)` (see [`InputAffine`]); with `pre` the
/// scratch needs [`Conv2dGeom::scratch_len_pre`] elements.
///
/// # Panics
/// If a slice length does not match `g`.
#[track_caller]
pub fn conv2d_forward_pre(
    out: &mut [f32],
    x: &[f32],
    pre: Option<InputAffine<'_>>,
    w: &[f32],
    bias: Option<&[f32]>,
    g: &Conv2dGeom,
    scratch: &mut [f32],
) {
    check_lengths(g, x.len(), w.len(), out.len(), scratch.len());
    check_pre(g, pre, scratch.len());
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
    let piece = g.col_len() + if pre.is_some() { g.stage_len() } else { 0 };
    // The bf16 Winograd forward's packed U, once for every chunk.
    let upacks = (g.winograd() && g.wino_prepacked()).then(|| crate::winograd::pack_u(w, g));
    out.par_chunks_mut(cl * out_img)
        .zip(x.par_chunks(cl * in_img))
        .zip(scratch.par_chunks_mut(piece))
        .for_each(|((out, x), col)| {
            let (col, stage) = col.split_at_mut(g.col_len());
            if g.winograd() {
                let x = staged(x, stage, pre, g);
                crate::winograd::forward_chunk(out, x, w, bias, g, col, upacks.as_deref());
                return;
            }
            if g.direct() {
                crate::direct::forward_chunk(out, x, pre, w, bias, g, col);
                return;
            }
            if g.group() > 1 {
                forward_groups(out, x, pre, w, bias, g, col, stage);
                return;
            }
            for (y, xi) in out.chunks_exact_mut(out_img).zip(x.chunks_exact(in_img)) {
                let xi = staged(xi, stage, pre, g);
                let cols: &[f32] = if g.pointwise() {
                    xi
                } else {
                    let (c, ph) = col.split_at_mut(g.ck() * g.hw_out());
                    im2col(c, xi, ph, g);
                    c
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
                gemm_in(
                    g.kernels,
                    y,
                    acc,
                    w,
                    false,
                    cols,
                    false,
                    m,
                    k,
                    n,
                    1.0,
                    faer::Par::Seq,
                );
            }
        });
}

/// The forward of one chunk, [`Conv2dGeom::group`] images per GEMM.
#[allow(clippy::too_many_arguments)]
fn forward_groups(
    out: &mut [f32],
    x: &[f32],
    pre: Option<InputAffine<'_>>,
    w: &[f32],
    bias: Option<&[f32]>,
    g: &Conv2dGeom,
    scratch: &mut [f32],
    stage: &mut [f32],
) {
    let (in_img, out_img, hw, ck) = (g.c * g.h * g.w, g.o * g.hw_out(), g.hw_out(), g.ck());
    let gr = g.group();
    let (col, rest) = scratch.split_at_mut(ck * gr * hw);
    let (ph, stage_o) = rest.split_at_mut(g.phase_len());
    for (ys, xs) in out.chunks_mut(gr * out_img).zip(x.chunks(gr * in_img)) {
        let cols = xs.len() / in_img * hw;
        let (col, stage_o) = (&mut col[..ck * cols], &mut stage_o[..g.o * cols]);
        let xs = staged(xs, stage, pre, g);
        group_columns(col, xs, ph, g);
        gemm_in(
            g.kernels,
            stage_o,
            Acc::Replace,
            w,
            false,
            col,
            false,
            g.o,
            ck,
            cols,
            1.0,
            faer::Par::Seq,
        );
        for (j, y) in ys.chunks_exact_mut(out_img).enumerate() {
            gather_columns(y, Acc::Replace, stage_o, cols, j * hw, hw);
            if let Some(b) = bias {
                for (row, &bv) in y.chunks_exact_mut(hw).zip(b) {
                    row.iter_mut().for_each(|v| *v += bv);
                }
            }
        }
    }
}

/// Gradients of a convolution: `dx (+)= ∂L/∂x` (written or added as its
/// [`Acc`] says), `dw += ∂L/∂w` (either may be skipped), from `dy`
/// `[n, o, ho, wo]`.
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
    dx: Option<(&mut [f32], Acc)>,
    dw: Option<&mut [f32]>,
    dy: &[f32],
    x: &[f32],
    w: &[f32],
    g: &Conv2dGeom,
    scratch: &mut [f32],
    partials: &mut [f32],
) {
    conv2d_backward_pre(dx, dw, dy, x, None, w, g, scratch, partials);
}

/// [`conv2d_backward`] of the convolution of `pre(x)` (see [`InputAffine`]):
/// `dw` from the transformed input (recomputed, the same bits as the
/// forward's), and `dx` the gradient with respect to `pre(x)`, not x (the
/// caller applies the batch norm's backward). With `pre` the scratch needs
/// [`Conv2dGeom::scratch_len_pre`] elements.
///
/// # Panics
/// If a slice length does not match `g`.
#[allow(clippy::too_many_arguments)]
#[track_caller]
pub fn conv2d_backward_pre(
    dx: Option<(&mut [f32], Acc)>,
    dw: Option<&mut [f32]>,
    dy: &[f32],
    x: &[f32],
    pre: Option<InputAffine<'_>>,
    w: &[f32],
    g: &Conv2dGeom,
    scratch: &mut [f32],
    partials: &mut [f32],
) {
    check_lengths(g, x.len(), w.len(), dy.len(), scratch.len());
    check_pre(g, pre, scratch.len());
    if let Some((d, _)) = &dx {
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
    let dx_acc = dx.as_ref().map_or(Acc::Add, |d| d.1);
    let mut dx_chunks = dx.map(|d| d.0.chunks_mut(cl * in_img));
    let plen = g.partial_len();
    let mut part_chunks = partials[..if want_dw { g.partials_len() } else { 0 }].chunks_mut(plen);
    let piece = g.col_len() + if pre.is_some() { g.stage_len() } else { 0 };
    let jobs: Vec<_> = dy
        .chunks(cl * out_img)
        .zip(x.chunks(cl * in_img))
        .zip(scratch.chunks_mut(piece))
        .map(|((dy, x), col)| {
            let dxc = dx_chunks
                .as_mut()
                .map(|it| it.next().expect("one dx chunk per job"));
            let part = if want_dw { part_chunks.next() } else { None };
            (dy, x, col, dxc, part)
        })
        .collect();
    jobs.into_par_iter().for_each(|(dy, x, col, dxc, part)| {
        let (col, stage) = col.split_at_mut(g.col_len());
        let dxc = dxc.map(|d| (d, dx_acc));
        backward_chunk(dy, x, pre, w, col, stage, dxc, part, g)
    });
    if let Some(dw) = dw {
        if g.winograd() {
            crate::winograd::finish_weight_grad(dw, &partials[..g.partials_len()], g);
            return;
        }
        for p in partials[..g.partials_len()].chunks_exact(wlen) {
            for (a, b) in dw.iter_mut().zip(p) {
                *a += b;
            }
        }
    }
}

/// One batch chunk of [`conv2d_backward_pre`]: `part` is overwritten with
/// this chunk's weight gradient, `dx` written or accumulated.
#[allow(clippy::too_many_arguments)]
fn backward_chunk(
    dy: &[f32],
    x: &[f32],
    pre: Option<InputAffine<'_>>,
    w: &[f32],
    col: &mut [f32],
    stage: &mut [f32],
    mut dx: Option<(&mut [f32], Acc)>,
    mut part: Option<&mut [f32]>,
    g: &Conv2dGeom,
) {
    if g.winograd() {
        // Only the weight gradient reads x.
        let x = if part.is_some() {
            staged(x, stage, pre, g)
        } else {
            x
        };
        crate::winograd::backward_chunk(dy, x, w, col, dx, part, g);
        return;
    }
    if let Some(p) = part.as_deref_mut() {
        p.fill(0.0);
    }
    if g.group() > 1 {
        backward_groups(dy, x, pre, w, col, stage, dx, part, g);
        return;
    }
    let (in_img, out_img) = (g.c * g.h * g.w, g.o * g.hw_out());
    let (o, ck, hw) = (g.o, g.ck(), g.hw_out());
    let seq = faer::Par::Seq;
    for (i, dyi) in dy.chunks_exact(out_img).enumerate() {
        let xi = &x[i * in_img..(i + 1) * in_img];
        if let Some(p) = part.as_deref_mut() {
            let xi = staged(xi, stage, pre, g);
            let cols: &[f32] = if g.pointwise() {
                xi
            } else {
                let (c, ph) = col.split_at_mut(ck * hw);
                im2col(c, xi, ph, g);
                c
            };
            // dW [o, ck] += dY[n] [o, hw] · colᵀ [hw, ck]
            gemm_in(
                g.kernels,
                p,
                Acc::Add,
                dyi,
                false,
                cols,
                true,
                o,
                hw,
                ck,
                1.0,
                seq,
            );
        }
        if let Some((dx, acc)) = dx.as_mut() {
            let dxi = &mut dx[i * in_img..(i + 1) * in_img];
            // dcol [ck, hw] = Wᵀ [ck, o] · dY[n] [o, hw]
            if g.pointwise() {
                gemm_in(
                    g.kernels, dxi, *acc, w, true, dyi, false, ck, o, hw, 1.0, seq,
                );
            } else {
                let (c, ph) = col.split_at_mut(ck * hw);
                gemm_in(
                    g.kernels,
                    c,
                    Acc::Replace,
                    w,
                    true,
                    dyi,
                    false,
                    ck,
                    o,
                    hw,
                    1.0,
                    seq,
                );
                col2im_into(dxi, c, hw, ph, g, *acc == Acc::Replace);
            }
        }
    }
}

/// [`backward_chunk`], [`Conv2dGeom::group`] images per GEMM (`part`
/// already zeroed): `dW += dY_G · col_Gᵀ` and `dcol_G = Wᵀ · dY_G` with
/// `dY_G` the group's `[O, G·hw]` staging copy of `dy`.
#[allow(clippy::too_many_arguments)]
fn backward_groups(
    dy: &[f32],
    x: &[f32],
    pre: Option<InputAffine<'_>>,
    w: &[f32],
    scratch: &mut [f32],
    x_stage: &mut [f32],
    mut dx: Option<(&mut [f32], Acc)>,
    mut part: Option<&mut [f32]>,
    g: &Conv2dGeom,
) {
    let (in_img, out_img) = (g.c * g.h * g.w, g.o * g.hw_out());
    let (o, ck, hw, gr) = (g.o, g.ck(), g.hw_out(), g.group());
    let seq = faer::Par::Seq;
    let (col, rest) = scratch.split_at_mut(ck * gr * hw);
    let (ph, stage) = rest.split_at_mut(g.phase_len());
    for (gi, (dys, xs)) in dy
        .chunks(gr * out_img)
        .zip(x.chunks(gr * in_img))
        .enumerate()
    {
        let cols = xs.len() / in_img * hw;
        let (col, dy_g) = (&mut col[..ck * cols], &mut stage[..o * cols]);
        for (j, dyi) in dys.chunks_exact(out_img).enumerate() {
            scatter_columns(dy_g, cols, j * hw, dyi, hw);
        }
        if let Some(p) = part.as_deref_mut() {
            group_columns(col, staged(xs, x_stage, pre, g), ph, g);
            // dW [o, ck] += dY_G [o, G·hw] · col_Gᵀ [G·hw, ck]
            gemm_in(
                g.kernels,
                p,
                Acc::Add,
                dy_g,
                false,
                col,
                true,
                o,
                cols,
                ck,
                1.0,
                seq,
            );
        }
        if let Some((dx, acc)) = dx.as_mut() {
            let dxs = &mut dx[gi * gr * in_img..][..xs.len()];
            // dcol_G [ck, G·hw] = Wᵀ [ck, o] · dY_G [o, G·hw]
            gemm_in(
                g.kernels,
                col,
                Acc::Replace,
                w,
                true,
                dy_g,
                false,
                ck,
                o,
                cols,
                1.0,
                seq,
            );
            for (j, dxi) in dxs.chunks_exact_mut(in_img).enumerate() {
                if g.pointwise() {
                    gather_columns(dxi, *acc, col, cols, j * hw, hw);
                } else {
                    col2im_into(dxi, &mut col[j * hw..], cols, ph, g, *acc == Acc::Replace);
                }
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
pub(crate) mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// `len` values uniform in [-1, 1) from `seed` (also the direct path's tests).
    pub(crate) fn rnd(len: usize, seed: u64) -> Vec<f32> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..len).map(|_| rng.random_range(-1.0..1.0)).collect()
    }

    /// (input shape, weight shape, stride, pad) covering every kernel the agents use.
    /// The last four run several images per GEMM (see
    /// `group_sizes_of_the_test_cases`), the first of them with a short last
    /// group inside a chunk. The two after them run as Winograd F(2×2, 3×3)
    /// (`crate::winograd`): FiLM's 7×7 with one full 8-image group per chunk,
    /// and an odd 5×6 map (a tile past the edge on each axis) with 10-image
    /// chunks (a group of 8 and one of 2) and 17 output channels.
    const CASES: [([usize; 4], [usize; 4], usize, usize); 22] = [
        ([2, 3, 9, 8], [4, 3, 3, 3], 2, 1),
        ([2, 2, 8, 10], [3, 2, 3, 3], 2, 1),
        ([2, 2, 7, 9], [3, 2, 3, 3], 2, 1),
        ([3, 2, 7, 7], [5, 2, 3, 3], 1, 1),
        ([2, 4, 5, 6], [3, 4, 1, 1], 1, 0),
        ([2, 2, 15, 13], [3, 2, 7, 7], 2, 3),
        ([2, 3, 10, 9], [2, 3, 4, 4], 2, 1),
        ([1, 2, 6, 6], [2, 2, 2, 3], 3, 2),
        ([9, 2, 5, 5], [3, 2, 3, 3], 2, 0),
        ([80, 2, 10, 10], [3, 2, 3, 3], 1, 1),
        ([40, 3, 4, 4], [2, 3, 1, 1], 1, 0),
        ([24, 2, 8, 8], [3, 2, 3, 3], 2, 1),
        ([50, 2, 7, 7], [2, 2, 4, 4], 2, 1),
        ([64, 16, 7, 7], [16, 16, 3, 3], 1, 1),
        ([80, 16, 5, 6], [17, 16, 3, 3], 1, 1),
        // 3×3/2 rows of 19 and 8 outputs: whole and masked SIMD blocks.
        ([2, 3, 9, 38], [4, 3, 3, 3], 2, 1),
        ([3, 2, 6, 16], [3, 2, 3, 3], 2, 1),
        // Rows of 2 and 3 outputs, shorter than a vector: whole-vector
        // stores would reach past the tap row (and, grouped, into the next
        // tap row's first image).
        ([2, 2, 4, 4], [3, 2, 3, 3], 2, 1),
        ([12, 2, 6, 6], [3, 2, 3, 3], 2, 1),
        // Winograd on a small batch: chunks of 8, 8 and 4 images.
        ([20, 16, 5, 5], [16, 16, 3, 3], 1, 1),
        // 3×3/2 with a multiple of 8 output channels: the direct forward on
        // AVX-512 (crate::direct), several groups and a partial one.
        ([5, 3, 10, 12], [8, 3, 3, 3], 2, 1),
        ([13, 4, 8, 8], [16, 4, 3, 3], 2, 1),
    ];

    #[test]
    fn split_taps_match_the_index_formula_and_spill_only_when_allowed() {
        const SENTINEL: f32 = -7.0;
        for wo in 1..=27 {
            for (spill, extra) in [(false, 0), (false, 16), (true, 0), (true, 16)] {
                // `extra` readable values past the row (read only in spilled lanes).
                let row: Vec<f32> = (0..2 * wo + extra).map(|i| i as f32 + 0.5).collect();
                let ld = wo + 12;
                let mut d = vec![SENTINEL; 3 * ld];
                // SAFETY: three rows of `ld ≥ wo + 7` values; `row` holds `2·wo + extra`.
                unsafe { split_taps_raw(d.as_mut_ptr(), ld, row.as_ptr(), row.len(), wo, spill) };
                for ox in 0..wo {
                    let t0 = if ox == 0 { 0.0 } else { row[2 * ox - 1] };
                    assert_eq!(
                        (d[ox], d[ld + ox], d[2 * ld + ox]),
                        (t0, row[2 * ox], row[2 * ox + 1]),
                        "wo {wo}, ox {ox}, spill {spill}, extra {extra}"
                    );
                }
                for j in 0..3 {
                    let past = &d[j * ld + wo..(j + 1) * ld];
                    let touched = past.iter().take_while(|&&v| v != SENTINEL).count();
                    let limit = if spill { 7 } else { 0 };
                    assert!(
                        past[touched..].iter().all(|&v| v == SENTINEL) && touched <= limit,
                        "wo {wo}, tap {j}, spill {spill}: {touched} values written past the row"
                    );
                }
            }
        }
    }

    /// The direct 3×3/2 im2col writes exactly its column matrix: every
    /// entry by the index formula, nothing past the end (its whole-vector
    /// stores must stop inside each tap row), for rows of 1 to 12 outputs.
    #[test]
    fn im2col_k3s2p1_writes_exactly_its_columns() {
        const GUARD: f32 = -9.0;
        for wo in 1..=12 {
            for h in [1, 2, 5, 6] {
                let g = Conv2dGeom::new(&[1, 2, h, 2 * wo], &[1, 2, 3, 3], 2, 1);
                assert!(g.is_k3s2p1_even());
                let x: Vec<f32> = (0..2 * h * 2 * wo).map(|i| i as f32 + 1.0).collect();
                let len = g.ck() * g.hw_out();
                let mut buf = vec![GUARD; len + 40];
                im2col(&mut buf[..len], &x, &mut [], &g);
                for r in 0..g.ck() {
                    let (c, i, j) = (r / 9, r / 3 % 3, r % 3);
                    for oy in 0..g.ho {
                        for ox in 0..g.wo {
                            let (y, xx) = ((2 * oy + i) as isize - 1, (2 * ox + j) as isize - 1);
                            let inside =
                                (0..h as isize).contains(&y) && (0..g.w as isize).contains(&xx);
                            let want = if inside {
                                x[(c * h + y as usize) * g.w + xx as usize]
                            } else {
                                0.0
                            };
                            assert_eq!(
                                buf[r * g.hw_out() + oy * wo + ox],
                                want,
                                "wo {wo}, h {h}, row {r}, ({oy}, {ox})"
                            );
                        }
                    }
                }
                assert!(
                    buf[len..].iter().all(|&v| v == GUARD),
                    "wo {wo}, h {h}: written past the columns"
                );
            }
        }
    }

    #[test]
    fn merge_taps_matches_the_scalar_loop_bit_for_bit() {
        for wo in 1..=27 {
            let v = |k: usize, seed: f32| -> Vec<f32> {
                (0..k)
                    .map(|i| {
                        // Signed zeros among the values: adding them must
                        // keep the scalar loop's signs.
                        if i % 5 == 2 {
                            -0.0
                        } else if i % 7 == 3 {
                            0.0
                        } else {
                            ((i as f32 + seed) * 0.37).sin()
                        }
                    })
                    .collect()
            };
            let (d0, d1, d2) = (v(wo, 1.0), v(wo, 2.0), v(wo, 3.0));
            for first in [false, true] {
                let base = v(2 * wo, 4.0);
                let (mut got, mut want) = (base.clone(), base);
                merge_taps(&mut got, &d0, &d1, &d2, first);
                merge_taps_scalar(&mut want, &d0, &d1, &d2, first);
                for (k, (a, b)) in got.iter().zip(&want).enumerate() {
                    assert_eq!(
                        a.to_bits(),
                        b.to_bits(),
                        "wo {wo}, first {first}, column {k}"
                    );
                }
            }
        }
    }

    #[test]
    fn winograd_runs_exactly_the_cases_meant_for_it() {
        let on = crate::policy::Kernels {
            winograd: true,
            ..crate::policy::Kernels::current()
        };
        let off = crate::policy::Kernels {
            winograd: false,
            ..on
        };
        let wino: Vec<bool> = CASES
            .iter()
            .map(|(xs, ws, s, p)| Conv2dGeom::new(xs, ws, *s, *p).with_kernels(on).winograd())
            .collect();
        assert!(CASES
            .iter()
            .all(|(xs, ws, s, p)| !Conv2dGeom::new(xs, ws, *s, *p).with_kernels(off).winograd()));
        let mut want = vec![false; 13];
        want.extend([true, true, false, false, false, false, true, false, false]);
        assert_eq!(wino, want);
        // Fewer than 16 images stay on im2col; from 16 on, Winograd chunks
        // hold 8 images (acting's 32 actors: 4 chunks), where im2col's would
        // hold n / 8.
        let chunking = |n: usize| {
            let g = Conv2dGeom::new(&[n, 64, 7, 7], &[64, 64, 3, 3], 1, 1).with_kernels(on);
            (g.winograd(), g.chunk_len(), g.chunks())
        };
        assert_eq!(chunking(15), (false, 2, 8));
        assert_eq!(chunking(16), (true, 8, 2));
        assert_eq!(chunking(20), (true, 8, 3));
        assert_eq!(chunking(32), (true, 8, 4));
        assert_eq!(chunking(1280), (true, 160, 8));
    }

    #[test]
    fn group_sizes_of_the_test_cases() {
        let groups: Vec<(usize, usize)> = CASES[9..13]
            .iter()
            .map(|(xs, ws, s, p)| {
                let g = Conv2dGeom::new(xs, ws, *s, *p);
                (g.group_for(GROUP_COLS), g.chunk_len())
            })
            .collect();
        // [80, ..] has chunks of 10 images: groups of 3, 3, 3 and 1.
        assert_eq!(groups, vec![(3, 10), (5, 5), (3, 3), (7, 7)]);
        // An output of GROUP_COLS pixels or more is one image per GEMM.
        let big = Conv2dGeom::new(&[64, 12, 56, 56], &[32, 12, 3, 3], 2, 1);
        assert_eq!(big.group_for(GROUP_COLS), 1);
    }

    /// The convolution kernels this CPU executes (im2col, Winograd, the
    /// direct forward and both; the direct one needs AVX-512F), on the
    /// process's GEMM (these convolutions' GEMMs are below the size where
    /// the GEMM choice matters; `matmul`'s tests cover every GEMM kernel).
    /// Each is named on stderr (shown with `--nocapture`).
    pub(crate) fn conv_variants(test: &str) -> Vec<crate::policy::Kernels> {
        let now = crate::policy::Kernels::current();
        let v: Vec<_> = crate::policy::Kernels::variants(&crate::KernelPolicy::current().cpu)
            .into_iter()
            .filter(|k| k.gemm == now.gemm)
            .collect();
        let names: Vec<&str> = v.iter().map(|k| k.conv_name()).collect();
        eprintln!("{test}: conv kernels run on this CPU: {names:?}");
        v
    }

    /// Every convolution variant this CPU executes takes its path on some
    /// of the test cases (else the tests looping over variants would test
    /// im2col under another name), and none takes a path it excludes.
    #[test]
    fn every_conv_variant_takes_its_path_on_some_case() {
        let variants = conv_variants("every_conv_variant_takes_its_path");
        let want = if crate::policy::cpu_runs(crate::policy::Gemm::Avx512) {
            4
        } else {
            2
        };
        assert_eq!(variants.len(), want, "{variants:?}");
        for kern in variants {
            let geoms: Vec<Conv2dGeom> = CASES
                .iter()
                .map(|(xs, ws, s, p)| Conv2dGeom::new(xs, ws, *s, *p).with_kernels(kern))
                .collect();
            assert_eq!(geoms.iter().any(|g| g.winograd()), kern.winograd, "{kern}");
            assert_eq!(geoms.iter().any(|g| g.direct()), kern.direct, "{kern}");
            assert!(geoms.iter().any(|g| !g.winograd() && !g.direct()), "{kern}");
        }
    }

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
            Some((&mut dx, Acc::Add)),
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
        let variants = conv_variants("forward_matches_direct_convolution");
        for (k, (xs, ws, s, p)) in CASES.into_iter().enumerate() {
            let g0 = Conv2dGeom::new(&xs, &ws, s, p);
            let x = rnd(xs.iter().product(), 10 + k as u64);
            let w = rnd(ws.iter().product(), 20 + k as u64);
            let b = rnd(ws[0], 30 + k as u64);
            for bias in [None, Some(&b[..])] {
                let want = conv2d_naive(&x, &w, bias, &g0);
                for &kern in &variants {
                    let g = g0.with_kernels(kern);
                    let got = forward(&x, &w, bias, &g);
                    for (a, e) in got.iter().zip(&want) {
                        assert!((a - e).abs() < 1e-5, "case {k} {kern}: {a} vs {e}");
                    }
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

    /// Both gradients, element by element, against the same loops as
    /// [`conv2d_naive`] run backwards in f64 (the adjoint test above checks
    /// one random direction; this pins every entry).
    #[test]
    fn backward_matches_direct_gradients() {
        let variants = conv_variants("backward_matches_direct_gradients");
        for (k, (xs, ws, s, p)) in CASES.into_iter().enumerate() {
            let g = Conv2dGeom::new(&xs, &ws, s, p);
            let x = rnd(xs.iter().product(), 120 + k as u64);
            let w = rnd(ws.iter().product(), 130 + k as u64);
            let dy = rnd(g.n * g.o * g.hw_out(), 140 + k as u64);
            let (mut ex, mut ew) = (vec![0f64; x.len()], vec![0f64; w.len()]);
            // Σ |terms| of every entry: the scale its rounding error follows.
            let (mut sx, mut sw) = (vec![0f64; x.len()], vec![0f64; w.len()]);
            for n in 0..g.n {
                for o in 0..g.o {
                    for oy in 0..g.ho {
                        for ox in 0..g.wo {
                            let d = dy[((n * g.o + o) * g.ho + oy) * g.wo + ox] as f64;
                            for c in 0..g.c {
                                for i in 0..g.kh {
                                    for j in 0..g.kw {
                                        let iy = (oy * g.stride + i) as isize - g.pad as isize;
                                        let ix = (ox * g.stride + j) as isize - g.pad as isize;
                                        if iy < 0
                                            || ix < 0
                                            || iy >= g.h as isize
                                            || ix >= g.w as isize
                                        {
                                            continue;
                                        }
                                        let xi =
                                            ((n * g.c + c) * g.h + iy as usize) * g.w + ix as usize;
                                        let wi = ((o * g.c + c) * g.kh + i) * g.kw + j;
                                        ex[xi] += d * w[wi] as f64;
                                        ew[wi] += d * x[xi] as f64;
                                        sx[xi] += (d * w[wi] as f64).abs();
                                        sw[wi] += (d * x[xi] as f64).abs();
                                    }
                                }
                            }
                        }
                    }
                }
            }
            // Every path (im2col, grouped, Winograd) was within 1.4e-7 of
            // Σ|terms| when this was written: about one rounding of the scale.
            for &kern in &variants {
                let (dx, dw) = backward(&dy, &x, &w, &g.with_kernels(kern));
                for (name, got, want, scale) in [("dx", &dx, &ex, &sx), ("dw", &dw, &ew, &sw)] {
                    for (i, ((&a, &e), &sc)) in
                        got.iter().zip(want.iter()).zip(scale.iter()).enumerate()
                    {
                        assert!(
                            (a as f64 - e).abs() < 1e-6 * (sc + 1e-3),
                            "case {k} {kern} {name}[{i}]: {a} vs {e} (Σ|terms| {sc})"
                        );
                    }
                }
            }
        }
    }

    /// `Acc::Replace` writes every input-gradient element (the slot may hold
    /// garbage) and equals accumulating into zeros.
    #[test]
    fn replace_mode_overwrites_the_input_gradient() {
        for (k, (xs, ws, s, p)) in CASES.into_iter().enumerate() {
            let g = Conv2dGeom::new(&xs, &ws, s, p);
            let x = rnd(xs.iter().product(), 90 + k as u64);
            let w = rnd(ws.iter().product(), 100 + k as u64);
            let dy = rnd(g.n * g.o * g.hw_out(), 110 + k as u64);
            let (want, _) = backward(&dy, &x, &w, &g);
            let mut dx = vec![f32::NAN; x.len()];
            let mut scratch = vec![f32::NAN; g.scratch_len()];
            let mut partials = vec![f32::NAN; g.partials_len()];
            conv2d_backward(
                Some((&mut dx, Acc::Replace)),
                None,
                &dy,
                &x,
                &w,
                &g,
                &mut scratch,
                &mut partials,
            );
            assert_eq!(dx, want, "case {k}");
        }
    }

    #[test]
    fn results_are_bit_identical_across_thread_counts() {
        // im2col (3×3/2) and Winograd (3×3/1, two groups per chunk).
        for (xs, ws, s) in [
            ([11, 3, 9, 9], [4, 3, 3, 3], 2),
            ([80, 16, 5, 6], [17, 16, 3, 3], 1),
        ] {
            let g = Conv2dGeom::new(&xs, &ws, s, 1);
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
                "conv results for {g:?} depend on the thread count"
            );
        }
    }

    /// The `_pre` kernels on x give the same bits as the plain kernels on
    /// `relu(x·scale + shift)` written out first (`bn_apply`), on every path:
    /// per image, grouped, pointwise, 3×3/2 and Winograd. Padding must stay
    /// zero: a positive shift would make relu(0·scale + shift) > 0.
    #[test]
    fn input_affine_matches_the_transformed_input_bit_for_bit() {
        let variants = conv_variants("input_affine_matches_the_transformed_input");
        for (k, (xs, ws, s, p)) in CASES.iter().enumerate() {
            for &kern in &variants {
                let g = Conv2dGeom::new(xs, ws, *s, *p).with_kernels(kern);
                let x = rnd(xs.iter().product(), 10 + k as u64);
                let w = rnd(ws.iter().product(), 20 + k as u64);
                let dy = rnd(g.n * g.o * g.hw_out(), 30 + k as u64);
                let scale: Vec<f32> = (0..g.c).map(|i| 0.5 + 0.3 * i as f32).collect();
                let shift: Vec<f32> = (0..g.c).map(|i| 0.25 - 0.2 * i as f32).collect();
                let mut y = vec![0.0; x.len()];
                let hw = g.h * g.w;
                crate::norm::bn_apply(&mut y, &x, &scale, &shift, g.n, g.c, hw, true);
                let pre = Some(InputAffine {
                    scale: &scale,
                    shift: &shift,
                });
                let mut out = vec![f32::NAN; g.n * g.o * g.hw_out()];
                let mut scratch = vec![f32::NAN; g.scratch_len_pre()];
                conv2d_forward_pre(&mut out, &x, pre, &w, None, &g, &mut scratch);
                assert!(out == forward(&y, &w, None, &g), "forward, case {k}: {g:?}");
                let (mut dx, mut dw) = (vec![0.0; x.len()], vec![0.0; w.len()]);
                let mut partials = vec![f32::NAN; g.partials_len()];
                conv2d_backward_pre(
                    Some((&mut dx, Acc::Add)),
                    Some(&mut dw),
                    &dy,
                    &x,
                    pre,
                    &w,
                    &g,
                    &mut scratch,
                    &mut partials,
                );
                let (dx_ref, dw_ref) = backward(&dy, &y, &w, &g);
                assert!(dw == dw_ref, "weight gradient, case {k}: {g:?}");
                assert!(dx == dx_ref, "input gradient, case {k}: {g:?}");
            }
        }
    }

    #[test]
    #[should_panic(expected = "input affine scale 2 / shift 3 entries for 3 input channels")]
    fn input_affine_of_the_wrong_length_is_named() {
        let g = Conv2dGeom::new(&[1, 3, 4, 4], &[2, 3, 3, 3], 1, 1);
        let (x, w) = (vec![0.0; 48], vec![0.0; 54]);
        let mut out = vec![0.0; 32];
        let mut scratch = vec![0.0; g.scratch_len_pre()];
        let pre = Some(InputAffine {
            scale: &[1.0, 1.0],
            shift: &[0.0, 0.0, 0.0],
        });
        conv2d_forward_pre(&mut out, &x, pre, &w, None, &g, &mut scratch);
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
