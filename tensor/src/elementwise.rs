//! Elementwise maps and zips vectorised with `wide::f32x8` on the inner loop, rayon above `par::ELEMENTWISE_MIN`.
//!
//! Two kinds of kernel live here, both destination first:
//! - forward kernels (`add`, `sigmoid`, ...) overwrite `dst`;
//! - backward kernels (`*_acc`, `add_assign`) add into `dst`, because a
//!   gradient slot may already hold contributions from other uses of a node.
//!
//! Every kernel goes through one of the generic drivers [`map`], [`zip`],
//! [`zip3`]: `f32x8` over the contiguous body, and the tail (< 8 elements)
//! padded into one more `f32x8` with 1.0 — so an element's result never
//! depends on its position (a scalar tail would round transcendental
//! functions differently from the vector body). Above
//! [`crate::par::ELEMENTWISE_MIN`] the drivers split into
//! [`crate::par::CHUNK`]-sized pieces over rayon; nothing is reduced, so any
//! split gives identical bits.
//!
//! Explicit broadcasting ([`Broadcast`]) describes `b` (same rank as `a`,
//! each dimension equal or 1) as contiguous runs of `a`: along a run `b` is
//! either one constant or a contiguous slice, so broadcast kernels are the
//! same SIMD drivers applied per run.
//!
//! To add a kernel: write it as a closure over `f32x8` passed to a driver;
//! a transcendental without an exact-enough SIMD version maps lanes through
//! the scalar std function (see [`softplus`]), correctness first.

use crate::par::{CHUNK, ELEMENTWISE_MIN};
use rayon::prelude::*;
use wide::{f32x8, CmpGt, CmpLt};

/// Padding of the tail vector: 1.0 keeps `ln`, `sqrt` and `/` finite.
const PAD: f32 = 1.0;

#[inline(always)]
fn load_tail(s: &[f32]) -> f32x8 {
    let mut a = [PAD; 8];
    a[..s.len()].copy_from_slice(s);
    f32x8::from(a)
}

#[inline(always)]
fn store<const ACC: bool>(d: &mut [f32], v: f32x8) {
    let v = v.to_array();
    if ACC {
        for (d, v) in d.iter_mut().zip(v) {
            *d += v;
        }
    } else {
        d.copy_from_slice(&v[..d.len()]);
    }
}

/// [`map`] on the calling thread (for kernels already inside a parallel loop).
#[inline(always)]
pub(crate) fn map_seq<const ACC: bool>(dst: &mut [f32], x: &[f32], f: &impl Fn(f32x8) -> f32x8) {
    let mut d8 = dst.chunks_exact_mut(8);
    let mut x8 = x.chunks_exact(8);
    for (d, x) in (&mut d8).zip(&mut x8) {
        store::<ACC>(d, f(f32x8::from(x)));
    }
    let d = d8.into_remainder();
    if !d.is_empty() {
        store::<ACC>(d, f(load_tail(x8.remainder())));
    }
}

/// [`zip`] on the calling thread.
#[inline(always)]
pub(crate) fn zip_seq<const ACC: bool>(
    dst: &mut [f32],
    a: &[f32],
    b: &[f32],
    f: &impl Fn(f32x8, f32x8) -> f32x8,
) {
    let mut d8 = dst.chunks_exact_mut(8);
    let mut a8 = a.chunks_exact(8);
    let mut b8 = b.chunks_exact(8);
    for ((d, a), b) in (&mut d8).zip(&mut a8).zip(&mut b8) {
        store::<ACC>(d, f(f32x8::from(a), f32x8::from(b)));
    }
    let d = d8.into_remainder();
    if !d.is_empty() {
        store::<ACC>(d, f(load_tail(a8.remainder()), load_tail(b8.remainder())));
    }
}

#[inline(always)]
fn zip3_seq<const ACC: bool>(
    dst: &mut [f32],
    a: &[f32],
    b: &[f32],
    c: &[f32],
    f: &impl Fn(f32x8, f32x8, f32x8) -> f32x8,
) {
    let mut d8 = dst.chunks_exact_mut(8);
    let mut a8 = a.chunks_exact(8);
    let mut b8 = b.chunks_exact(8);
    let mut c8 = c.chunks_exact(8);
    for (((d, a), b), c) in (&mut d8).zip(&mut a8).zip(&mut b8).zip(&mut c8) {
        store::<ACC>(d, f(f32x8::from(a), f32x8::from(b), f32x8::from(c)));
    }
    let d = d8.into_remainder();
    if !d.is_empty() {
        let (a, b, c) = (a8.remainder(), b8.remainder(), c8.remainder());
        store::<ACC>(d, f(load_tail(a), load_tail(b), load_tail(c)));
    }
}

#[track_caller]
fn check_len(op: &str, dst: usize, src: usize) {
    assert_eq!(
        dst, src,
        "{op}: destination has {dst} elements, operand has {src}"
    );
}

/// `dst[i] (+)= f(x[i])` (`ACC` adds). Parallel above `ELEMENTWISE_MIN`.
#[track_caller]
pub fn map<const ACC: bool, F>(op: &str, dst: &mut [f32], x: &[f32], f: F)
where
    F: Fn(f32x8) -> f32x8 + Sync,
{
    check_len(op, dst.len(), x.len());
    if dst.len() >= ELEMENTWISE_MIN {
        dst.par_chunks_mut(CHUNK)
            .zip(x.par_chunks(CHUNK))
            .for_each(|(d, x)| map_seq::<ACC>(d, x, &f));
    } else {
        map_seq::<ACC>(dst, x, &f);
    }
}

/// `dst[i] (+)= f(a[i], b[i])`.
#[track_caller]
pub fn zip<const ACC: bool, F>(op: &str, dst: &mut [f32], a: &[f32], b: &[f32], f: F)
where
    F: Fn(f32x8, f32x8) -> f32x8 + Sync,
{
    check_len(op, dst.len(), a.len());
    check_len(op, dst.len(), b.len());
    if dst.len() >= ELEMENTWISE_MIN {
        dst.par_chunks_mut(CHUNK)
            .zip(a.par_chunks(CHUNK))
            .zip(b.par_chunks(CHUNK))
            .for_each(|((d, a), b)| zip_seq::<ACC>(d, a, b, &f));
    } else {
        zip_seq::<ACC>(dst, a, b, &f);
    }
}

/// `dst[i] (+)= f(a[i], b[i], c[i])`.
#[track_caller]
pub fn zip3<const ACC: bool, F>(op: &str, dst: &mut [f32], a: &[f32], b: &[f32], c: &[f32], f: F)
where
    F: Fn(f32x8, f32x8, f32x8) -> f32x8 + Sync,
{
    check_len(op, dst.len(), a.len());
    check_len(op, dst.len(), b.len());
    check_len(op, dst.len(), c.len());
    if dst.len() >= ELEMENTWISE_MIN {
        dst.par_chunks_mut(CHUNK)
            .zip(a.par_chunks(CHUNK))
            .zip(b.par_chunks(CHUNK))
            .zip(c.par_chunks(CHUNK))
            .for_each(|(((d, a), b), c)| zip3_seq::<ACC>(d, a, b, c, &f));
    } else {
        zip3_seq::<ACC>(dst, a, b, c, &f);
    }
}

// ---------------------------------------------------------------------------
// Vector math shared with other kernel families (softmax, rnn cells).

/// Lanes of `x` through a scalar function (for functions without an exact
/// enough SIMD version).
#[inline(always)]
pub fn lanes(x: f32x8, f: impl Fn(f32) -> f32) -> f32x8 {
    f32x8::from(x.to_array().map(f))
}

/// `e^x` per lane, within ~1 ulp of `f32::exp`.
///
/// `wide`'s polynomial is used where it is valid (|x| < 87); it returns 0 for
/// large positive x and for NaN, so those lanes go through `f32::exp`.
#[inline(always)]
pub fn exp8(x: f32x8) -> f32x8 {
    let fast = x.exp();
    let ok = x.abs().cmp_lt(f32x8::splat(87.0));
    if ok.all() {
        fast
    } else {
        ok.blend(fast, lanes(x, f32::exp))
    }
}

/// `ln x` per lane (`wide`'s version handles 0, negatives, inf and NaN).
#[inline(always)]
pub fn ln8(x: f32x8) -> f32x8 {
    x.ln()
}

/// Logistic `1 / (1 + e^−x)` per lane (exact limits 0 and 1 at the ends).
#[inline(always)]
pub fn sigmoid8(x: f32x8) -> f32x8 {
    f32x8::ONE / (f32x8::ONE + exp8(-x))
}

/// `tanh x` per lane, within ~3e-7 relative of `f32::tanh` (tested).
///
/// `1 − 2/(e^{2|x|}+1)` loses relative precision near 0, so |x| < 0.4 uses
/// the odd Taylor series to x¹³ (the next term is below 2e-9 there); above,
/// the absolute error of the exp form is a few ulp of 1, under 3e-7
/// relative. |x| is capped at 9, where tanh rounds to ±1 in f32. NaN lanes
/// stay NaN.
#[inline(always)]
pub fn tanh8(x: f32x8) -> f32x8 {
    let a = x.abs();
    let e = exp8((a + a).fast_min(f32x8::splat(18.0)));
    let large = f32x8::ONE - f32x8::splat(2.0) / (e + f32x8::ONE);
    let a2 = a * a;
    // tanh a = a (1 − a²/3 + 2a⁴/15 − 17a⁶/315 + 62a⁸/2835 − 1382a¹⁰/155925
    // + 21844a¹²/6081075).
    let p = f32x8::splat(21844.0 / 6081075.0)
        .mul_add(a2, f32x8::splat(-1382.0 / 155925.0))
        .mul_add(a2, f32x8::splat(62.0 / 2835.0))
        .mul_add(a2, f32x8::splat(-17.0 / 315.0))
        .mul_add(a2, f32x8::splat(2.0 / 15.0))
        .mul_add(a2, f32x8::splat(-1.0 / 3.0))
        .mul_add(a2, f32x8::ONE);
    let small = a * p;
    let t = a.cmp_lt(f32x8::splat(0.4)).blend(small, large);
    x.is_nan().blend(x, t.copysign(x))
}

/// Stable `ln(1 + e^x) = max(x, 0) + ln1p(e^−|x|)` per lane (scalar `ln_1p`:
/// no SIMD log1p in `wide`; here speed could be gained).
#[inline(always)]
pub fn softplus8(x: f32x8) -> f32x8 {
    lanes(x, softplus1)
}

/// Stable scalar softplus.
#[inline(always)]
pub fn softplus1(x: f32) -> f32 {
    x.max(0.0) + (-x.abs()).exp().ln_1p()
}

// ---------------------------------------------------------------------------
// Forward kernels (overwrite `dst`).

/// `dst = a + b`.
#[track_caller]
pub fn add(dst: &mut [f32], a: &[f32], b: &[f32]) {
    zip::<false, _>("add", dst, a, b, |a, b| a + b);
}

/// `dst = a − b`.
#[track_caller]
pub fn sub(dst: &mut [f32], a: &[f32], b: &[f32]) {
    zip::<false, _>("sub", dst, a, b, |a, b| a - b);
}

/// `dst = a ⊙ b`.
#[track_caller]
pub fn mul(dst: &mut [f32], a: &[f32], b: &[f32]) {
    zip::<false, _>("mul", dst, a, b, |a, b| a * b);
}

/// `dst = a / b`.
#[track_caller]
pub fn div(dst: &mut [f32], a: &[f32], b: &[f32]) {
    zip::<false, _>("div", dst, a, b, |a, b| a / b);
}

/// `dst = −x`.
#[track_caller]
pub fn neg(dst: &mut [f32], x: &[f32]) {
    map::<false, _>("neg", dst, x, |x| -x);
}

/// `dst = c·x`.
#[track_caller]
pub fn scale(dst: &mut [f32], x: &[f32], c: f32) {
    let c = f32x8::splat(c);
    map::<false, _>("scale", dst, x, move |x| x * c);
}

/// `dst = x + c`.
#[track_caller]
pub fn add_scalar(dst: &mut [f32], x: &[f32], c: f32) {
    let c = f32x8::splat(c);
    map::<false, _>("add_scalar", dst, x, move |x| x + c);
}

/// `dst = max(x, 0)`.
#[track_caller]
pub fn relu(dst: &mut [f32], x: &[f32]) {
    map::<false, _>("relu", dst, x, |x| x.max(f32x8::ZERO));
}

/// `dst = 1 / (1 + e^−x)`.
#[track_caller]
pub fn sigmoid(dst: &mut [f32], x: &[f32]) {
    map::<false, _>("sigmoid", dst, x, sigmoid8);
}

/// `dst = tanh x`.
#[track_caller]
pub fn tanh(dst: &mut [f32], x: &[f32]) {
    map::<false, _>("tanh", dst, x, tanh8);
}

/// `dst = e^x`.
#[track_caller]
pub fn exp(dst: &mut [f32], x: &[f32]) {
    map::<false, _>("exp", dst, x, exp8);
}

/// `dst = ln x`.
#[track_caller]
pub fn log(dst: &mut [f32], x: &[f32]) {
    map::<false, _>("log", dst, x, ln8);
}

/// `dst = ln(1 + e^x)` (stable).
#[track_caller]
pub fn softplus(dst: &mut [f32], x: &[f32]) {
    map::<false, _>("softplus", dst, x, softplus8);
}

/// `dst = x²`.
#[track_caller]
pub fn square(dst: &mut [f32], x: &[f32]) {
    map::<false, _>("square", dst, x, |x| x * x);
}

/// `dst = √x`.
#[track_caller]
pub fn sqrt(dst: &mut [f32], x: &[f32]) {
    map::<false, _>("sqrt", dst, x, |x| x.sqrt());
}

// ---------------------------------------------------------------------------
// Backward kernels (add into `dst`).

/// `dst += src`.
#[track_caller]
pub fn add_assign(dst: &mut [f32], src: &[f32]) {
    map::<true, _>("add_assign", dst, src, |s| s);
}

/// `dst −= src`.
#[track_caller]
pub fn sub_assign(dst: &mut [f32], src: &[f32]) {
    map::<true, _>("sub_assign", dst, src, |s| -s);
}

/// `dst += c·src`.
#[track_caller]
pub fn scaled_add_assign(dst: &mut [f32], src: &[f32], c: f32) {
    let c = f32x8::splat(c);
    map::<true, _>("scaled_add_assign", dst, src, move |s| s * c);
}

/// `dst += a ⊙ b` (mul's and exp's backward).
#[track_caller]
pub fn mul_acc(dst: &mut [f32], a: &[f32], b: &[f32]) {
    zip::<true, _>("mul_acc", dst, a, b, |a, b| a * b);
}

/// `dst += a / b` (div's numerator gradient, log's backward).
#[track_caller]
pub fn div_acc(dst: &mut [f32], a: &[f32], b: &[f32]) {
    zip::<true, _>("div_acc", dst, a, b, |a, b| a / b);
}

/// `dst −= g ⊙ a / b²` (gradient of `a / b` with respect to `b`).
#[track_caller]
pub fn div_rhs_acc(dst: &mut [f32], g: &[f32], a: &[f32], b: &[f32]) {
    zip3::<true, _>("div_rhs_acc", dst, g, a, b, |g, a, b| -(g * a) / (b * b));
}

/// `dst += g · [x > 0]`.
#[track_caller]
pub fn relu_backward_acc(dst: &mut [f32], g: &[f32], x: &[f32]) {
    zip::<true, _>("relu_backward", dst, g, x, |g, x| {
        x.cmp_gt(f32x8::ZERO).blend(g, f32x8::ZERO)
    });
}

/// `dst += g · y(1 − y)` with `y` the sigmoid output.
#[track_caller]
pub fn sigmoid_backward_acc(dst: &mut [f32], g: &[f32], y: &[f32]) {
    zip::<true, _>("sigmoid_backward", dst, g, y, |g, y| {
        g * y * (f32x8::ONE - y)
    });
}

/// `dst += g · (1 − y²)` with `y` the tanh output.
#[track_caller]
pub fn tanh_backward_acc(dst: &mut [f32], g: &[f32], y: &[f32]) {
    zip::<true, _>("tanh_backward", dst, g, y, |g, y| g * (f32x8::ONE - y * y));
}

/// `dst += g · σ(x)` (softplus' backward).
#[track_caller]
pub fn softplus_backward_acc(dst: &mut [f32], g: &[f32], x: &[f32]) {
    zip::<true, _>("softplus_backward", dst, g, x, |g, x| g * sigmoid8(x));
}

/// `dst += 2 g x`.
#[track_caller]
pub fn square_backward_acc(dst: &mut [f32], g: &[f32], x: &[f32]) {
    zip::<true, _>("square_backward", dst, g, x, |g, x| (g + g) * x);
}

/// `dst += g / (2y)` with `y = √x`.
#[track_caller]
pub fn sqrt_backward_acc(dst: &mut [f32], g: &[f32], y: &[f32]) {
    zip::<true, _>("sqrt_backward", dst, g, y, |g, y| g / (y + y));
}

// ---------------------------------------------------------------------------
// Explicit broadcasting.

/// Binary operators with a broadcast right-hand side.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BinOp {
    Add,
    Sub,
    Mul,
    Div,
}

impl BinOp {
    #[inline(always)]
    fn apply(self, a: f32x8, b: f32x8) -> f32x8 {
        match self {
            BinOp::Add => a + b,
            BinOp::Sub => a - b,
            BinOp::Mul => a * b,
            BinOp::Div => a / b,
        }
    }
}

/// How a tensor `b` broadcasts against a tensor `a` of the same rank (each
/// dimension of `b` equal to `a`'s or 1), described as contiguous runs of `a`.
///
/// Adjacent dimensions that are both broadcast or both not are merged, so
/// `[N, C, H, W]` against `[1, C, 1, 1]` is `N` runs… of `C` runs of `H·W`
/// elements over which `b` is one constant.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Broadcast {
    /// Elements per run (innermost merged group of `a`).
    pub run: usize,
    /// Whether `b` is one value along a run (else a contiguous slice of `run`).
    pub b_const: bool,
    /// Outer merged groups, innermost first: (length, stride in `b`).
    outer: Vec<(usize, usize)>,
    /// Number of elements of `a` and of `b`.
    pub a_len: usize,
    pub b_len: usize,
}

impl Broadcast {
    /// # Panics
    /// If ranks differ or a dimension of `b` is neither `a`'s nor 1.
    #[track_caller]
    pub fn new(op: &str, a: &[usize], b: &[usize]) -> Self {
        assert!(
            a.len() == b.len() && a.iter().zip(b).all(|(&x, &y)| x == y || y == 1),
            "{op}: {b:?} does not broadcast to {a:?} (same rank, each dim equal or 1)"
        );
        // Merged groups, outermost first: (length, broadcast?).
        let mut groups: Vec<(usize, bool)> = Vec::new();
        for (&x, &y) in a.iter().zip(b) {
            if x == 1 {
                continue;
            }
            let bc = y == 1;
            match groups.last_mut() {
                Some((len, g)) if *g == bc => *len *= x,
                _ => groups.push((x, bc)),
            }
        }
        let (run, b_const) = groups.pop().unwrap_or((1, false));
        let mut stride = if b_const { 1 } else { run };
        let mut outer = Vec::with_capacity(groups.len());
        for &(len, bc) in groups.iter().rev() {
            if bc {
                outer.push((len, 0));
            } else {
                outer.push((len, stride));
                stride *= len;
            }
        }
        Self {
            run,
            b_const,
            outer,
            a_len: crate::tensor::numel(a),
            b_len: crate::tensor::numel(b),
        }
    }

    /// Number of runs.
    pub fn runs(&self) -> usize {
        self.a_len.checked_div(self.run).unwrap_or(0)
    }

    /// Offset in `b` of the start of run `r`.
    #[inline]
    pub fn b_offset(&self, mut r: usize) -> usize {
        let mut off = 0;
        for &(len, stride) in &self.outer {
            off += (r % len) * stride;
            r /= len;
        }
        off
    }

    #[track_caller]
    fn check(&self, op: &str, a: usize, b: usize) {
        assert!(
            a == self.a_len && b == self.b_len,
            "{op}: operands of {a} and {b} elements for a broadcast of {} over {}",
            self.b_len,
            self.a_len
        );
    }

    /// Apply `f(run index, a-run destination, b offset)` over every run,
    /// in parallel above `ELEMENTWISE_MIN` (writes only: any split is exact).
    fn for_runs<F>(&self, dst: &mut [f32], f: F)
    where
        F: Fn(usize, &mut [f32], usize) + Sync,
    {
        if self.run == 0 {
            return;
        }
        if dst.len() >= ELEMENTWISE_MIN {
            let min = (CHUNK / self.run).max(1);
            dst.par_chunks_mut(self.run)
                .enumerate()
                .with_min_len(min)
                .for_each(|(r, d)| f(r, d, self.b_offset(r)));
        } else {
            for (r, d) in dst.chunks_mut(self.run).enumerate() {
                f(r, d, self.b_offset(r));
            }
        }
    }
}

fn broadcast_binary_impl<const ACC: bool>(
    dst: &mut [f32],
    a: &[f32],
    b: &[f32],
    bc: &Broadcast,
    op: BinOp,
) {
    let run = bc.run;
    bc.for_runs(dst, |r, d, off| {
        let ar = &a[r * run..(r + 1) * run];
        if bc.b_const {
            let bs = f32x8::splat(b[off]);
            map_seq::<ACC>(d, ar, &|x| op.apply(x, bs));
        } else {
            zip_seq::<ACC>(d, ar, &b[off..off + run], &|x, y| op.apply(x, y));
        }
    });
}

/// `dst = a ∘ broadcast(b)` for `∘` in [`BinOp`]; `dst` and `a` have `a`'s shape.
#[track_caller]
pub fn broadcast_binary(dst: &mut [f32], a: &[f32], b: &[f32], bc: &Broadcast, op: BinOp) {
    bc.check("broadcast_binary", a.len(), b.len());
    check_len("broadcast_binary", dst.len(), a.len());
    broadcast_binary_impl::<false>(dst, a, b, bc, op);
}

/// `dst += a ∘ broadcast(b)`.
#[track_caller]
pub fn broadcast_binary_acc(dst: &mut [f32], a: &[f32], b: &[f32], bc: &Broadcast, op: BinOp) {
    bc.check("broadcast_binary_acc", a.len(), b.len());
    check_len("broadcast_binary_acc", dst.len(), a.len());
    broadcast_binary_impl::<true>(dst, a, b, bc, op);
}

/// `dst = broadcast(src)`: `dst` has `a`'s shape, `src` `b`'s.
#[track_caller]
pub fn broadcast_into(dst: &mut [f32], src: &[f32], bc: &Broadcast) {
    bc.check("broadcast_into", dst.len(), src.len());
    let run = bc.run;
    bc.for_runs(dst, |_, d, off| {
        if bc.b_const {
            d.fill(src[off]);
        } else {
            d.copy_from_slice(&src[off..off + run]);
        }
    });
}

/// `dst[b] += Σ_{i ↦ b} g[i] (· a[i])`: the sum of `g` (or of `g ⊙ a`) over the
/// broadcast dimensions, added into `dst` of `b`'s shape. Sequential over runs
/// in index order, so the result is deterministic; a parallel split over
/// `b`'s outer dims would be faster for large outputs.
#[track_caller]
pub fn broadcast_reduce_acc(dst: &mut [f32], g: &[f32], a: Option<&[f32]>, bc: &Broadcast) {
    bc.check("broadcast_reduce_acc", g.len(), dst.len());
    if let Some(a) = a {
        check_len("broadcast_reduce_acc", g.len(), a.len());
    }
    let run = bc.run;
    for r in 0..bc.runs() {
        let off = bc.b_offset(r);
        let gr = &g[r * run..(r + 1) * run];
        match (bc.b_const, a) {
            (true, None) => dst[off] += crate::reduce::sum_seq(gr),
            (true, Some(a)) => dst[off] += crate::reduce::dot_seq(gr, &a[r * run..(r + 1) * run]),
            (false, None) => map_seq::<true>(&mut dst[off..off + run], gr, &|x| x),
            (false, Some(a)) => zip_seq::<true>(
                &mut dst[off..off + run],
                gr,
                &a[r * run..(r + 1) * run],
                &|x, y| x * y,
            ),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn rnd(n: usize, lo: f32, hi: f32, seed: u64) -> Vec<f32> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..n).map(|_| rng.random_range(lo..hi)).collect()
    }

    const SIZES: [usize; 6] = [0, 3, 8, 13, 70_000, 70_003];

    #[test]
    fn add_assign_matches_scalar_loop() {
        for n in SIZES {
            let mut a: Vec<f32> = (0..n).map(|i| i as f32).collect();
            let b: Vec<f32> = (0..n).map(|i| (i % 7) as f32 * 0.5).collect();
            let want: Vec<f32> = a.iter().zip(&b).map(|(x, y)| x + y).collect();
            add_assign(&mut a, &b);
            assert_eq!(a, want);
        }
    }

    /// Max relative error of `kernel` against an f64 reference.
    fn unary_err(kernel: fn(&mut [f32], &[f32]), f: fn(f64) -> f64, lo: f32, hi: f32) -> f64 {
        let mut worst = 0.0f64;
        for n in SIZES {
            let x = rnd(n, lo, hi, n as u64);
            let mut y = vec![f32::NAN; n];
            kernel(&mut y, &x);
            for (&xi, &yi) in x.iter().zip(&y) {
                let w = f(xi as f64);
                // The NaN pre-fill catches an unwritten lane: a non-finite
                // result is an infinite error (f64::max would drop a NaN).
                let e = if yi.is_finite() && w.is_finite() {
                    (yi as f64 - w).abs() / w.abs().max(1e-30)
                } else {
                    f64::INFINITY
                };
                worst = worst.max(e);
            }
        }
        worst
    }

    #[test]
    fn unary_kernels_match_f64_reference() {
        let sig = |x: f64| 1.0 / (1.0 + (-x).exp());
        let sp = |x: f64| x.max(0.0) + (-x.abs()).exp().ln_1p();
        type Case = (
            &'static str,
            fn(&mut [f32], &[f32]),
            fn(f64) -> f64,
            f32,
            f32,
            f64,
        );
        let cases: [Case; 13] = [
            ("exp", exp, f64::exp, -80.0, 80.0, 3e-7),
            ("exp small", exp, f64::exp, -1.0, 1.0, 3e-7),
            ("log", log, f64::ln, 1e-3, 1e3, 3e-7),
            ("log near 1", log, f64::ln, 0.5, 2.0, 3e-7),
            ("sigmoid", sigmoid, sig, -30.0, 30.0, 5e-7),
            ("tanh", tanh, f64::tanh, -5.0, 5.0, 3e-7),
            ("tanh small", tanh, f64::tanh, -1e-3, 1e-3, 3e-7),
            ("tanh near the branch", tanh, f64::tanh, -0.6, 0.6, 3e-7),
            ("tanh saturated", tanh, f64::tanh, -30.0, 30.0, 3e-7),
            ("softplus", softplus, sp, -30.0, 30.0, 5e-7),
            ("sqrt", sqrt, f64::sqrt, 0.0, 100.0, 1e-7),
            ("neg", neg, |x| -x, -3.0, 3.0, 0.0),
            ("relu", relu, |x| x.max(0.0), -3.0, 3.0, 0.0),
        ];
        for (name, k, f, lo, hi, tol) in cases {
            let e = unary_err(k, f, lo, hi);
            assert!(e <= tol, "{name}: rel err {e:e} > {tol:e}");
        }
    }

    #[test]
    fn exp_edge_cases() {
        let x = [
            100.0,
            -100.0,
            f32::NAN,
            f32::INFINITY,
            f32::NEG_INFINITY,
            88.5,
            0.0,
            -87.5,
        ];
        let mut y = [0.0; 8];
        exp(&mut y, &x);
        for (&xi, &yi) in x.iter().zip(&y) {
            let w = xi.exp();
            assert!(
                (yi.is_nan() && w.is_nan()) || yi == w || (yi - w).abs() <= 1e-6 * w,
                "exp({xi}) = {yi}, want {w}"
            );
        }
        let mut s = [0.0; 3];
        sigmoid(&mut s, &[-100.0, 100.0, 0.0]);
        assert_eq!(s, [0.0, 1.0, 0.5]);
    }

    #[test]
    fn results_do_not_depend_on_position() {
        // Same value at a body position and in the tail must give the same bits.
        let x = vec![0.3712f32; 13];
        let mut y = vec![0.0; 13];
        exp(&mut y, &x);
        assert!(y.iter().all(|&v| v.to_bits() == y[0].to_bits()));
    }

    #[test]
    fn binary_and_backward_kernels_match_scalar_loops() {
        for n in SIZES {
            let a = rnd(n, -2.0, 2.0, 1);
            let b = rnd(n, 0.5, 2.0, 2);
            let g = rnd(n, -1.0, 1.0, 3);
            let mut d = vec![0.0; n];
            type Fwd = (fn(&mut [f32], &[f32], &[f32]), fn(f32, f32) -> f32);
            let fwd: [Fwd; 4] = [
                (add, |x, y| x + y),
                (sub, |x, y| x - y),
                (mul, |x, y| x * y),
                (div, |x, y| x / y),
            ];
            for (k, f) in fwd {
                k(&mut d, &a, &b);
                for i in 0..n {
                    assert_eq!(d[i], f(a[i], b[i]));
                }
            }
            let acc: [Fwd; 8] = [
                (mul_acc, |x, y| x * y),
                (div_acc, |x, y| x / y),
                (relu_backward_acc, |g, x| if x > 0.0 { g } else { 0.0 }),
                (sigmoid_backward_acc, |g, y| g * y * (1.0 - y)),
                (tanh_backward_acc, |g, y| g * (1.0 - y * y)),
                (square_backward_acc, |g, x| 2.0 * g * x),
                (sqrt_backward_acc, |g, y| g / (2.0 * y)),
                (softplus_backward_acc, |g, x| g / (1.0 + (-x).exp())),
            ];
            for (j, (k, f)) in acc.into_iter().enumerate() {
                let mut d: Vec<f32> = (0..n).map(|i| i as f32 * 0.01).collect();
                k(&mut d, &g, &a);
                for i in 0..n {
                    let want = i as f32 * 0.01 + f(g[i], a[i]);
                    assert!(
                        (d[i] - want).abs() <= 1e-6 * want.abs().max(1.0),
                        "acc kernel {j} at {i}: {} vs {want}",
                        d[i]
                    );
                }
            }
            let mut d = vec![1.0; n];
            div_rhs_acc(&mut d, &g, &a, &b);
            for i in 0..n {
                let want = 1.0 - g[i] * a[i] / (b[i] * b[i]);
                assert!((d[i] - want).abs() <= 1e-6 * want.abs().max(1.0));
            }
            let mut d = vec![1.0; n];
            scaled_add_assign(&mut d, &g, -0.5);
            sub_assign(&mut d, &a);
            for i in 0..n {
                assert_eq!(d[i], 1.0 - 0.5 * g[i] - a[i]);
            }
        }
    }

    fn strides(shape: &[usize]) -> Vec<usize> {
        let mut s = vec![1; shape.len()];
        for d in (0..shape.len().saturating_sub(1)).rev() {
            s[d] = s[d + 1] * shape[d + 1];
        }
        s
    }

    /// b-index of every a-index by the definition of broadcasting.
    fn naive_map(a: &[usize], b: &[usize]) -> Vec<usize> {
        let (sa, sb) = (strides(a), strides(b));
        (0..crate::tensor::numel(a))
            .map(|i| {
                (0..a.len())
                    .map(|d| {
                        if b[d] == 1 {
                            0
                        } else {
                            (i / sa[d]) % a[d] * sb[d]
                        }
                    })
                    .sum()
            })
            .collect()
    }

    #[test]
    fn broadcast_kernels_match_index_definition() {
        let cases: [(&[usize], &[usize]); 8] = [
            (&[2, 3, 4, 5], &[1, 3, 1, 1]),
            (&[4, 6], &[1, 6]),
            (&[4, 6], &[4, 1]),
            (&[4, 6], &[1, 1]),
            (&[3, 1, 5], &[1, 1, 5]),
            (&[2, 3, 4], &[2, 1, 4]),
            (&[2, 3, 4], &[2, 3, 4]),
            (&[300, 257], &[300, 1]),
        ];
        for (sa, sb) in cases {
            let na = crate::tensor::numel(sa);
            let nb = crate::tensor::numel(sb);
            let a = rnd(na, -1.0, 1.0, 5);
            let b = rnd(nb, 0.5, 1.5, 6);
            let m = naive_map(sa, sb);
            let bc = Broadcast::new("test", sa, sb);
            for op in [BinOp::Add, BinOp::Sub, BinOp::Mul, BinOp::Div] {
                let mut d = vec![0.0; na];
                broadcast_binary(&mut d, &a, &b, &bc, op);
                let mut e = vec![1.0; na];
                broadcast_binary_acc(&mut e, &a, &b, &bc, op);
                for i in 0..na {
                    let (x, y) = (a[i], b[m[i]]);
                    let want = match op {
                        BinOp::Add => x + y,
                        BinOp::Sub => x - y,
                        BinOp::Mul => x * y,
                        BinOp::Div => x / y,
                    };
                    assert_eq!(d[i], want, "{sa:?} {sb:?} {op:?}");
                    assert_eq!(e[i], 1.0 + want);
                }
            }
            let mut d = vec![0.0; na];
            broadcast_into(&mut d, &b, &bc);
            assert!((0..na).all(|i| d[i] == b[m[i]]));
            for with_a in [false, true] {
                let mut r = vec![0.5; nb];
                broadcast_reduce_acc(&mut r, &a, with_a.then_some(&b_full(&b, &m)[..]), &bc);
                let mut want = vec![0.5f64; nb];
                for i in 0..na {
                    let w = if with_a { b[m[i]] as f64 } else { 1.0 };
                    want[m[i]] += a[i] as f64 * w;
                }
                for j in 0..nb {
                    assert!((r[j] as f64 - want[j]).abs() < 1e-4, "{sa:?} {sb:?}");
                }
            }
        }
    }

    fn b_full(b: &[f32], m: &[usize]) -> Vec<f32> {
        m.iter().map(|&j| b[j]).collect()
    }

    #[test]
    #[should_panic(expected = "does not broadcast")]
    fn broadcast_rejects_bad_shapes() {
        let _ = Broadcast::new("broadcast_add", &[2, 3], &[2, 2]);
    }
}
