//! Fused LSTM and GRU gate kernels: the gate nonlinearities and the state
//! update in one pass over the pre-activations, forward and backward.
//!
//! Conventions are PyTorch's (spec §4.5). Pre-activations come as one or two
//! row-major buffers, `gi` (input projection) and optionally `gh` (recurrent
//! projection), summed on the fly so a caller never materialises `gi + gh`.
//! - LSTM: `pre [B, 4H]` blocks `(i, f, g, o)`; `c' = σ(f)c + σ(i)tanh(g)`,
//!   `h' = σ(o) tanh(c')`.
//! - GRU: `gi, gh [B, 3H]` blocks `(r, z, n)`; the reset gate multiplies
//!   `gh_n` (recurrent matmul + bias) *before* the tanh:
//!   `n = tanh(gi_n + r ⊙ gh_n)`, `h' = (1 − z) n + z h`.
//!
//! Backward kernels recompute the gates from the pre-activations instead of
//! saving them: it costs the same transcendentals as the forward and keeps
//! no `[B, 4H]` context alive. They write the pre-activation gradient into a
//! scratch (replace) and add into state gradients.
//!
//! Rows are independent, so kernels go parallel over the batch above
//! [`crate::par::ELEMENTWISE_MIN`] elements (no reduction: exact for any split).

use crate::elementwise::{sigmoid8, tanh8};
use crate::matmul::Acc;
use rayon::prelude::*;
use wide::f32x8;

#[inline]
fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// Pre-activation `j` of a row: `gi[j] (+ gh[j])`.
#[inline]
fn pre_at(gi: &[f32], gh: Option<&[f32]>, j: usize) -> f32 {
    gi[j] + gh.map_or(0.0, |g| g[j])
}

/// An LSTM step's pre-activations `[b, 4h]` as one or two terms, `gi (+ gh)`.
#[derive(Clone, Copy, Debug)]
pub struct Pre<'a> {
    pub gi: &'a [f32],
    pub gh: Option<&'a [f32]>,
}

fn parallel(rows: usize, width: usize) -> bool {
    rows > 1 && rows * width >= crate::par::ELEMENTWISE_MIN
}

#[track_caller]
fn check_lstm(op: &str, gi: &[f32], gh: Option<&[f32]>, state: &[f32], b: usize, h: usize) {
    assert_eq!(
        gi.len(),
        b * 4 * h,
        "{op}: pre-activations have {} elements, [{b}, {}] expected",
        gi.len(),
        4 * h
    );
    if let Some(gh) = gh {
        assert_eq!(gh.len(), gi.len(), "{op}: gi and gh lengths differ");
    }
    assert_eq!(
        state.len(),
        b * h,
        "{op}: state has {} elements, [{b}, {h}] expected",
        state.len()
    );
}

/// LSTM forward: `c_out = σ(f) c + σ(i) tanh(g)`, `h_out = σ(o) tanh(c_out)`,
/// from `pre = gi (+ gh)` `[b, 4h]` and `c` `[b, h]`.
/// Eight units at a time with [`sigmoid8`] / [`tanh8`], as the sequence
/// kernels; the backward kernels below recompute the gates with libm's
/// functions, which differ from these by a few ulp.
///
/// # Panics
/// If a buffer length disagrees with `[b, 4h]` / `[b, h]`.
#[track_caller]
pub fn lstm_fwd(c_out: &mut [f32], h_out: &mut [f32], pre: Pre<'_>, c: &[f32], b: usize, h: usize) {
    let Pre { gi, gh } = pre;
    check_lstm("lstm_gates", gi, gh, c, b, h);
    assert!(
        c_out.len() == b * h && h_out.len() == b * h,
        "lstm_gates: output buffers"
    );
    if h == 0 {
        return;
    }
    let row = |r: usize, co: &mut [f32], ho: &mut [f32]| {
        let gi = &gi[r * 4 * h..(r + 1) * 4 * h];
        let gh = gh.map(|g| &g[r * 4 * h..(r + 1) * 4 * h]);
        let c = &c[r * h..(r + 1) * h];
        // Eight units at a time, the gate functions of the sequence kernel
        // ([`lstm_seq_fwd`]), so a single step and a sequence agree.
        let p8 = |j: usize, n: usize| match gh {
            Some(gh) => ld(gi, j, n) + ld(gh, j, n),
            None => ld(gi, j, n),
        };
        for j in (0..h).step_by(L) {
            let n = L.min(h - j);
            let i = sigmoid8(p8(j, n));
            let f = sigmoid8(p8(h + j, n));
            let g = tanh8(p8(2 * h + j, n));
            let o = sigmoid8(p8(3 * h + j, n));
            let cn = f * ld(c, j, n) + i * g;
            st(co, j, n, cn);
            st(ho, j, n, o * tanh8(cn));
        }
    };
    if parallel(b, 4 * h) {
        c_out
            .par_chunks_mut(h)
            .zip(h_out.par_chunks_mut(h))
            .enumerate()
            .for_each(|(r, (co, ho))| row(r, co, ho));
    } else {
        for (r, (co, ho)) in c_out.chunks_mut(h).zip(h_out.chunks_mut(h)).enumerate() {
            row(r, co, ho);
        }
    }
}

/// Backward of the `c'` output of [`lstm_fwd`] given `gc = ∂L/∂c'` `[b, h]`.
///
/// Writes `∂L/∂pre` of the `(i, f, g)` blocks into `dpre_ifg` `[b, 3h]`
/// (replace): `dpre_i = gc·g·i(1−i)`, `dpre_f = gc·c·f(1−f)`, `dpre_g = gc·i·(1−g²)`;
/// adds `gc·f` into `dc` when given.
#[track_caller]
pub fn lstm_bwd_c(
    dpre_ifg: &mut [f32],
    mut dc: Option<&mut [f32]>,
    gc: &[f32],
    pre: Pre<'_>,
    c: &[f32],
    b: usize,
    h: usize,
) {
    let Pre { gi, gh } = pre;
    check_lstm("lstm_gates backward (c')", gi, gh, c, b, h);
    assert!(
        dpre_ifg.len() == b * 3 * h && gc.len() == b * h,
        "lstm_gates backward (c'): gradient buffers"
    );
    for r in 0..b {
        let gi = &gi[r * 4 * h..(r + 1) * 4 * h];
        let gh = gh.map(|g| &g[r * 4 * h..(r + 1) * 4 * h]);
        let (c, gc) = (&c[r * h..(r + 1) * h], &gc[r * h..(r + 1) * h]);
        let d = &mut dpre_ifg[r * 3 * h..(r + 1) * 3 * h];
        for j in 0..h {
            let i = sigmoid(pre_at(gi, gh, j));
            let f = sigmoid(pre_at(gi, gh, h + j));
            let g = pre_at(gi, gh, 2 * h + j).tanh();
            d[j] = gc[j] * g * i * (1.0 - i);
            d[h + j] = gc[j] * c[j] * f * (1.0 - f);
            d[2 * h + j] = gc[j] * i * (1.0 - g * g);
            if let Some(dc) = dc.as_deref_mut() {
                dc[r * h + j] += gc[j] * f;
            }
        }
    }
}

/// Backward of the `h'` output of [`lstm_fwd`] given `gh_out = ∂L/∂h'` `[b, h]`
/// and the cell output `c_new` `[b, h]`.
///
/// Writes `dpre_o = gh_out·tanh(c')·o(1−o)` into `dpre_o` `[b, h]` (replace)
/// and adds `gh_out·o·(1 − tanh²c')` into `dc_new` when given.
#[track_caller]
pub fn lstm_bwd_h(
    dpre_o: &mut [f32],
    mut dc_new: Option<&mut [f32]>,
    gh_out: &[f32],
    pre: Pre<'_>,
    c_new: &[f32],
    b: usize,
    h: usize,
) {
    let Pre { gi, gh } = pre;
    check_lstm("lstm_gates backward (h')", gi, gh, c_new, b, h);
    assert!(
        dpre_o.len() == b * h && gh_out.len() == b * h,
        "lstm_gates backward (h'): gradient buffers"
    );
    for r in 0..b {
        let gi = &gi[r * 4 * h..(r + 1) * 4 * h];
        let gh = gh.map(|g| &g[r * 4 * h..(r + 1) * 4 * h]);
        for j in 0..h {
            let k = r * h + j;
            let o = sigmoid(pre_at(gi, gh, 3 * h + j));
            let tc = c_new[k].tanh();
            dpre_o[k] = gh_out[k] * tc * o * (1.0 - o);
            if let Some(dc) = dc_new.as_deref_mut() {
                dc[k] += gh_out[k] * o * (1.0 - tc * tc);
            }
        }
    }
}

#[track_caller]
fn check_gru(op: &str, gi: &[f32], gh: &[f32], hs: &[f32], b: usize, h: usize) {
    assert_eq!(
        gi.len(),
        b * 3 * h,
        "{op}: gi has {} elements, [{b}, {}] expected",
        gi.len(),
        3 * h
    );
    assert_eq!(
        gh.len(),
        b * 3 * h,
        "{op}: gh has {} elements, [{b}, {}] expected",
        gh.len(),
        3 * h
    );
    assert_eq!(
        hs.len(),
        b * h,
        "{op}: h has {} elements, [{b}, {h}] expected",
        hs.len()
    );
}

/// GRU forward: `r = σ(gi_r + gh_r)`, `z = σ(gi_z + gh_z)`,
/// `n = tanh(gi_n + r ⊙ gh_n)`, `out = (1 − z) n + z h`.
///
/// # Panics
/// If a buffer length disagrees with `[b, 3h]` / `[b, h]`.
#[track_caller]
pub fn gru_fwd(out: &mut [f32], gi: &[f32], gh: &[f32], hs: &[f32], b: usize, h: usize) {
    check_gru("gru_gates", gi, gh, hs, b, h);
    assert_eq!(out.len(), b * h, "gru_gates: output buffer");
    if h == 0 {
        return;
    }
    let row = |r: usize, o: &mut [f32]| {
        let (gi, gh) = (
            &gi[r * 3 * h..(r + 1) * 3 * h],
            &gh[r * 3 * h..(r + 1) * 3 * h],
        );
        let hr = &hs[r * h..(r + 1) * h];
        for j in 0..h {
            let rg = sigmoid(gi[j] + gh[j]);
            let z = sigmoid(gi[h + j] + gh[h + j]);
            let n = (gi[2 * h + j] + rg * gh[2 * h + j]).tanh();
            o[j] = (1.0 - z) * n + z * hr[j];
        }
    };
    if parallel(b, 3 * h) {
        out.par_chunks_mut(h)
            .enumerate()
            .for_each(|(r, o)| row(r, o));
    } else {
        for (r, o) in out.chunks_mut(h).enumerate() {
            row(r, o);
        }
    }
}

/// What [`gru_bwd`] writes: `dgi`, `dgh` `[b, 3h]` (replace) and, when
/// given, `dh` `[b, h]` (add).
#[derive(Debug)]
pub struct GruGrads<'a> {
    pub dgi: &'a mut [f32],
    pub dgh: &'a mut [f32],
    pub dh: Option<&'a mut [f32]>,
}

/// Backward of [`gru_fwd`] given `g = ∂L/∂h'` `[b, h]`.
///
/// Writes `dgi`, `dgh` `[b, 3h]` (replace): with `dn_pre = g(1−z)(1−n²)`,
/// `dz_pre = g(h−n)z(1−z)`, `dr_pre = dn_pre·gh_n·r(1−r)`:
/// `dgi = (dr_pre, dz_pre, dn_pre)`, `dgh = (dr_pre, dz_pre, dn_pre·r)`;
/// adds `g·z` into `dh` when given.
#[track_caller]
pub fn gru_bwd(
    grads: GruGrads<'_>,
    g: &[f32],
    gi: &[f32],
    gh: &[f32],
    hs: &[f32],
    b: usize,
    h: usize,
) {
    let GruGrads { dgi, dgh, mut dh } = grads;
    check_gru("gru_gates backward", gi, gh, hs, b, h);
    assert!(
        dgi.len() == gi.len() && dgh.len() == gh.len() && g.len() == b * h,
        "gru_gates backward: gradient buffers"
    );
    for r in 0..b {
        let (o3, o1) = (r * 3 * h, r * h);
        for j in 0..h {
            let (jr, jz, jn) = (o3 + j, o3 + h + j, o3 + 2 * h + j);
            let rg = sigmoid(gi[jr] + gh[jr]);
            let z = sigmoid(gi[jz] + gh[jz]);
            let n = (gi[jn] + rg * gh[jn]).tanh();
            let gv = g[o1 + j];
            let dn_pre = gv * (1.0 - z) * (1.0 - n * n);
            let dz_pre = gv * (hs[o1 + j] - n) * z * (1.0 - z);
            let dr_pre = dn_pre * gh[jn] * rg * (1.0 - rg);
            dgi[jr] = dr_pre;
            dgh[jr] = dr_pre;
            dgi[jz] = dz_pre;
            dgh[jz] = dz_pre;
            dgi[jn] = dn_pre;
            dgh[jn] = dn_pre * rg;
            if let Some(dh) = dh.as_deref_mut() {
                dh[o1 + j] += gv * z;
            }
        }
    }
}

/// `dst[r, off..off+w] += src[r, ..]` for `dst` `[rows, cols]`, `src` `[rows, w]`:
/// scatters a gradient of some gate blocks into a full pre-activation gradient.
#[track_caller]
pub fn add_cols(dst: &mut [f32], cols: usize, off: usize, src: &[f32], w: usize) {
    assert!(
        off + w <= cols && w > 0 && dst.len() / cols == src.len() / w,
        "add_cols: [{}, {w}] into columns {off}..{} of [{}, {cols}]",
        src.len() / w.max(1),
        off + w,
        dst.len() / cols.max(1)
    );
    for (d, s) in dst.chunks_exact_mut(cols).zip(src.chunks_exact(w)) {
        for (a, &b) in d[off..off + w].iter_mut().zip(s) {
            *a += b;
        }
    }
}

// ---------------------------------------------------------------------------
// Whole-sequence kernels: T steps of B rows, time-major (row t·B + b).
//
// The forward runs one recurrent GEMM per step straight into the step's
// pre-activation rows (faer-parallel at these sizes), then the fused SIMD
// gate pass in place, keeping the gate *activations* for the backward (so
// the backward evaluates no transcendental but tanh(c)). The previous hidden
// state of every step is kept too (`hprev`, with the resets applied): the
// backward then gets ∂W_hh as ONE GEMM `dgatesᵀ · hprev` over all T·B rows
// instead of T thin ones, and ∂b_hh as one column sum.

/// Sizes of a sequence kernel: `steps` T, `batch` B, `hidden` H.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SeqDims {
    pub steps: usize,
    pub batch: usize,
    pub hidden: usize,
}

const L: usize = 8;

/// Size (in `[B, H]` blocks) of the backward kernels' `partials` scratch:
/// the most pieces a step's state-gradient GEMM is cut into.
pub const SEQ_PIECES_MAX: usize = 4;

/// Lanes `j..j+n` of `s` (n ≤ 8), zero-padded: tails run the same SIMD code
/// as full vectors, so a tiny test shape checks the fast path too.
#[inline(always)]
fn ld(s: &[f32], j: usize, n: usize) -> f32x8 {
    if n == L {
        f32x8::from(<[f32; L]>::try_from(&s[j..j + L]).expect("8 lanes"))
    } else {
        let mut a = [0.0f32; L];
        a[..n].copy_from_slice(&s[j..j + n]);
        f32x8::from(a)
    }
}

/// Stores lanes `0..n` of `v` at `d[j..j+n]` (n ≤ 8). A full vector takes
/// the constant-length branch, which compiles to one vector store; the
/// variable-length copy alone was a call to libc's `memmove` for every 8
/// values (0.8 % of `lstm1024/seq_fwd_bwd`'s samples on a Zen 3).
#[inline(always)]
fn st(d: &mut [f32], j: usize, n: usize, v: f32x8) {
    if n == L {
        d[j..j + L].copy_from_slice(&v.to_array());
    } else {
        d[j..j + n].copy_from_slice(&v.to_array()[..n]);
    }
}

/// Run `f(r, a_r, b_r, c_r)` over rows `r` in `0..b` of three buffers of
/// `b` rows each (row widths `len / b`), in parallel when `b` rows of
/// `work` values are big enough (rows are independent: exact for any split).
fn for_rows<A, B2, C, F>(b: usize, work: usize, a: &mut [A], bb: &mut [B2], c: &mut [C], f: F)
where
    A: Send,
    B2: Send,
    C: Send,
    F: Fn(usize, &mut [A], &mut [B2], &mut [C]) + Sync,
{
    assert!(
        b > 0
            && a.len().is_multiple_of(b)
            && bb.len().is_multiple_of(b)
            && c.len().is_multiple_of(b),
        "for_rows: buffers of {}, {}, {} elements for {b} rows",
        a.len(),
        bb.len(),
        c.len()
    );
    let (wa, wb, wc) = (a.len() / b, bb.len() / b, c.len() / b);
    if parallel(b, work) {
        a.par_chunks_mut(wa)
            .zip(bb.par_chunks_mut(wb))
            .zip(c.par_chunks_mut(wc))
            .enumerate()
            .for_each(|(r, ((x, y), z))| f(r, x, y, z));
    } else {
        for (r, ((x, y), z)) in a
            .chunks_mut(wa)
            .zip(bb.chunks_mut(wb))
            .zip(c.chunks_mut(wc))
            .enumerate()
        {
            f(r, x, y, z);
        }
    }
}

/// Keep factor of row `r` of step `t` (1 without resets).
#[inline]
fn keep_at(keep: Option<&[f32]>, t: usize, b: usize, r: usize) -> f32 {
    keep.map_or(1.0, |k| k[t * b + r])
}

#[track_caller]
fn check_seq(op: &str, d: SeqDims, bufs: &[(&str, usize, usize)]) {
    for &(name, len, want) in bufs {
        assert_eq!(
            len, want,
            "{op}: {name} has {len} elements, {want} expected for T {} · B {} · H {}",
            d.steps, d.batch, d.hidden
        );
    }
}

/// `dst[r, j] (+)= src[j, r]` for `dst` `[rows, cols]`, `src` `[cols, rows]`:
/// 8×8 blocks through AVX2 registers where the build has AVX2 (the project's
/// `x86-64-v3` target), the tails (and other targets) element by element,
/// in column blocks so the strided reads of `src` stay in L1. Large ones are
/// cut into blocks of 8·k rows of `dst`, one per thread (every element is
/// moved or added on its own, so any cut gives the same bits).
fn transpose_into(dst: &mut [f32], add: bool, src: &[f32], rows: usize, cols: usize) {
    assert!(
        dst.len() == rows * cols && src.len() == rows * cols,
        "transpose_into: dst {} and src {} for [{rows}, {cols}]",
        dst.len(),
        src.len()
    );
    if rows * cols == 0 {
        return;
    }
    let threads = crate::par::threads();
    if rows * cols < crate::par::ELEMENTWISE_MIN || threads < 2 || rows < 16 {
        transpose_rows(dst, add, src, rows, cols, 0);
        return;
    }
    let per = rows.div_ceil(threads).div_ceil(8) * 8;
    dst.par_chunks_mut(per * cols)
        .enumerate()
        .for_each(|(i, d)| transpose_rows(d, add, src, rows, cols, i * per));
}

/// Rows `r_lo..r_lo + dst.len() / cols` of [`transpose_into`] into `dst`
/// (those rows only; `r_lo` a multiple of 8 or 0).
fn transpose_rows(dst: &mut [f32], add: bool, src: &[f32], rows: usize, cols: usize, r_lo: usize) {
    let r_hi = r_lo + dst.len() / cols;
    #[cfg(all(target_arch = "x86_64", target_feature = "avx2"))]
    let (r8, c8) = (r_lo + (r_hi - r_lo) / 8 * 8, cols / 8 * 8);
    #[cfg(not(all(target_arch = "x86_64", target_feature = "avx2")))]
    let (r8, c8) = (r_lo, 0);
    #[cfg(all(target_arch = "x86_64", target_feature = "avx2"))]
    {
        for j0 in (0..c8).step_by(8) {
            for r0 in (r_lo..r8).step_by(8) {
                // SAFETY: rows r0..r0+8 of dst (rows r0 − r_lo.. of this
                // slice) and src rows j0..j0+8 at columns r0..r0+8 are in
                // bounds (r0 + 8 ≤ r_hi ≤ rows, j0 + 8 ≤ cols, lengths
                // checked by the caller); AVX2 is enabled at compile time.
                unsafe {
                    block8(
                        dst.as_mut_ptr(),
                        cols,
                        src.as_ptr(),
                        rows,
                        r0,
                        r0 - r_lo,
                        j0,
                        add,
                    )
                };
            }
        }
    }
    let mut scalar = |lo: usize, hi: usize, j_lo: usize, j_hi: usize| {
        const BLOCK: usize = 64;
        for jb in (j_lo..j_hi).step_by(BLOCK) {
            let je = (jb + BLOCK).min(j_hi);
            for r in lo..hi {
                let row = &mut dst[(r - r_lo) * cols..(r - r_lo + 1) * cols];
                for (j, d) in (jb..je).zip(&mut row[jb..je]) {
                    let v = src[j * rows + r];
                    *d = if add { *d + v } else { v };
                }
            }
        }
    };
    // Columns past the 8-blocks for every row, then rows past them.
    scalar(r_lo, r_hi, c8, cols);
    scalar(r8, r_hi, 0, c8);
}

/// One 8×8 block of [`transpose_into`]: dst rows `d0..d0+8` (row `r0` of
/// the whole transpose is row `d0` of `dst`), columns `j0..j0+8` from src
/// rows `j0..j0+8`, columns `r0..r0+8`.
///
/// # Safety
/// Both blocks must be in bounds (`ldd`, `lds` the row lengths).
#[cfg(all(target_arch = "x86_64", target_feature = "avx2"))]
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn block8(
    dst: *mut f32,
    ldd: usize,
    src: *const f32,
    lds: usize,
    r0: usize,
    d0: usize,
    j0: usize,
    add: bool,
) {
    use std::arch::x86_64::*;
    let ld = |i: usize| _mm256_loadu_ps(src.add((j0 + i) * lds + r0));
    let (a0, a1, a2, a3) = (ld(0), ld(1), ld(2), ld(3));
    let (a4, a5, a6, a7) = (ld(4), ld(5), ld(6), ld(7));
    let (t0, t1) = (_mm256_unpacklo_ps(a0, a1), _mm256_unpackhi_ps(a0, a1));
    let (t2, t3) = (_mm256_unpacklo_ps(a2, a3), _mm256_unpackhi_ps(a2, a3));
    let (t4, t5) = (_mm256_unpacklo_ps(a4, a5), _mm256_unpackhi_ps(a4, a5));
    let (t6, t7) = (_mm256_unpacklo_ps(a6, a7), _mm256_unpackhi_ps(a6, a7));
    let u0 = _mm256_shuffle_ps::<0x44>(t0, t2);
    let u1 = _mm256_shuffle_ps::<0xEE>(t0, t2);
    let u2 = _mm256_shuffle_ps::<0x44>(t1, t3);
    let u3 = _mm256_shuffle_ps::<0xEE>(t1, t3);
    let u4 = _mm256_shuffle_ps::<0x44>(t4, t6);
    let u5 = _mm256_shuffle_ps::<0xEE>(t4, t6);
    let u6 = _mm256_shuffle_ps::<0x44>(t5, t7);
    let u7 = _mm256_shuffle_ps::<0xEE>(t5, t7);
    let out = [
        _mm256_permute2f128_ps::<0x20>(u0, u4),
        _mm256_permute2f128_ps::<0x20>(u1, u5),
        _mm256_permute2f128_ps::<0x20>(u2, u6),
        _mm256_permute2f128_ps::<0x20>(u3, u7),
        _mm256_permute2f128_ps::<0x31>(u0, u4),
        _mm256_permute2f128_ps::<0x31>(u1, u5),
        _mm256_permute2f128_ps::<0x31>(u2, u6),
        _mm256_permute2f128_ps::<0x31>(u3, u7),
    ];
    for (i, v) in out.into_iter().enumerate() {
        let d = dst.add((d0 + i) * ldd + j0);
        let v = if add {
            _mm256_add_ps(_mm256_loadu_ps(d), v)
        } else {
            v
        };
        _mm256_storeu_ps(d, v);
    }
}

/// How many pieces a recurrent GEMM is cut into: one per thread when faer
/// would go parallel. The pieces run as sequential GEMMs under one rayon
/// join, instead of faer's parallel GEMM with its several barriers per call
/// (a step's GEMM is only ~0.5 GFLOP, so those barriers showed in profiles).
fn pieces(par: faer::Par, g: usize) -> usize {
    match par {
        faer::Par::Seq => 1,
        _ => crate::par::threads().min(SEQ_PIECES_MAX).min(g / L).max(1),
    }
}

/// Sequences at least this long pack W_hh for our kernel (packing costs
/// about one step's product).
const PACK_MIN_STEPS: usize = 3;

/// The recurrent weight of a sequence, packed once for our GEMM kernel when
/// it is used (see [`crate::sgemm`]): every step multiplies by the same W_hh.
/// The packing runs on the sequence's threads into a buffer kept per thread
/// ([`PACKED`]), so a 4096 × 1024 W_hh costs no allocation or zero-fill per
/// call.
struct Recurrent<'a> {
    w_hh: &'a [f32],
    /// W_hh is `[g, h]`: G = 4H (LSTM) or 3H (GRU) rows of H.
    g: usize,
    h: usize,
    packed: Option<crate::sgemm::PackedA>,
}

thread_local! {
    /// The packing buffer a [`Recurrent`] takes and gives back on drop (a
    /// second one alive on the same thread finds it empty and allocates).
    static PACKED: std::cell::Cell<crate::sgemm::PackedA> =
        std::cell::Cell::new(crate::sgemm::PackedA::new());
}

impl<'a> Recurrent<'a> {
    /// `w_hh` `[G, H]` for steps of batch `b`; packed when the step product
    /// is large enough for our kernel and `allow_packed`.
    fn new(w_hh: &'a [f32], g: usize, h: usize, b: usize, allow_packed: bool) -> Self {
        Self::packed_as(w_hh, (g, h), b, allow_packed, true)
    }

    /// `w_hh` `[G, H]` for the state-gradient products of a backward pass
    /// with batch `b`: packed as `W_hhᵀ` `[H, G]` when large enough.
    fn new_transposed(w_hh: &'a [f32], g: usize, h: usize, b: usize, allow_packed: bool) -> Self {
        Self::packed_as(w_hh, (g, h), b, allow_packed, false)
    }

    /// `w_hh` `[g, h]`, packed as W_hh itself (`row_major`, `[m, k]` =
    /// `[g, h]`) or as W_hhᵀ (`[h, g]`).
    fn packed_as(
        w_hh: &'a [f32],
        (g, h): (usize, usize),
        b: usize,
        allow_packed: bool,
        row_major: bool,
    ) -> Self {
        let (m, k) = if row_major { (g, h) } else { (h, g) };
        let use_ours =
            allow_packed && crate::sgemm::available() && m * k * b >= crate::matmul::SGEMM_MIN;
        let packed = use_ours.then(|| {
            let threads = crate::par::par_threads(crate::par::faer_par(m * k * b));
            let mut pa = PACKED.with(|c| c.take());
            pa.repack(w_hh, m, k, row_major, threads);
            pa
        });
        Self { w_hh, g, h, packed }
    }
}

impl Drop for Recurrent<'_> {
    fn drop(&mut self) {
        if let Some(pa) = self.packed.take() {
            PACKED.with(|c| c.set(pa));
        }
    }
}

/// The recurrent product of one step, `dst[B, G] += hp[B, H] · W_hhᵀ`
/// (`w_hh` `[G, H]`). It is computed as `(W_hh · hpᵀ)` `[G, B]` into
/// `scratch`, then added transposed: this orientation runs about 1.4×
/// faster at B = 64, H = 1024 (measured with faer), and its G rows split into
/// contiguous blocks of W_hh and `scratch`, one per thread. With a packed
/// W_hh our kernel does the split itself (1.1–1.2× faer's at these shapes,
/// `examples/gemm_cmp.rs` with `PACKED=1`).
fn recurrent_gemm(
    dst: &mut [f32],
    scratch: &mut [f32],
    hp: &[f32],
    rec: &Recurrent<'_>,
    b: usize,
    par: faer::Par,
) {
    let (g, h) = (rec.g, rec.h);
    let parts = pieces(par, g);
    if let Some(pa) = &rec.packed {
        assert!(
            pa.shape() == (g, h) && hp.len() == b * h && scratch.len() >= g * b,
            "recurrent_gemm: packed W_hh {:?} for [G, H] = [{g}, {h}]; hp {} for [B, H] = [{b}, {h}]; scratch {} < G·B = {}",
            pa.shape(),
            hp.len(),
            scratch.len(),
            g * b
        );
        // SAFETY: shapes checked above; `scratch` is a distinct &mut slice.
        unsafe {
            crate::sgemm::sgemm_packed(
                pa,
                b,
                1.0,
                crate::sgemm::Strided {
                    ptr: hp.as_ptr(),
                    rs: 1,
                    cs: h,
                },
                scratch.as_mut_ptr(),
                b,
                false,
                parts,
            );
        }
        transpose_into(dst, true, &scratch[..g * b], b, g);
        return;
    }
    let w_hh = rec.w_hh;
    let rows = g.div_ceil(parts);
    scratch
        .par_chunks_mut(rows * b)
        .zip(w_hh.par_chunks(rows * h))
        .for_each(|(s, w)| {
            let gr = s.len() / b;
            crate::matmul::gemm(
                s,
                Acc::Replace,
                w,
                false,
                hp,
                true,
                gr,
                h,
                b,
                1.0,
                faer::Par::Seq,
            );
        });
    transpose_into(dst, true, &scratch[..g * b], b, g);
}

/// The state gradient of one step, `dst[B, H] (+)= dpre[B, G] · W_hh[G, H]`.
///
/// With a packed `W_hhᵀ` (see [`Recurrent::new_transposed`]) our kernel
/// computes `W_hhᵀ · dpreᵀ` `[H, B]` into `partials` (cut along H, one block
/// per thread: no partial sums), which is then stored transposed into `dst`.
/// Otherwise faer, cut along G into one piece per thread: piece p writes its
/// partial product into `partials[p]` (`[pieces, B, H]` scratch), then the
/// partials are added into `dst` in piece order (a fixed combination for a
/// fixed thread count).
fn state_grad_gemm(
    dst: &mut [f32],
    acc: Acc,
    partials: &mut [f32],
    dpre: &[f32],
    rec: &Recurrent<'_>,
    b: usize,
    par: faer::Par,
) {
    let (g, h) = (rec.g, rec.h);
    let parts = pieces(par, g);
    if let Some(pa) = &rec.packed {
        assert!(
            pa.shape() == (h, g) && dpre.len() == b * g && partials.len() >= b * h && dst.len() == b * h,
            "state_grad_gemm: packed W_hhᵀ {:?} for [H, G] = [{h}, {g}]; dpre {} for [B, G] = [{b}, {g}]; partials {} < B·H = {}; dst {}",
            pa.shape(),
            dpre.len(),
            partials.len(),
            b * h,
            dst.len()
        );
        // SAFETY: shapes checked above; `partials` is a distinct &mut slice.
        unsafe {
            crate::sgemm::sgemm_packed(
                pa,
                b,
                1.0,
                crate::sgemm::Strided {
                    ptr: dpre.as_ptr(),
                    rs: 1,
                    cs: g,
                },
                partials.as_mut_ptr(),
                b,
                false,
                parts,
            );
        }
        transpose_into(dst, acc == Acc::Add, &partials[..b * h], b, h);
        return;
    }
    let w_hh = rec.w_hh;
    if parts == 1 {
        crate::matmul::gemm(
            dst,
            acc,
            dpre,
            false,
            w_hh,
            false,
            b,
            g,
            h,
            1.0,
            faer::Par::Seq,
        );
        return;
    }
    let cols = g.div_ceil(parts);
    partials[..parts * b * h]
        .par_chunks_mut(b * h)
        .enumerate()
        .for_each(|(p, out)| {
            let k0 = p * cols;
            let k1 = (k0 + cols).min(g);
            // dpre[:, k0..k1] is a strided view (row stride G), W_hh[k0..k1, :] contiguous.
            let lhs = faer::mat::MatRef::from_row_major_slice_with_stride(
                &dpre[k0..(b - 1) * g + k1],
                b,
                k1 - k0,
                g,
            );
            let rhs = faer::mat::MatRef::from_row_major_slice(&w_hh[k0 * h..k1 * h], k1 - k0, h);
            let out = faer::mat::MatMut::from_row_major_slice_mut(out, b, h);
            faer::linalg::matmul::matmul(out, faer::Accum::Replace, lhs, rhs, 1.0, faer::Par::Seq);
        });
    if acc == Acc::Replace {
        dst.copy_from_slice(&partials[..b * h]);
    } else {
        crate::elementwise::add_assign(dst, &partials[..b * h]);
    }
    for p in 1..parts {
        crate::elementwise::add_assign(dst, &partials[p * b * h..(p + 1) * b * h]);
    }
}

/// `dst[j] += Σ_r src[r, j]` over the rows of `src` `[rows, cols]`, each
/// column summed in row order (parallel over column blocks: exact for any split).
pub fn col_sums_add(dst: &mut [f32], src: &[f32], cols: usize) {
    assert!(
        cols > 0 && dst.len() == cols && src.len().is_multiple_of(cols),
        "col_sums_add: [{}] from {} elements in rows of {cols}",
        dst.len(),
        src.len()
    );
    const BLOCK: usize = 256;
    let block = |j0: usize, d: &mut [f32]| {
        let w = d.len();
        for row in src.chunks_exact(cols) {
            for (a, &v) in d.iter_mut().zip(&row[j0..j0 + w]) {
                *a += v;
            }
        }
    };
    if parallel(src.len() / cols, cols) && cols > BLOCK {
        dst.par_chunks_mut(BLOCK)
            .enumerate()
            .for_each(|(i, d)| block(i * BLOCK, d));
    } else {
        block(0, dst);
    }
}

/// The time loop of the sequence forwards, shared by the LSTM and the GRU:
/// for each step t, `hprev_t ← keep_t ⊙ h_{t−1}` (h0 at t = 0; no `keep` =
/// all ones), then `cell(t, hprev_t, h_t)`, the variant's recurrent GEMM and
/// gate maths, which writes h_t `[B, H]`.
fn forward_steps(
    d: SeqDims,
    hs: &mut [f32],
    hprev: &mut [f32],
    h0: &[f32],
    keep: Option<&[f32]>,
    mut cell: impl FnMut(usize, &[f32], &mut [f32]),
) {
    let (b, h) = (d.batch, d.hidden);
    let bh = b * h;
    for t in 0..d.steps {
        let (done_h, cur_h) = hs.split_at_mut(t * bh);
        let h_last = if t == 0 { h0 } else { &done_h[(t - 1) * bh..] };
        let hp = &mut hprev[t * bh..(t + 1) * bh];
        for (r, (dst, src)) in hp
            .chunks_exact_mut(h)
            .zip(h_last.chunks_exact(h))
            .enumerate()
        {
            let k = keep_at(keep, t, b, r);
            for (x, &y) in dst.iter_mut().zip(src) {
                *x = k * y;
            }
        }
        cell(t, hp, &mut cur_h[..bh]);
    }
}

/// The time loop of the sequence backwards, shared by the LSTM and the GRU:
/// for t = T−1 down to 0, `cell(t, dpre_t, carry)`, the variant's gate
/// maths, writes step t's rows of `dpre` `[T·B, G]` (the gradient of the
/// step's recurrent product `hprev_t · W_hhᵀ`) from `carry` `[B, H]`, the
/// gradient that step t+1's product sent back (zeros before the first
/// step); then `carry (acc)= dpre_t · W_hh`, the gradient of `hprev_t`.
/// `partials` is [`state_grad_gemm`]'s scratch.
fn backward_steps(
    d: SeqDims,
    w_hh: &[f32],
    dpre: &mut [f32],
    carry: &mut [f32],
    acc: Acc,
    partials: &mut [f32],
    mut cell: impl FnMut(usize, &mut [f32], &mut [f32]),
) {
    let SeqDims {
        steps: t_len,
        batch: b,
        hidden: h,
    } = d;
    let g = w_hh.len() / h;
    let par = crate::par::faer_par(b * h * g);
    let rec = Recurrent::new_transposed(w_hh, g, h, b, t_len >= PACK_MIN_STEPS);
    for t in (0..t_len).rev() {
        let dpre_t = &mut dpre[t * b * g..(t + 1) * b * g];
        cell(t, dpre_t, carry);
        state_grad_gemm(carry, acc, partials, dpre_t, &rec, b, par);
    }
}

/// What [`lstm_seq_fwd`] writes: `hs`, `cs` `[T·B, H]`, `act` `[T·B, 4H]`,
/// `hprev` `[T·B, H]`; `scratch` `[B, 4H]`.
#[derive(Debug)]
pub struct LstmSeqOut<'a> {
    pub hs: &'a mut [f32],
    pub cs: &'a mut [f32],
    pub act: &'a mut [f32],
    pub hprev: &'a mut [f32],
    pub scratch: &'a mut [f32],
}

/// What [`lstm_seq_fwd`] reads: `gi` `[T·B, 4H]`, `w_hh` `[4H, H]`, `b_hh`
/// `[4H]`, `h0`, `c0` `[B, H]`, `keep` `[T·B]`.
#[derive(Clone, Copy, Debug)]
pub struct LstmSeqIn<'a> {
    pub gi: &'a [f32],
    pub w_hh: &'a [f32],
    pub b_hh: Option<&'a [f32]>,
    pub h0: &'a [f32],
    pub c0: &'a [f32],
    pub keep: Option<&'a [f32]>,
}

/// LSTM forward over a whole sequence.
///
/// Inputs: `gi` `[T·B, 4H]` (input projection with its bias), `w_hh`
/// `[4H, H]`, `b_hh` `[4H]`, `h0`, `c0` `[B, H]`, optional `keep` `[T·B]`
/// (0 resets row b's state to zero before step t, 1 keeps it).
/// Outputs: `hs`, `cs` `[T·B, H]` (h_t, c_t), `act` `[T·B, 4H]` (σ(i), σ(f),
/// tanh(g), σ(o)), `hprev` `[T·B, H]` (keep ⊙ h_{t−1}, the GEMM's left operand).
/// `scratch` `[B, 4H]` is scratch.
///
/// # Panics
/// If a buffer length disagrees with the dims.
#[track_caller]
pub fn lstm_seq_fwd(out: LstmSeqOut<'_>, inp: LstmSeqIn<'_>, d: SeqDims) {
    let LstmSeqOut {
        hs,
        cs,
        act,
        hprev,
        scratch,
    } = out;
    let LstmSeqIn {
        gi,
        w_hh,
        b_hh,
        h0,
        c0,
        keep,
    } = inp;
    let SeqDims {
        steps: t_len,
        batch: b,
        hidden: h,
    } = d;
    let (g, bh, rows) = (4 * h, b * h, t_len * b);
    check_seq(
        "lstm_seq",
        d,
        &[
            ("hs", hs.len(), rows * h),
            ("cs", cs.len(), rows * h),
            ("act", act.len(), rows * g),
            ("hprev", hprev.len(), rows * h),
            ("scratch", scratch.len(), b * g),
            ("gi", gi.len(), rows * g),
            ("w_hh", w_hh.len(), g * h),
            ("b_hh", b_hh.map_or(g, <[f32]>::len), g),
            ("h0", h0.len(), bh),
            ("c0", c0.len(), bh),
            ("keep", keep.map_or(rows, <[f32]>::len), rows),
        ],
    );
    if rows == 0 || h == 0 {
        return;
    }
    // act = gi + b_hh in one pass, rows over the threads.
    match b_hh {
        Some(bias) => act
            .par_chunks_exact_mut(g)
            .zip(gi.par_chunks_exact(g))
            .for_each(|(row, src)| {
                for ((a, &x), &v) in row.iter_mut().zip(src).zip(bias) {
                    *a = x + v;
                }
            }),
        None => act.copy_from_slice(gi),
    }
    let par = crate::par::faer_par(b * h * g);
    let rec = Recurrent::new(w_hh, g, h, b, t_len >= PACK_MIN_STEPS);
    forward_steps(d, hs, hprev, h0, keep, |t, hp, h_t| {
        let (done_c, cur_c) = cs.split_at_mut(t * bh);
        let c_last = if t == 0 { c0 } else { &done_c[(t - 1) * bh..] };
        let a_t = &mut act[t * b * g..(t + 1) * b * g];
        recurrent_gemm(a_t, scratch, hp, &rec, b, par);
        for_rows(b, g, a_t, &mut cur_c[..bh], h_t, |r, a, c, ho| {
            let k = f32x8::splat(keep_at(keep, t, b, r));
            let cp = &c_last[r * h..(r + 1) * h];
            for j in (0..h).step_by(L) {
                let n = L.min(h - j);
                let i = sigmoid8(ld(a, j, n));
                let f = sigmoid8(ld(a, h + j, n));
                let gg = tanh8(ld(a, 2 * h + j, n));
                let o = sigmoid8(ld(a, 3 * h + j, n));
                let cn = f * (k * ld(cp, j, n)) + i * gg;
                st(a, j, n, i);
                st(a, h + j, n, f);
                st(a, 2 * h + j, n, gg);
                st(a, 3 * h + j, n, o);
                st(c, j, n, cn);
                st(ho, j, n, o * tanh8(cn));
            }
        });
    });
}

/// What [`lstm_seq_bwd`] writes: `dgates` `[T·B, 4H]`, `dh0`, `dc0`
/// `[B, H]`; `carry` `[B, H]` and `partials` are scratch.
#[derive(Debug)]
pub struct LstmSeqGrads<'a> {
    pub dgates: &'a mut [f32],
    pub dh0: &'a mut [f32],
    pub dc0: &'a mut [f32],
    pub carry: &'a mut [f32],
    pub partials: &'a mut [f32],
}

/// What [`lstm_seq_bwd`] reads: the seeds `ghs` `[T·B, H]` and `gc_last`
/// `[B, H]` (absent = 0), and from the forward `act`, `cs`, `c0`, `w_hh`, `keep`.
#[derive(Clone, Copy, Debug)]
pub struct LstmSeqBwdIn<'a> {
    pub ghs: Option<&'a [f32]>,
    pub gc_last: Option<&'a [f32]>,
    pub act: &'a [f32],
    pub cs: &'a [f32],
    pub c0: &'a [f32],
    pub w_hh: &'a [f32],
    pub keep: Option<&'a [f32]>,
}

/// Backward of [`lstm_seq_fwd`] through time, given `ghs = ∂L/∂hs`
/// `[T·B, H]` and/or `gc_last = ∂L/∂c_T` `[B, H]` (absent = 0).
///
/// Writes (replace) `dgates` `[T·B, 4H]` = ∂L/∂(pre-activations) (which is
/// ∂L/∂gi, and ∂L/∂b_hh / ∂L/∂W_hh after [`col_sums_add`] / one GEMM with
/// `hprev`), `dh0`, `dc0` `[B, H]`. `carry` `[B, H]` and `partials`
/// `[`[`SEQ_PIECES_MAX`]`·B, H]` are scratch.
/// Per step: `dc = dc⁺ + dh·o·(1−tanh²c)`, `dpre_o = dh·tanh c·o(1−o)`,
/// `dpre_i = dc·g·i(1−i)`, `dpre_f = dc·c_{t−1}·f(1−f)`, `dpre_g = dc·i(1−g²)`;
/// `dc⁺ ← keep·dc·f`, `dh⁺ ← keep·dpre·W_hh`.
#[track_caller]
pub fn lstm_seq_bwd(grads: LstmSeqGrads<'_>, inp: LstmSeqBwdIn<'_>, d: SeqDims) {
    let LstmSeqGrads {
        dgates,
        dh0,
        dc0,
        carry,
        partials,
    } = grads;
    let LstmSeqBwdIn {
        ghs,
        gc_last,
        act,
        cs,
        c0,
        w_hh,
        keep,
    } = inp;
    let SeqDims {
        steps: t_len,
        batch: b,
        hidden: h,
    } = d;
    let (g, bh, rows) = (4 * h, b * h, t_len * b);
    check_seq(
        "lstm_seq backward",
        d,
        &[
            ("dgates", dgates.len(), rows * g),
            ("dh0", dh0.len(), bh),
            ("dc0", dc0.len(), bh),
            ("carry", carry.len(), bh),
            ("partials", partials.len(), SEQ_PIECES_MAX * bh),
            ("ghs", ghs.map_or(rows * h, <[f32]>::len), rows * h),
            ("gc_last", gc_last.map_or(bh, <[f32]>::len), bh),
            ("act", act.len(), rows * g),
            ("cs", cs.len(), rows * h),
            ("c0", c0.len(), bh),
            ("w_hh", w_hh.len(), g * h),
        ],
    );
    // dc0 holds the running ∂L/∂c carry, carry the GEMM's ∂L/∂hprev.
    match gc_last {
        Some(gc) => dc0.copy_from_slice(gc),
        None => dc0.fill(0.0),
    }
    carry.fill(0.0);
    if rows == 0 || h == 0 {
        dh0.fill(0.0);
        return;
    }
    backward_steps(
        d,
        w_hh,
        dgates,
        carry,
        Acc::Replace,
        partials,
        |t, dg, carry| {
            let c_last = if t == 0 {
                c0
            } else {
                &cs[(t - 1) * bh..t * bh]
            };
            let c_t = &cs[t * bh..(t + 1) * bh];
            let a_t = &act[t * b * g..(t + 1) * b * g];
            for_rows(b, g, dg, dc0, carry, |r, dgr, dcr, cr| {
                let k = f32x8::splat(keep_at(keep, t, b, r));
                let k_next = if t + 1 < t_len {
                    keep_at(keep, t + 1, b, r)
                } else {
                    0.0
                };
                let k_next = f32x8::splat(k_next);
                let a = &a_t[r * g..(r + 1) * g];
                let (c, cp) = (&c_t[r * h..(r + 1) * h], &c_last[r * h..(r + 1) * h]);
                let one = f32x8::ONE;
                for j in (0..h).step_by(L) {
                    let n = L.min(h - j);
                    let mut dh = k_next * ld(cr, j, n);
                    if let Some(gh) = ghs {
                        dh += ld(&gh[(t * b + r) * h..], j, n);
                    }
                    let (i, f) = (ld(a, j, n), ld(a, h + j, n));
                    let (gg, o) = (ld(a, 2 * h + j, n), ld(a, 3 * h + j, n));
                    let tc = tanh8(ld(c, j, n));
                    let dc = ld(dcr, j, n) + dh * o * (one - tc * tc);
                    st(dgr, 3 * h + j, n, dh * tc * o * (one - o));
                    st(dgr, j, n, dc * gg * i * (one - i));
                    st(dgr, h + j, n, dc * (k * ld(cp, j, n)) * f * (one - f));
                    st(dgr, 2 * h + j, n, dc * i * (one - gg * gg));
                    st(dcr, j, n, k * dc * f);
                }
            });
        },
    );
    for (r, (dst, src)) in dh0
        .chunks_exact_mut(h)
        .zip(carry.chunks_exact(h))
        .enumerate()
    {
        let k = keep_at(keep, 0, b, r);
        for (x, &y) in dst.iter_mut().zip(src) {
            *x = k * y;
        }
    }
}

/// What [`gru_seq_fwd`] writes: `hs` `[T·B, H]`, `act` `[T·B, 3H]`, `ghn`,
/// `hprev` `[T·B, H]`; `gh` `[2·B, 3H]` is scratch.
#[derive(Debug)]
pub struct GruSeqOut<'a> {
    pub hs: &'a mut [f32],
    pub act: &'a mut [f32],
    pub ghn: &'a mut [f32],
    pub hprev: &'a mut [f32],
    pub gh: &'a mut [f32],
}

/// What [`gru_seq_fwd`] reads: `gi` `[T·B, 3H]`, `w_hh` `[3H, H]`, `b_hh`
/// `[3H]`, `h0` `[B, H]`.
#[derive(Clone, Copy, Debug)]
pub struct GruSeqIn<'a> {
    pub gi: &'a [f32],
    pub w_hh: &'a [f32],
    pub b_hh: Option<&'a [f32]>,
    pub h0: &'a [f32],
}

/// GRU forward over a whole sequence (no resets).
///
/// Inputs: `gi` `[T·B, 3H]` (with b_ih), `w_hh` `[3H, H]`, `b_hh` `[3H]`,
/// `h0` `[B, H]`. Outputs: `hs` `[T·B, H]`, `act` `[T·B, 3H]` (r, z, n),
/// `ghn` `[T·B, H]` (the n block of h W_hhᵀ + b_hh, which r multiplies),
/// `hprev` `[T·B, H]` (h_{t−1}). `gh` `[2·B, 3H]` is scratch.
#[track_caller]
pub fn gru_seq_fwd(out: GruSeqOut<'_>, inp: GruSeqIn<'_>, d: SeqDims) {
    let GruSeqOut {
        hs,
        act,
        ghn,
        hprev,
        gh,
    } = out;
    let GruSeqIn { gi, w_hh, b_hh, h0 } = inp;
    let SeqDims {
        steps: t_len,
        batch: b,
        hidden: h,
    } = d;
    let (g, bh, rows) = (3 * h, b * h, t_len * b);
    check_seq(
        "gru_seq",
        d,
        &[
            ("hs", hs.len(), rows * h),
            ("act", act.len(), rows * g),
            ("ghn", ghn.len(), rows * h),
            ("hprev", hprev.len(), rows * h),
            ("gh", gh.len(), 2 * b * g),
            ("gi", gi.len(), rows * g),
            ("w_hh", w_hh.len(), g * h),
            ("b_hh", b_hh.map_or(g, <[f32]>::len), g),
            ("h0", h0.len(), bh),
        ],
    );
    if rows == 0 || h == 0 {
        return;
    }
    let zero_bias = vec![0.0f32; if b_hh.is_some() { 0 } else { g }];
    let bias = b_hh.unwrap_or(&zero_bias);
    let par = crate::par::faer_par(b * h * g);
    let rec = Recurrent::new(w_hh, g, h, b, t_len >= PACK_MIN_STEPS);
    // No resets: hprev_t is h_{t−1} itself.
    forward_steps(d, hs, hprev, h0, None, |t, hp_ro, h_t| {
        gh[..b * g].fill(0.0);
        let (gh, ght) = gh.split_at_mut(b * g);
        recurrent_gemm(gh, ght, hp_ro, &rec, b, par);
        let gh_ro: &[f32] = gh;
        let gi_t = &gi[t * b * g..(t + 1) * b * g];
        for_rows(
            b,
            g,
            &mut act[t * b * g..(t + 1) * b * g],
            &mut ghn[t * bh..(t + 1) * bh],
            h_t,
            |r, a, gn, ho| {
                let (x, y) = (&gi_t[r * g..(r + 1) * g], &gh_ro[r * g..(r + 1) * g]);
                let hr = &hp_ro[r * h..(r + 1) * h];
                for j in (0..h).step_by(L) {
                    let n = L.min(h - j);
                    let rg = sigmoid8(ld(x, j, n) + ld(y, j, n) + ld(bias, j, n));
                    let z = sigmoid8(ld(x, h + j, n) + ld(y, h + j, n) + ld(bias, h + j, n));
                    let hn = ld(y, 2 * h + j, n) + ld(bias, 2 * h + j, n);
                    let nn = tanh8(ld(x, 2 * h + j, n) + rg * hn);
                    st(a, j, n, rg);
                    st(a, h + j, n, z);
                    st(a, 2 * h + j, n, nn);
                    st(gn, j, n, hn);
                    st(ho, j, n, nn + z * (ld(hr, j, n) - nn));
                }
            },
        );
    });
}

/// What [`gru_seq_bwd`] writes: `dgi`, `dgh` `[T·B, 3H]`, `dh0` `[B, H]`;
/// `partials` is scratch.
#[derive(Debug)]
pub struct GruSeqGrads<'a> {
    pub dgi: &'a mut [f32],
    pub dgh: &'a mut [f32],
    pub dh0: &'a mut [f32],
    pub partials: &'a mut [f32],
}

/// What [`gru_seq_bwd`] reads: the seed `ghs` `[T·B, H]` and from the
/// forward `act`, `ghn`, `hprev`, `w_hh`.
#[derive(Clone, Copy, Debug)]
pub struct GruSeqBwdIn<'a> {
    pub ghs: &'a [f32],
    pub act: &'a [f32],
    pub ghn: &'a [f32],
    pub hprev: &'a [f32],
    pub w_hh: &'a [f32],
}

/// Backward of [`gru_seq_fwd`] through time, given `ghs = ∂L/∂hs` `[T·B, H]`.
///
/// Writes (replace) `dgi` `[T·B, 3H]` (= ∂L/∂gi), `dgh` `[T·B, 3H]`
/// (∂L/∂(h W_hhᵀ + b_hh): one GEMM with `hprev` gives ∂W_hh, a column sum
/// ∂b_hh) and `dh0` `[B, H]`; `partials` `[`[`SEQ_PIECES_MAX`]`·B, H]` is
/// scratch. Per step, with `dh = ghs_t + dh⁺`:
/// `dn = dh(1−z)(1−n²)`, `dz = dh(h_{t−1}−n)z(1−z)`, `dr = dn·ghn·r(1−r)`;
/// `dgi = (dr, dz, dn)`, `dgh = (dr, dz, dn·r)`, `dh⁺ = dh·z + dgh·W_hh`.
#[track_caller]
pub fn gru_seq_bwd(grads: GruSeqGrads<'_>, inp: GruSeqBwdIn<'_>, d: SeqDims) {
    let GruSeqGrads {
        dgi,
        dgh,
        dh0,
        partials,
    } = grads;
    let GruSeqBwdIn {
        ghs,
        act,
        ghn,
        hprev,
        w_hh,
    } = inp;
    let SeqDims {
        steps: t_len,
        batch: b,
        hidden: h,
    } = d;
    let (g, bh, rows) = (3 * h, b * h, t_len * b);
    check_seq(
        "gru_seq backward",
        d,
        &[
            ("dgi", dgi.len(), rows * g),
            ("dgh", dgh.len(), rows * g),
            ("dh0", dh0.len(), bh),
            ("partials", partials.len(), SEQ_PIECES_MAX * bh),
            ("ghs", ghs.len(), rows * h),
            ("act", act.len(), rows * g),
            ("ghn", ghn.len(), rows * h),
            ("hprev", hprev.len(), rows * h),
            ("w_hh", w_hh.len(), g * h),
        ],
    );
    dh0.fill(0.0);
    if rows == 0 || h == 0 {
        return;
    }
    // dh0 is the carry: ∂L/∂h_t from the steps after t.
    backward_steps(d, w_hh, dgh, dh0, Acc::Add, partials, |t, dgh_t, carry| {
        let a_t = &act[t * b * g..(t + 1) * b * g];
        let (gn_t, hp_t) = (&ghn[t * bh..(t + 1) * bh], &hprev[t * bh..(t + 1) * bh]);
        let gs = &ghs[t * bh..(t + 1) * bh];
        let dgi_t = &mut dgi[t * b * g..(t + 1) * b * g];
        for_rows(b, g, dgi_t, dgh_t, carry, |r, di, dhh, carry| {
            let a = &a_t[r * g..(r + 1) * g];
            let (gn, hp) = (&gn_t[r * h..(r + 1) * h], &hp_t[r * h..(r + 1) * h]);
            let gsr = &gs[r * h..(r + 1) * h];
            let one = f32x8::ONE;
            for j in (0..h).step_by(L) {
                let n = L.min(h - j);
                let dh = ld(gsr, j, n) + ld(carry, j, n);
                let (rg, z, nn) = (ld(a, j, n), ld(a, h + j, n), ld(a, 2 * h + j, n));
                let dn = dh * (one - z) * (one - nn * nn);
                let dz = dh * (ld(hp, j, n) - nn) * z * (one - z);
                let dr = dn * ld(gn, j, n) * rg * (one - rg);
                st(di, j, n, dr);
                st(di, h + j, n, dz);
                st(di, 2 * h + j, n, dn);
                st(dhh, j, n, dr);
                st(dhh, h + j, n, dz);
                st(dhh, 2 * h + j, n, dn * rg);
                st(carry, j, n, dh * z);
            }
        });
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sig(x: f64) -> f64 {
        1.0 / (1.0 + (-x).exp())
    }

    #[test]
    fn lstm_matches_formula_and_split_pre_matches_summed() {
        let (b, h) = (2, 3);
        let gi: Vec<f32> = (0..b * 4 * h).map(|k| (k as f32 * 0.37).sin()).collect();
        let gh: Vec<f32> = (0..b * 4 * h).map(|k| (k as f32 * 0.11).cos()).collect();
        let c: Vec<f32> = (0..b * h).map(|k| k as f32 * 0.2 - 0.5).collect();
        let (mut c1, mut h1) = (vec![0.0; b * h], vec![0.0; b * h]);
        let split = Pre {
            gi: &gi,
            gh: Some(&gh),
        };
        lstm_fwd(&mut c1, &mut h1, split, &c, b, h);
        let sum: Vec<f32> = gi.iter().zip(&gh).map(|(a, b)| a + b).collect();
        let (mut c2, mut h2) = (vec![0.0; b * h], vec![0.0; b * h]);
        let summed = Pre { gi: &sum, gh: None };
        lstm_fwd(&mut c2, &mut h2, summed, &c, b, h);
        assert_eq!((&c1, &h1), (&c2, &h2));
        for r in 0..b {
            for j in 0..h {
                let p = |blk: usize| sum[r * 4 * h + blk * h + j] as f64;
                let cn = sig(p(1)) * c[r * h + j] as f64 + sig(p(0)) * p(2).tanh();
                let hn = sig(p(3)) * cn.tanh();
                assert!((c1[r * h + j] as f64 - cn).abs() < 1e-6);
                assert!((h1[r * h + j] as f64 - hn).abs() < 1e-6);
            }
        }
    }

    #[test]
    fn gru_reset_gate_applies_after_recurrent_matmul() {
        // One unit: gi = (0, 0, 0.5), gh = (0, 0, 2): r = z = 0.5, n = tanh(0.5 + 0.5·2).
        let mut out = [0.0];
        gru_fwd(&mut out, &[0.0, 0.0, 0.5], &[0.0, 0.0, 2.0], &[0.4], 1, 1);
        let n = 1.5f32.tanh();
        assert!((out[0] - (0.5 * n + 0.5 * 0.4)).abs() < 1e-6);
    }

    /// The recurrent GEMMs cut into per-thread pieces (forced to 2 threads)
    /// against the naive product, both accumulate modes.
    #[test]
    fn split_recurrent_gemms_match_naive() {
        use crate::matmul::{matmul_naive, Acc};
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .expect("pool");
        pool.install(|| {
            let (b, h, g) = (8, 128, 512);
            let v =
                |n: usize, s: f32| -> Vec<f32> { (0..n).map(|k| (k as f32 * s).sin()).collect() };
            let (hp, w, dpre, base) = (
                v(b * h, 0.37),
                v(g * h, 0.11),
                v(b * g, 0.23),
                v(b * g, 0.7),
            );
            let par = crate::par::faer_par(b * h * g);
            assert_eq!(pieces(par, g), 2, "the test must exercise the split");
            let close = |got: &[f32], want: &[f32]| {
                for (x, y) in got.iter().zip(want) {
                    assert!((x - y).abs() <= 1e-4 * y.abs().max(1.0), "{x} vs {y}");
                }
            };
            let prod = matmul_naive(&hp, false, &w, true, b, h, g);
            let want: Vec<f32> = base.iter().zip(&prod).map(|(a, p)| a + p).collect();
            // faer pieces, then our kernel on a packed W_hh (when the CPU has it).
            let mut rec = Recurrent::new(&w, g, h, b, false);
            for packed in [false, true] {
                if packed {
                    if !crate::sgemm::available() {
                        break;
                    }
                    rec.packed = Some(crate::sgemm::PackedA::from_row_major(&w, g, h));
                }
                let mut dst = base.clone();
                let mut scratch = vec![0.0; b * g];
                recurrent_gemm(&mut dst, &mut scratch, &hp, &rec, b, par);
                close(&dst, &want);
            }
            // faer pieces, then our kernel on a packed W_hhᵀ.
            let prod = matmul_naive(&dpre, false, &w, false, b, g, h);
            let mut rec = Recurrent::new_transposed(&w, g, h, b, false);
            for packed in [false, true] {
                if packed {
                    if !crate::sgemm::available() {
                        break;
                    }
                    rec.packed = Some(crate::sgemm::PackedA::from_col_major(&w, h, g));
                }
                let mut partials = vec![0.0; SEQ_PIECES_MAX * b * h];
                let mut dh = vec![f32::NAN; b * h];
                state_grad_gemm(&mut dh, Acc::Replace, &mut partials, &dpre, &rec, b, par);
                close(&dh, &prod);
                state_grad_gemm(&mut dh, Acc::Add, &mut partials, &dpre, &rec, b, par);
                let twice: Vec<f32> = prod.iter().map(|p| 2.0 * p).collect();
                close(&dh, &twice);
            }
        });
    }

    /// The 8×8-block transpose and its scalar tails, both modes, against
    /// the index swap, at shapes with and without tails.
    #[test]
    fn transpose_into_matches_index_swap() {
        for (rows, cols) in [(8, 8), (64, 4096), (37, 2000), (13, 21), (5, 3), (16, 9)] {
            let src: Vec<f32> = (0..rows * cols).map(|k| (k as f32 * 0.37).sin()).collect();
            let base: Vec<f32> = (0..rows * cols).map(|k| (k as f32 * 0.11).cos()).collect();
            for add in [false, true] {
                let mut dst = base.clone();
                transpose_into(&mut dst, add, &src, rows, cols);
                for r in 0..rows {
                    for j in 0..cols {
                        let v = src[j * rows + r];
                        let want = if add { base[r * cols + j] + v } else { v };
                        assert_eq!(
                            dst[r * cols + j],
                            want,
                            "[{rows}, {cols}] add {add} at ({r}, {j})"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn add_cols_hits_only_its_block() {
        let mut d = vec![0.0; 2 * 4];
        add_cols(&mut d, 4, 1, &[1.0, 2.0, 3.0, 4.0], 2);
        assert_eq!(d, [0.0, 1.0, 2.0, 0.0, 0.0, 3.0, 4.0, 0.0]);
    }
}
