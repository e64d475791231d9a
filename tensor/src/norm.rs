//! Batch normalisation (1-d and 2-d, train and eval) and FiLM kernels,
//! forward and backward, in as few passes over memory as possible.
//!
//! Every kernel sees its input as `[n, c, s]`: `s = h·w` for 2-d batch norm
//! and FiLM, `s = 1` for 1-d batch norm (`[n, c]`). Batch norm statistics are
//! per channel over `n·s` values.
//!
//! Passes: forward = [`bn_stats`] (one read) + [`bn_apply`] (read, write);
//! backward = [`bn_grad_sums`] (read dy and x) + [`bn_input_grad`] (read,
//! write dx). The affine form `y = x·scale + shift` and
//! `dx = A·dy + B·(x − μ) + D` fold every per-channel constant out of the
//! element loop. Optional ReLU fusion: `relu(y)` forward; in backward the mask
//! `y > 0` is recomputed from x and the forward's own `scale`, `shift` (a
//! [`ReluMask`]: the same `mul_add`, so the same bits) instead of reading the
//! output, one stream fewer in each backward pass.
//!
//! Accuracy: per-channel sums are accumulated in f64 over short f32x8 runs of
//! at most [`RUN`] elements, and the variance is taken around a shift (the
//! channel's first value), so E[x²] − E[x]² does not cancel. Parallel loops
//! split over images: reductions walk fixed batch chunks in memory order
//! with one accumulator per channel and add the chunk partials in index
//! order (so the result never depends on the thread count); elementwise
//! passes split over images freely.
//!
//! To add a kernel: same `[n, c, s]` view, destination first, a unit test
//! against a plain loop at the bottom.

use crate::matmul::Acc;
use crate::par::ELEMENTWISE_MIN;
use rayon::prelude::*;
use wide::{f32x8, CmpGt};

/// The fused ReLU of a [`bn_apply`] with `relu`, for the backward: the
/// output was positive where `x·scale[c] + shift[c] > 0`, computed with the
/// same `mul_add` as the forward (so exactly the same mask). Pass the
/// forward's `scale` and `shift`.
#[derive(Clone, Copy, Debug)]
pub struct ReluMask<'a> {
    pub scale: &'a [f32],
    pub shift: &'a [f32],
}

impl ReluMask<'_> {
    fn check(&self, op: &str, c: usize) {
        check_len(&format!("{op}: mask scale"), self.scale.len(), c);
        check_len(&format!("{op}: mask shift"), self.shift.len(), c);
    }

    /// Channel `ch`'s `(scale, shift)`.
    fn at(&self, ch: usize) -> (f32, f32) {
        (self.scale[ch], self.shift[ch])
    }
}

/// Whether the fused ReLU passed value `x` of a channel with `mask`
/// `(scale, shift)` (always, without a mask).
fn passes(x: f32, mask: Option<(f32, f32)>) -> bool {
    mask.is_none_or(|(a, b)| x.mul_add(a, b) > 0.0)
}

/// Longest run summed in f32 before it is folded into an f64 accumulator.
const RUN: usize = 512;

#[track_caller]
fn check_len(what: &str, len: usize, want: usize) {
    assert_eq!(len, want, "{what}: {len} elements, {want} expected");
}

/// Running `Σ a` and `Σ a·b` over many runs (e.g. one 7×7 plane per image):
/// f32x8 lanes and a scalar tail in f32, folded into f64 once at least
/// [`RUN`] values are pending. The fold points depend only on the run
/// lengths, so the result is deterministic.
struct PairSums {
    l1: f32x8,
    l2: f32x8,
    t1: f32,
    t2: f32,
    pending: usize,
    s1: f64,
    s2: f64,
}

impl PairSums {
    fn new() -> Self {
        Self {
            l1: f32x8::ZERO,
            l2: f32x8::ZERO,
            t1: 0.0,
            t2: 0.0,
            pending: 0,
            s1: 0.0,
            s2: 0.0,
        }
    }

    fn fold(&mut self) {
        let lanes = |v: f32x8| v.to_array().iter().map(|&x| x as f64).sum::<f64>();
        self.s1 += lanes(self.l1) + self.t1 as f64;
        self.s2 += lanes(self.l2) + self.t2 as f64;
        (self.l1, self.l2, self.t1, self.t2, self.pending) =
            (f32x8::ZERO, f32x8::ZERO, 0.0, 0.0, 0);
    }

    /// Count `n` values just added; fold when enough are pending.
    fn added(&mut self, n: usize) {
        self.pending += n;
        if self.pending >= RUN {
            self.fold();
        }
    }

    fn finish(mut self) -> (f64, f64) {
        self.fold();
        (self.s1, self.s2)
    }

    /// Add Σ (x − k) and Σ (x − k)² of a run.
    fn shifted(&mut self, x: &[f32], k: f32) {
        let kv = f32x8::splat(k);
        for run in x.chunks(RUN) {
            let mut it = run.chunks_exact(8);
            for c in &mut it {
                let d = f32x8::from(<[f32; 8]>::try_from(c).expect("8 lanes")) - kv;
                self.l1 += d;
                self.l2 = d.mul_add(d, self.l2);
            }
            for &v in it.remainder() {
                let d = v - k;
                self.t1 += d;
                self.t2 += d * d;
            }
            self.added(run.len());
        }
    }

    /// Add Σ dy' and Σ dy'·(x − m) of a run, dy' = dy masked by the fused
    /// ReLU (`x·a + b > 0`) when `mask` = `(a, b)` is given.
    fn grad(&mut self, dy: &[f32], x: &[f32], mask: Option<(f32, f32)>, m: f32) {
        let mv = f32x8::splat(m);
        let lanes = |s: &[f32]| f32x8::from(<[f32; 8]>::try_from(s).expect("8 lanes"));
        let ab = mask.map(|(a, b)| (f32x8::splat(a), f32x8::splat(b)));
        for (dyr, xr) in dy.chunks(RUN).zip(x.chunks(RUN)) {
            let body = dyr.len() / 8 * 8;
            for i in (0..body).step_by(8) {
                let mut g = lanes(&dyr[i..i + 8]);
                let xv = lanes(&xr[i..i + 8]);
                if let Some((a, b)) = ab {
                    g = xv.mul_add(a, b).cmp_gt(f32x8::ZERO) & g;
                }
                self.l1 += g;
                self.l2 = g.mul_add(xv - mv, self.l2);
            }
            for i in body..dyr.len() {
                let g = if passes(xr[i], mask) { dyr[i] } else { 0.0 };
                self.t1 += g;
                self.t2 += g * (xr[i] - m);
            }
            self.added(dyr.len());
        }
    }
}

/// Batch chunks of the per-channel reductions: at most this many, fixed by
/// the batch size alone (so the sums never depend on the thread count).
const SUM_CHUNKS: usize = 8;

/// Per-channel `(Σ a, Σ a·b)` over `[n, c, s]`: `add(acc, i, ch)` adds image
/// `i`, channel `ch` into `acc`. Images are walked in order (sequential
/// memory) in fixed batch chunks, run in parallel when `par`; the chunk
/// partials are added in chunk order.
fn channel_sums<F>(n: usize, c: usize, par: bool, add: F) -> Vec<(f64, f64)>
where
    F: Fn(&mut PairSums, usize, usize) + Sync,
{
    let len = n.div_ceil(SUM_CHUNKS).max(1);
    let chunk = |k: usize| {
        let mut acc: Vec<PairSums> = (0..c).map(|_| PairSums::new()).collect();
        for i in k * len..((k + 1) * len).min(n) {
            for (ch, a) in acc.iter_mut().enumerate() {
                add(a, i, ch);
            }
        }
        acc.into_iter().map(PairSums::finish).collect::<Vec<_>>()
    };
    let chunks = n.div_ceil(len);
    let parts: Vec<Vec<(f64, f64)>> = if par {
        (0..chunks).into_par_iter().map(chunk).collect()
    } else {
        (0..chunks).map(chunk).collect()
    };
    let mut total = vec![(0f64, 0f64); c];
    for p in &parts {
        for (t, q) in total.iter_mut().zip(p) {
            t.0 += q.0;
            t.1 += q.1;
        }
    }
    total
}

/// Per-channel batch mean and *biased* variance (divide by `n·s`) of
/// x `[n, c, s]`.
///
/// # Panics
/// If the lengths disagree or `n·s == 0`.
#[track_caller]
pub fn bn_stats(mean: &mut [f32], var: &mut [f32], x: &[f32], n: usize, c: usize, s: usize) {
    check_len("bn_stats: x", x.len(), n * c * s);
    check_len("bn_stats: mean", mean.len(), c);
    check_len("bn_stats: var", var.len(), c);
    assert!(
        n * s > 0,
        "bn_stats: no values per channel (n = {n}, s = {s})"
    );
    let cnt = (n * s) as f64;
    let finish = |s1: f64, s2: f64, k: f32| {
        let m1 = s1 / cnt;
        ((k as f64 + m1) as f32, (s2 / cnt - m1 * m1).max(0.0) as f32)
    };
    if s == 1 {
        // 1-d: rows of c values; accumulate every channel per row.
        let k: Vec<f32> = x[..c].to_vec();
        let mut acc = vec![(0f64, 0f64); c];
        for row in x.chunks_exact(c) {
            for ((a1, a2), (&v, &kc)) in acc.iter_mut().zip(row.iter().zip(&k)) {
                let d = (v - kc) as f64;
                *a1 += d;
                *a2 += d * d;
            }
        }
        for (ch, &(s1, s2)) in acc.iter().enumerate() {
            (mean[ch], var[ch]) = finish(s1, s2, k[ch]);
        }
        return;
    }
    let k: Vec<f32> = (0..c).map(|ch| x[ch * s]).collect();
    let sums = channel_sums(n, c, x.len() >= ELEMENTWISE_MIN, |acc, i, ch| {
        acc.shifted(&x[(i * c + ch) * s..(i * c + ch + 1) * s], k[ch]);
    });
    for (ch, &(s1, s2)) in sums.iter().enumerate() {
        (mean[ch], var[ch]) = finish(s1, s2, k[ch]);
    }
}

/// `out = x·scale[c] + shift[c]`, then ReLU if `relu` (x, out `[n, c, s]`).
///
/// # Panics
/// If the lengths disagree.
#[allow(clippy::too_many_arguments)]
#[track_caller]
pub fn bn_apply(
    out: &mut [f32],
    x: &[f32],
    scale: &[f32],
    shift: &[f32],
    n: usize,
    c: usize,
    s: usize,
    relu: bool,
) {
    check_len("bn_apply: x", x.len(), n * c * s);
    check_len("bn_apply: out", out.len(), n * c * s);
    check_len("bn_apply: scale", scale.len(), c);
    check_len("bn_apply: shift", shift.len(), c);
    let image = |(o, xi): (&mut [f32], &[f32])| {
        if s == 1 {
            for ((o, &v), (&a, &b)) in o.iter_mut().zip(xi).zip(scale.iter().zip(shift)) {
                let y = v.mul_add(a, b);
                *o = if relu { y.max(0.0) } else { y };
            }
            return;
        }
        for (ch, (o, xc)) in o.chunks_exact_mut(s).zip(xi.chunks_exact(s)).enumerate() {
            affine_run(o, xc, scale[ch], shift[ch], relu);
        }
    };
    if x.len() >= ELEMENTWISE_MIN && n > 1 {
        out.par_chunks_mut(c * s)
            .zip(x.par_chunks(c * s))
            .for_each(image);
    } else {
        out.chunks_mut(c * s).zip(x.chunks(c * s)).for_each(image);
    }
}

/// `out = relu(x·scale[ch] + shift[ch])` over whole images `[k, c, s]`, on
/// the calling thread: [`bn_apply`]'s arithmetic (the same bits), for
/// kernels that apply a batch norm + ReLU to data they are about to read
/// (`conv::InputAffine`).
///
/// # Panics
/// If the lengths disagree.
#[track_caller]
pub fn affine_relu_images(
    out: &mut [f32],
    x: &[f32],
    scale: &[f32],
    shift: &[f32],
    c: usize,
    s: usize,
) {
    check_len("affine_relu_images: out", out.len(), x.len());
    check_len("affine_relu_images: scale", scale.len(), c);
    check_len("affine_relu_images: shift", shift.len(), c);
    assert!(
        c * s > 0 && x.len().is_multiple_of(c * s),
        "affine_relu_images: {} values are not whole images of [{c}, {s}]",
        x.len()
    );
    for (i, (o, xc)) in out.chunks_exact_mut(s).zip(x.chunks_exact(s)).enumerate() {
        affine_run(o, xc, scale[i % c], shift[i % c], true);
    }
}

/// `o = x·a + b` (ReLU'd if `relu`) over a contiguous run.
fn affine_run(o: &mut [f32], x: &[f32], a: f32, b: f32, relu: bool) {
    let (av, bv) = (f32x8::splat(a), f32x8::splat(b));
    let mut oc = o.chunks_exact_mut(8);
    let mut xc = x.chunks_exact(8);
    for (od, xd) in (&mut oc).zip(&mut xc) {
        let v = f32x8::from(<[f32; 8]>::try_from(xd).expect("8 lanes"));
        let mut y = v.mul_add(av, bv);
        if relu {
            y = y.max(f32x8::ZERO);
        }
        od.copy_from_slice(&y.to_array());
    }
    for (od, &xd) in oc.into_remainder().iter_mut().zip(xc.remainder()) {
        let y = xd.mul_add(a, b);
        *od = if relu { y.max(0.0) } else { y };
    }
}

/// A batch-norm tensor as `[n, c, s]`: n samples of c channels of s values
/// each (s = 1 for `[N, C]`, H·W for `[N, C, H, W]`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Ncs {
    pub n: usize,
    pub c: usize,
    pub s: usize,
}

/// Per-channel `Σ dy'` and `Σ dy'·(x − center[c])` over `[n, c, s]`, where
/// `dy' = dy · [y > 0]` for the fused ReLU's output `y` when `mask` is given.
///
/// # Panics
/// If the lengths disagree.
#[track_caller]
pub fn bn_grad_sums(
    sum_dy: &mut [f32],
    sum_dy_xc: &mut [f32],
    dy: &[f32],
    x: &[f32],
    mask: Option<ReluMask<'_>>,
    center: &[f32],
    dims: Ncs,
) {
    let Ncs { n, c, s } = dims;
    let len = n * c * s;
    check_len("bn_grad_sums: dy", dy.len(), len);
    check_len("bn_grad_sums: x", x.len(), len);
    if let Some(m) = mask {
        m.check("bn_grad_sums", c);
    }
    check_len("bn_grad_sums: sum_dy", sum_dy.len(), c);
    check_len("bn_grad_sums: sum_dy_xc", sum_dy_xc.len(), c);
    check_len("bn_grad_sums: center", center.len(), c);
    if s == 1 {
        let mut acc = vec![(0f64, 0f64); c];
        for (g, xr) in dy.chunks_exact(c).zip(x.chunks_exact(c)) {
            for (ch, (a1, a2)) in acc.iter_mut().enumerate() {
                if !passes(xr[ch], mask.map(|m| m.at(ch))) {
                    continue;
                }
                *a1 += g[ch] as f64;
                *a2 += g[ch] as f64 * (xr[ch] - center[ch]) as f64;
            }
        }
        for (ch, &(a1, a2)) in acc.iter().enumerate() {
            (sum_dy[ch], sum_dy_xc[ch]) = (a1 as f32, a2 as f32);
        }
        return;
    }
    let sums = channel_sums(n, c, len >= ELEMENTWISE_MIN, |acc, i, ch| {
        let r = (i * c + ch) * s..(i * c + ch + 1) * s;
        acc.grad(&dy[r.clone()], &x[r], mask.map(|m| m.at(ch)), center[ch]);
    });
    for (ch, &(s1, s2)) in sums.iter().enumerate() {
        (sum_dy[ch], sum_dy_xc[ch]) = (s1 as f32, s2 as f32);
    }
}

/// Per-channel coefficients of the input gradient `dx = a·dy' + b·(x − center) + d`.
#[derive(Clone, Copy, Debug)]
pub struct BnGradCoef<'a> {
    pub a: &'a [f32],
    pub b: &'a [f32],
    pub d: &'a [f32],
    pub center: &'a [f32],
}

/// `dx (+)= a[c]·dy' + b[c]·(x − center[c]) + d[c]` over `[n, c, s]`, with
/// `dy'` masked by the fused ReLU when `mask` is given; `acc` says whether
/// `dx` is overwritten (its old contents unread) or added to.
///
/// # Panics
/// If the lengths disagree.
#[track_caller]
pub fn bn_input_grad(
    dx: &mut [f32],
    dy: &[f32],
    x: &[f32],
    mask: Option<ReluMask<'_>>,
    k: BnGradCoef<'_>,
    acc: Acc,
    dims: Ncs,
) {
    let Ncs { n, c, s } = dims;
    let len = n * c * s;
    let add = acc == Acc::Add;
    check_len("bn_input_grad: dx", dx.len(), len);
    check_len("bn_input_grad: dy", dy.len(), len);
    check_len("bn_input_grad: x", x.len(), len);
    if let Some(m) = mask {
        m.check("bn_input_grad", c);
    }
    for v in [k.a, k.b, k.d, k.center] {
        check_len("bn_input_grad: coefficients", v.len(), c);
    }
    let img = c * s;
    let image = |(i, dxi): (usize, &mut [f32])| {
        let r = i * img..(i + 1) * img;
        let (dyi, xi) = (&dy[r.clone()], &x[r]);
        if s == 1 {
            for ch in 0..c {
                let g = if passes(xi[ch], mask.map(|m| m.at(ch))) {
                    dyi[ch]
                } else {
                    0.0
                };
                let v = k.a[ch] * g + k.b[ch] * (xi[ch] - k.center[ch]) + k.d[ch];
                dxi[ch] = if add { dxi[ch] + v } else { v };
            }
            return;
        }
        for ch in 0..c {
            let r = ch * s..(ch + 1) * s;
            let m = mask.map(|m| m.at(ch));
            let coef = [k.a[ch], k.b[ch], k.d[ch], k.center[ch]];
            input_grad_run(&mut dxi[r.clone()], &dyi[r.clone()], &xi[r], m, coef, add);
        }
    };
    if len >= ELEMENTWISE_MIN && n > 1 {
        dx.par_chunks_mut(img).enumerate().for_each(image);
    } else {
        dx.chunks_mut(img).enumerate().for_each(image);
    }
}

fn input_grad_run(
    dx: &mut [f32],
    dy: &[f32],
    x: &[f32],
    mask: Option<(f32, f32)>,
    k: [f32; 4],
    add: bool,
) {
    let [a, b, d, m] = k;
    let relu = mask.map(|(p, q)| (f32x8::splat(p), f32x8::splat(q)));
    let (av, bv, dv, mv) = (
        f32x8::splat(a),
        f32x8::splat(b),
        f32x8::splat(d),
        f32x8::splat(m),
    );
    let lanes = |s: &[f32]| f32x8::from(<[f32; 8]>::try_from(s).expect("8 lanes"));
    let body = dx.len() / 8 * 8;
    for i in (0..body).step_by(8) {
        let mut g = lanes(&dy[i..i + 8]);
        let xv = lanes(&x[i..i + 8]);
        if let Some((p, q)) = relu {
            g = xv.mul_add(p, q).cmp_gt(f32x8::ZERO) & g;
        }
        let mut v = g.mul_add(av, bv.mul_add(xv - mv, dv));
        if add {
            v += lanes(&dx[i..i + 8]);
        }
        dx[i..i + 8].copy_from_slice(&v.to_array());
    }
    for i in body..dx.len() {
        let g = if passes(x[i], mask) { dy[i] } else { 0.0 };
        let v = g.mul_add(a, b.mul_add(x[i] - m, d));
        dx[i] = if add { dx[i] + v } else { v };
    }
}

/// FiLM forward: `out[n, c, :] = gamma[n, c]·x[n, c, :] + beta[n, c]`.
///
/// # Panics
/// If the lengths disagree.
#[track_caller]
pub fn film_forward(out: &mut [f32], x: &[f32], gamma: &[f32], beta: &[f32], nc: usize, s: usize) {
    check_len("film: x", x.len(), nc * s);
    check_len("film: out", out.len(), nc * s);
    check_len("film: gamma", gamma.len(), nc);
    check_len("film: beta", beta.len(), nc);
    if s == 0 {
        return;
    }
    let block =
        |(i, (o, xb)): (usize, (&mut [f32], &[f32]))| affine_run(o, xb, gamma[i], beta[i], false);
    if x.len() >= ELEMENTWISE_MIN {
        out.par_chunks_mut(s)
            .zip(x.par_chunks(s))
            .enumerate()
            .for_each(block);
    } else {
        out.chunks_mut(s)
            .zip(x.chunks(s))
            .enumerate()
            .for_each(block);
    }
}

/// What [`film_backward`] adds to: `dx` `[nc, s]`, `dgamma`, `dbeta`
/// `[nc]`, each optional.
#[derive(Debug, Default)]
pub struct FilmGrads<'a> {
    pub dx: Option<&'a mut [f32]>,
    pub dgamma: Option<&'a mut [f32]>,
    pub dbeta: Option<&'a mut [f32]>,
}

/// FiLM backward, accumulated: `dx += gamma·dy`, `dgamma[n, c] += Σ dy·x`,
/// `dbeta[n, c] += Σ dy` (each optional), in one pass over dy and x.
///
/// # Panics
/// If the lengths disagree.
#[track_caller]
pub fn film_backward(
    grads: FilmGrads<'_>,
    dy: &[f32],
    x: &[f32],
    gamma: &[f32],
    nc: usize,
    s: usize,
) {
    let FilmGrads { dx, dgamma, dbeta } = grads;
    check_len("film backward: dy", dy.len(), nc * s);
    check_len("film backward: x", x.len(), nc * s);
    check_len("film backward: gamma", gamma.len(), nc);
    if let Some(d) = &dx {
        check_len("film backward: dx", d.len(), nc * s);
    }
    for d in [&dgamma, &dbeta].into_iter().flatten() {
        check_len("film backward: dgamma/dbeta", d.len(), nc);
    }
    if s == 0 {
        return;
    }
    if let Some(dx) = dx {
        let block = |(i, (d, g)): (usize, (&mut [f32], &[f32]))| {
            for (a, b) in d.iter_mut().zip(g) {
                *a = b.mul_add(gamma[i], *a);
            }
        };
        if dy.len() >= ELEMENTWISE_MIN {
            dx.par_chunks_mut(s)
                .zip(dy.par_chunks(s))
                .enumerate()
                .for_each(block);
        } else {
            dx.chunks_mut(s)
                .zip(dy.chunks(s))
                .enumerate()
                .for_each(block);
        }
    }
    // Per-block sums; each (n, c) block is summed by one task, so the result
    // does not depend on the split.
    let sums = |i: usize| {
        let mut acc = PairSums::new();
        acc.grad(&dy[i * s..(i + 1) * s], &x[i * s..(i + 1) * s], None, 0.0);
        let (sdy, sdyx) = acc.finish();
        (sdy as f32, sdyx as f32)
    };
    let par = dy.len() >= ELEMENTWISE_MIN;
    match (dgamma, dbeta) {
        (Some(dg), Some(db)) => {
            let run = |(i, (g, b)): (usize, (&mut f32, &mut f32))| {
                let (sdy, sdyx) = sums(i);
                (*g, *b) = (*g + sdyx, *b + sdy);
            };
            if par {
                dg.par_iter_mut()
                    .zip(db.par_iter_mut())
                    .enumerate()
                    .for_each(run);
            } else {
                dg.iter_mut().zip(db.iter_mut()).enumerate().for_each(run);
            }
        }
        (dg, db) => {
            // One of the two: the same sums, one output.
            let (out, want_gamma) = match (dg, db) {
                (Some(d), _) => (d, true),
                (_, Some(d)) => (d, false),
                _ => return,
            };
            let run = |(i, o): (usize, &mut f32)| {
                let (sdy, sdyx) = sums(i);
                *o += if want_gamma { sdyx } else { sdy };
            };
            if par {
                out.par_iter_mut().enumerate().for_each(run);
            } else {
                out.iter_mut().enumerate().for_each(run);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn rnd(len: usize, seed: u64, lo: f32, hi: f32) -> Vec<f32> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..len).map(|_| rng.random_range(lo..hi)).collect()
    }

    fn naive_stats(x: &[f32], n: usize, c: usize, s: usize) -> (Vec<f64>, Vec<f64>) {
        let mut mean = vec![0f64; c];
        let mut var = vec![0f64; c];
        for ch in 0..c {
            let vals: Vec<f64> = (0..n)
                .flat_map(|i| (0..s).map(move |j| (i, j)))
                .map(|(i, j)| x[(i * c + ch) * s + j] as f64)
                .collect();
            let m = vals.iter().sum::<f64>() / vals.len() as f64;
            mean[ch] = m;
            var[ch] = vals.iter().map(|v| (v - m) * (v - m)).sum::<f64>() / vals.len() as f64;
        }
        (mean, var)
    }

    #[test]
    fn stats_match_two_pass_f64_even_with_a_large_offset() {
        for (n, c, s) in [(5, 3, 1), (3, 4, 37), (2, 3, 1100), (40, 5, 1)] {
            // Offset 1000 with spread 1: a naive E[x²] − E[x]² in f32 loses everything.
            let x = rnd(n * c * s, 1, 999.0, 1001.0);
            let (mut m, mut v) = (vec![0.0; c], vec![0.0; c]);
            bn_stats(&mut m, &mut v, &x, n, c, s);
            let (wm, wv) = naive_stats(&x, n, c, s);
            for ch in 0..c {
                assert!(
                    (m[ch] as f64 - wm[ch]).abs() < 1e-4,
                    "mean {} vs {}",
                    m[ch],
                    wm[ch]
                );
                assert!(
                    (v[ch] as f64 - wv[ch]).abs() < 1e-4 * wv[ch],
                    "var {} vs {}",
                    v[ch],
                    wv[ch]
                );
            }
        }
    }

    #[test]
    fn apply_and_input_grad_match_plain_loops() {
        for (n, c, s) in [(3, 2, 1), (2, 3, 19)] {
            let len = n * c * s;
            let x = rnd(len, 2, -1.0, 1.0);
            let dy = rnd(len, 3, -1.0, 1.0);
            let [a, b, d, m] = [4u64, 5, 6, 7].map(|k| rnd(c, k, -1.0, 1.0));
            for relu in [false, true] {
                let mut y = vec![0.0; len];
                bn_apply(&mut y, &x, &a, &b, n, c, s, relu);
                let mut dx = vec![0.5; len];
                let k = BnGradCoef {
                    a: &a,
                    b: &b,
                    d: &d,
                    center: &m,
                };
                let mask = relu.then_some(ReluMask {
                    scale: &a,
                    shift: &b,
                });
                bn_input_grad(&mut dx, &dy, &x, mask, k, Acc::Add, Ncs { n, c, s });
                // Replace ignores the old contents and drops the 0.5.
                let mut fresh = vec![f32::NAN; len];
                bn_input_grad(&mut fresh, &dy, &x, mask, k, Acc::Replace, Ncs { n, c, s });
                for (f, d) in fresh.iter().zip(&dx) {
                    assert!((f + 0.5 - d).abs() < 1e-5, "replace {f} vs add {d}");
                }
                let (mut s1, mut s2) = (vec![0.0; c], vec![0.0; c]);
                bn_grad_sums(&mut s1, &mut s2, &dy, &x, mask, &m, Ncs { n, c, s });
                let (mut w1, mut w2) = (vec![0f64; c], vec![0f64; c]);
                for i in 0..len {
                    let ch = i / s % c;
                    let z = x[i] * a[ch] + b[ch];
                    let want = if relu { z.max(0.0) } else { z };
                    assert!((y[i] - want).abs() < 1e-6);
                    let g = if relu && want <= 0.0 { 0.0 } else { dy[i] };
                    let want = 0.5 + a[ch] * g + b[ch] * (x[i] - m[ch]) + d[ch];
                    assert!((dx[i] - want).abs() < 1e-5, "{} vs {want}", dx[i]);
                    w1[ch] += g as f64;
                    w2[ch] += (g * (x[i] - m[ch])) as f64;
                }
                for ch in 0..c {
                    assert!((s1[ch] as f64 - w1[ch]).abs() < 1e-5);
                    assert!((s2[ch] as f64 - w2[ch]).abs() < 1e-5);
                }
            }
        }
    }

    #[test]
    fn recomputed_relu_mask_is_exactly_the_outputs_sign() {
        // Values at x·scale ≈ −shift, where a fused and an unfused product
        // round apart: the mask must still agree with the output bit for bit.
        for (n, c, s) in [(3, 2, 1), (2, 3, 19), (2, 2, 600)] {
            let len = n * c * s;
            let scale = rnd(c, 20, 0.3, 3.0);
            let t = rnd(c, 21, -2.0, 2.0);
            let shift: Vec<f32> = (0..c).map(|ch| -(t[ch] * scale[ch])).collect();
            let x: Vec<f32> = (0..len)
                .map(|i| {
                    let ch = i / s % c;
                    t[ch] * (1.0 + ((i % 5) as f32 - 2.0) * f32::EPSILON)
                })
                .collect();
            let mut y = vec![0.0; len];
            bn_apply(&mut y, &x, &scale, &shift, n, c, s, true);
            let mask = Some(ReluMask {
                scale: &scale,
                shift: &shift,
            });
            let (one, zero) = (vec![1.0; c], vec![0.0; c]);
            let k = BnGradCoef {
                a: &one,
                b: &zero,
                d: &zero,
                center: &zero,
            };
            let dy = rnd(len, 22, 0.5, 1.0);
            let mut dx = vec![f32::NAN; len];
            bn_input_grad(&mut dx, &dy, &x, mask, k, Acc::Replace, Ncs { n, c, s });
            let ones = vec![1.0; len];
            let (mut cnt, mut unused) = (vec![0.0; c], vec![0.0; c]);
            bn_grad_sums(
                &mut cnt,
                &mut unused,
                &ones,
                &x,
                mask,
                &zero,
                Ncs { n, c, s },
            );
            let mut want_cnt = vec![0.0f32; c];
            let mut both = [0usize; 2];
            for i in 0..len {
                let on = y[i] > 0.0;
                both[on as usize] += 1;
                want_cnt[i / s % c] += on as u8 as f32;
                let want = if on { dy[i] } else { 0.0 };
                assert_eq!(
                    dx[i].to_bits(),
                    want.to_bits(),
                    "element {i} of {n}x{c}x{s}"
                );
            }
            assert_eq!(cnt, want_cnt, "{n}x{c}x{s}");
            assert!(
                both[0] > 0 && both[1] > 0,
                "{n}x{c}x{s}: one-sided {both:?}"
            );
        }
    }

    #[test]
    fn film_matches_plain_loops() {
        let (nc, s) = (6, 13);
        let x = rnd(nc * s, 8, -1.0, 1.0);
        let dy = rnd(nc * s, 9, -1.0, 1.0);
        let g = rnd(nc, 10, -1.0, 1.0);
        let b = rnd(nc, 11, -1.0, 1.0);
        let mut y = vec![0.0; nc * s];
        film_forward(&mut y, &x, &g, &b, nc, s);
        let (mut dx, mut dg, mut db) = (vec![1.0; nc * s], vec![1.0; nc], vec![1.0; nc]);
        let grads = FilmGrads {
            dx: Some(&mut dx),
            dgamma: Some(&mut dg),
            dbeta: Some(&mut db),
        };
        film_backward(grads, &dy, &x, &g, nc, s);
        for i in 0..nc {
            let (mut sg, mut sb) = (1f32, 1f32);
            for j in 0..s {
                let k = i * s + j;
                assert!((y[k] - (g[i] * x[k] + b[i])).abs() < 1e-6);
                assert!((dx[k] - (1.0 + g[i] * dy[k])).abs() < 1e-6);
                sg += dy[k] * x[k];
                sb += dy[k];
            }
            assert!((dg[i] - sg).abs() < 1e-5 && (db[i] - sb).abs() < 1e-5);
        }
    }

    #[test]
    fn parallel_paths_are_bit_identical_across_thread_counts() {
        let (n, c, s) = (4, 8, 3000);
        let x = rnd(n * c * s, 12, -1.0, 1.0);
        let dy = rnd(n * c * s, 13, -1.0, 1.0);
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .expect("a local thread pool");
            pool.install(|| {
                let (mut m, mut v) = (vec![0.0; c], vec![0.0; c]);
                bn_stats(&mut m, &mut v, &x, n, c, s);
                let (mut s1, mut s2) = (vec![0.0; c], vec![0.0; c]);
                bn_grad_sums(&mut s1, &mut s2, &dy, &x, None, &m, Ncs { n, c, s });
                (m, v, s1, s2)
            })
        };
        assert_eq!(run(1), run(2));
    }
}
