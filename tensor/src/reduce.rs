//! Deterministic reductions (sum, mean, max over an axis or everything) and the softmax family.
//!
//! Axis kernels see the tensor as `[outer, n, inner]` around the reduced
//! axis (see [`crate::tensor::split_at_axis`]); outputs are `[outer, inner]`.
//!
//! Determinism: every output element is computed by one fixed sequential
//! algorithm (8 SIMD lanes added in a fixed order), whatever the thread
//! count. [`sum`] over a whole slice cuts it into [`crate::par::CHUNK`]-sized
//! pieces — the same pieces whether it runs on one thread or many — and adds
//! the partial sums in index order, in f64. Axis kernels parallelise over
//! independent output rows only.
//!
//! Softmax rows use the same `exp8` as the elementwise `exp`, in two passes
//! over a row that is in L1 (max, then exp and sum); an online single-read
//! version would need two exponentials per element.
//!
//! To add a reduction: a `_seq` row kernel plus a driver that splits over
//! `outer` with [`par_rows`]; unit test against a scalar loop below.

use crate::elementwise::{exp8, map_seq, zip_seq};

/// Index of the first maximum of `row` (0 for an empty row; NaN never wins).
/// The one argmax of the project: greedy actions, double-Q targets, greedy
/// tokens and the straight-through one-hots all break ties towards the first.
pub fn argmax(row: &[f32]) -> usize {
    let mut best = 0;
    for (i, &v) in row.iter().enumerate() {
        if v > row[best] {
            best = i;
        }
    }
    best
}
use crate::par::{CHUNK, ELEMENTWISE_MIN};
use rayon::prelude::*;
use wide::f32x8;

/// Sum of a slice on one thread: 8 lanes, lanes combined in a fixed order, tail last.
#[inline]
pub fn sum_seq(x: &[f32]) -> f32 {
    let mut acc = f32x8::ZERO;
    let mut x8 = x.chunks_exact(8);
    for c in &mut x8 {
        acc += f32x8::from(c);
    }
    let mut s = acc.reduce_add();
    for &v in x8.remainder() {
        s += v;
    }
    s
}

/// `Σ a[i] b[i]` on one thread (same lane order as [`sum_seq`]).
#[inline]
pub fn dot_seq(a: &[f32], b: &[f32]) -> f32 {
    debug_assert_eq!(a.len(), b.len());
    let mut acc = f32x8::ZERO;
    let mut a8 = a.chunks_exact(8);
    let mut b8 = b.chunks_exact(8);
    for (x, y) in (&mut a8).zip(&mut b8) {
        acc = f32x8::from(x).mul_add(f32x8::from(y), acc);
    }
    let mut s = acc.reduce_add();
    for (&x, &y) in a8.remainder().iter().zip(b8.remainder()) {
        s += x * y;
    }
    s
}

/// Largest element of a non-empty slice (NaNs ignored unless all are NaN).
#[inline]
pub fn max_seq(x: &[f32]) -> f32 {
    let mut m = f32::NEG_INFINITY;
    let mut x8 = x.chunks_exact(8);
    if x.len() >= 8 {
        let mut acc = f32x8::splat(f32::NEG_INFINITY);
        for c in &mut x8 {
            acc = acc.max(f32x8::from(c));
        }
        m = acc.to_array().into_iter().fold(m, f32::max);
    }
    x8.remainder().iter().copied().fold(m, f32::max)
}

/// Deterministic sum of a whole slice: [`CHUNK`]-sized partial sums (in
/// parallel above `ELEMENTWISE_MIN`) added in index order in f64.
pub fn sum(x: &[f32]) -> f32 {
    if x.len() <= CHUNK {
        return sum_seq(x);
    }
    if x.len() >= ELEMENTWISE_MIN {
        let parts: Vec<f32> = x.par_chunks(CHUNK).map(sum_seq).collect();
        parts.iter().map(|&p| p as f64).sum::<f64>() as f32
    } else {
        x.chunks(CHUNK).map(|c| sum_seq(c) as f64).sum::<f64>() as f32
    }
}

/// Run `f(row index, dst row, src row)` over `outer` rows, in parallel when the
/// total work is above `ELEMENTWISE_MIN`. Rows are independent, so the split
/// does not change results.
pub fn par_rows<F>(dst: &mut [f32], dst_row: usize, src: &[f32], src_row: usize, f: F)
where
    F: Fn(usize, &mut [f32], &[f32]) + Sync,
{
    if dst_row == 0 || src_row == 0 {
        return;
    }
    let outer = dst.len() / dst_row;
    if src.len() >= ELEMENTWISE_MIN && outer > 1 {
        let min = (CHUNK / src_row).max(1);
        dst.par_chunks_mut(dst_row)
            .zip(src.par_chunks(src_row))
            .enumerate()
            .with_min_len(min)
            .for_each(|(o, (d, s))| f(o, d, s));
    } else {
        for (o, (d, s)) in dst.chunks_mut(dst_row).zip(src.chunks(src_row)).enumerate() {
            f(o, d, s);
        }
    }
}

#[track_caller]
fn check_axis(
    op: &str,
    dst: usize,
    dst_want: usize,
    x: usize,
    outer: usize,
    n: usize,
    inner: usize,
) {
    assert!(
        x == outer * n * inner && dst == dst_want,
        "{op}: source of {x} elements and destination of {dst} for [outer {outer}, n {n}, inner {inner}]"
    );
}

/// `dst[o, i] = Σ_j x[o, j, i]`.
#[track_caller]
pub fn sum_axis(dst: &mut [f32], x: &[f32], outer: usize, n: usize, inner: usize) {
    check_axis(
        "sum_axis",
        dst.len(),
        outer * inner,
        x.len(),
        outer,
        n,
        inner,
    );
    if n == 0 {
        dst.fill(0.0);
        return;
    }
    par_rows(dst, inner, x, n * inner, |_, d, s| {
        if inner == 1 {
            d[0] = sum_seq(s);
        } else {
            d.copy_from_slice(&s[..inner]);
            for row in s.chunks_exact(inner).skip(1) {
                map_seq::<true>(d, row, &|v| v);
            }
        }
    });
}

/// `dst[o, j, i] += c · g[o, i]` (backward of a sum or mean over an axis).
#[track_caller]
pub fn sum_axis_backward_acc(
    dst: &mut [f32],
    g: &[f32],
    c: f32,
    outer: usize,
    n: usize,
    inner: usize,
) {
    check_axis(
        "sum_axis_backward",
        g.len(),
        outer * inner,
        dst.len(),
        outer,
        n,
        inner,
    );
    if inner == 0 || n == 0 {
        return;
    }
    // Rows of `dst` are independent writes; split over `outer` by hand.
    let cv = f32x8::splat(c);
    let body = |d: &mut [f32], gr: &[f32]| {
        for row in d.chunks_exact_mut(inner) {
            map_seq::<true>(row, gr, &|v| v * cv);
        }
    };
    if dst.len() >= ELEMENTWISE_MIN && outer > 1 {
        dst.par_chunks_mut(n * inner)
            .zip(g.par_chunks(inner))
            .for_each(|(d, gr)| body(d, gr));
    } else {
        for (d, gr) in dst.chunks_mut(n * inner).zip(g.chunks(inner)) {
            body(d, gr);
        }
    }
}

/// `dst[o, i] = max_j x[o, j, i]` and, when given, `argmax[o, i]` = the first
/// `j` attaining it.
///
/// # Panics
/// If `n == 0` or the lengths do not match.
#[track_caller]
pub fn max_axis(
    dst: &mut [f32],
    mut argmax: Option<&mut [usize]>,
    x: &[f32],
    outer: usize,
    n: usize,
    inner: usize,
) {
    check_axis(
        "max_axis",
        dst.len(),
        outer * inner,
        x.len(),
        outer,
        n,
        inner,
    );
    assert!(n > 0, "max_axis: cannot take the max over an empty axis");
    if let Some(a) = &argmax {
        assert_eq!(a.len(), dst.len(), "max_axis: argmax buffer length");
    }
    for o in 0..outer {
        let xs = &x[o * n * inner..(o + 1) * n * inner];
        let d = &mut dst[o * inner..(o + 1) * inner];
        d.copy_from_slice(&xs[..inner]);
        if let Some(a) = argmax.as_deref_mut() {
            a[o * inner..(o + 1) * inner].fill(0);
        }
        for j in 1..n {
            let row = &xs[j * inner..(j + 1) * inner];
            for i in 0..inner {
                // Strict `>`: the first maximum wins (PyTorch's argmax rule).
                if row[i] > d[i] {
                    d[i] = row[i];
                    if let Some(a) = argmax.as_deref_mut() {
                        a[o * inner + i] = j;
                    }
                }
            }
        }
    }
}

/// `dst[o, argmax[o, i], i] += g[o, i]` (backward of [`max_axis`]).
#[track_caller]
pub fn max_axis_backward_acc(
    dst: &mut [f32],
    g: &[f32],
    argmax: &[usize],
    outer: usize,
    n: usize,
    inner: usize,
) {
    check_axis(
        "max_axis_backward",
        g.len(),
        outer * inner,
        dst.len(),
        outer,
        n,
        inner,
    );
    assert_eq!(argmax.len(), g.len(), "max_axis_backward: argmax length");
    for o in 0..outer {
        for i in 0..inner {
            let k = o * inner + i;
            dst[(o * n + argmax[k]) * inner + i] += g[k];
        }
    }
}

fn softmax_row(d: &mut [f32], x: &[f32]) {
    let m = f32x8::splat(max_seq(x));
    map_seq::<false>(d, x, &|v| exp8(v - m));
    let s = f32x8::splat(sum_seq(d));
    let mut d8 = d.chunks_exact_mut(8);
    for c in &mut d8 {
        c.copy_from_slice(&(f32x8::from(&c[..]) / s).to_array());
    }
    let s = s.to_array()[0];
    for v in d8.into_remainder() {
        *v /= s;
    }
}

fn log_softmax_row(d: &mut [f32], x: &[f32]) {
    let m = max_seq(x);
    let mv = f32x8::splat(m);
    // Σ e^{x − m}: exponentials go to `d` first so the padded tail lanes of
    // the driver never enter the sum.
    map_seq::<false>(d, x, &|v| exp8(v - mv));
    let lse = crate::elementwise::ln8(f32x8::splat(sum_seq(d))).to_array()[0];
    let (mv, lv) = (f32x8::splat(m), f32x8::splat(lse));
    map_seq::<false>(d, x, &|v| (v - mv) - lv);
}

fn softmax_backward_row(dx: &mut [f32], y: &[f32], g: &[f32]) {
    let s = f32x8::splat(dot_seq(g, y));
    zip_seq::<true>(dx, y, g, &|y, g| y * (g - s));
}

fn log_softmax_backward_row(dx: &mut [f32], y: &[f32], g: &[f32]) {
    let s = f32x8::splat(sum_seq(g));
    zip_seq::<true>(dx, y, g, &|y, g| g - exp8(y) * s);
}

/// Apply a row kernel along the axis of `[outer, n, inner]`: directly on
/// contiguous rows when `inner == 1`, else through a gathered column (so the
/// arithmetic, hence the bits, are the same for every axis).
fn along_axis<const K: usize, F>(
    op: &str,
    dst: &mut [f32],
    srcs: [&[f32]; K],
    outer: usize,
    n: usize,
    inner: usize,
    f: F,
) where
    F: Fn(&mut [f32], [&[f32]; K]) + Sync,
{
    for s in srcs {
        check_axis(op, dst.len(), outer * n * inner, s.len(), outer, n, inner);
    }
    if n == 0 || outer * inner == 0 {
        return;
    }
    if inner == 1 {
        let rows = |o: usize, d: &mut [f32]| {
            f(d, srcs.map(|s| &s[o * n..(o + 1) * n]));
        };
        if dst.len() >= ELEMENTWISE_MIN && outer > 1 {
            let min = (CHUNK / n).max(1);
            dst.par_chunks_mut(n)
                .enumerate()
                .with_min_len(min)
                .for_each(|(o, d)| rows(o, d));
        } else {
            for (o, d) in dst.chunks_mut(n).enumerate() {
                rows(o, d);
            }
        }
        return;
    }
    // Strided axis: rare in our models, kept simple and sequential.
    let mut cols = vec![0.0f32; n * (K + 1)];
    for o in 0..outer {
        for i in 0..inner {
            let at = |j: usize| (o * n + j) * inner + i;
            let (dcol, scols) = cols.split_at_mut(n);
            for (k, s) in srcs.iter().enumerate() {
                for j in 0..n {
                    scols[k * n + j] = s[at(j)];
                }
            }
            for j in 0..n {
                dcol[j] = dst[at(j)];
            }
            let mut rs = [&scols[..0]; K];
            for (k, r) in rs.iter_mut().enumerate() {
                *r = &scols[k * n..(k + 1) * n];
            }
            f(dcol, rs);
            for j in 0..n {
                dst[at(j)] = dcol[j];
            }
        }
    }
}

/// `dst = softmax(x)` along the axis of `[outer, n, inner]` (max-shifted).
#[track_caller]
pub fn softmax(dst: &mut [f32], x: &[f32], outer: usize, n: usize, inner: usize) {
    along_axis("softmax", dst, [x], outer, n, inner, |d, s| {
        softmax_row(d, s[0])
    });
}

/// `dst = x − max − ln Σ e^{x − max}` along the axis.
#[track_caller]
pub fn log_softmax(dst: &mut [f32], x: &[f32], outer: usize, n: usize, inner: usize) {
    along_axis("log_softmax", dst, [x], outer, n, inner, |d, s| {
        log_softmax_row(d, s[0])
    });
}

/// `dx += y ⊙ (g − Σ g⊙y)` with `y` the softmax output.
#[track_caller]
pub fn softmax_backward_acc(
    dx: &mut [f32],
    y: &[f32],
    g: &[f32],
    outer: usize,
    n: usize,
    inner: usize,
) {
    along_axis("softmax_backward", dx, [y, g], outer, n, inner, |d, s| {
        softmax_backward_row(d, s[0], s[1])
    });
}

/// `dx += g − e^y Σ g` with `y` the log-softmax output.
#[track_caller]
pub fn log_softmax_backward_acc(
    dx: &mut [f32],
    y: &[f32],
    g: &[f32],
    outer: usize,
    n: usize,
    inner: usize,
) {
    along_axis(
        "log_softmax_backward",
        dx,
        [y, g],
        outer,
        n,
        inner,
        |d, s| log_softmax_backward_row(d, s[0], s[1]),
    );
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn rnd(n: usize, seed: u64) -> Vec<f32> {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        (0..n).map(|_| rng.random_range(-2.0..2.0)).collect()
    }

    #[test]
    fn sum_matches_f64_and_is_bit_identical_across_thread_counts() {
        for n in [0, 5, 8, 100, CHUNK + 3, 200_003] {
            let x = rnd(n, n as u64);
            let want: f64 = x.iter().map(|&v| v as f64).sum();
            let run = |t: usize| {
                rayon::ThreadPoolBuilder::new()
                    .num_threads(t)
                    .build()
                    .expect("thread pool")
                    .install(|| sum(&x))
            };
            let (s1, s2) = (run(1), run(2));
            assert_eq!(s1.to_bits(), s2.to_bits(), "n = {n}");
            assert!(
                (s1 as f64 - want).abs() < 1e-5 * (n as f64).max(1.0),
                "n = {n}"
            );
        }
    }

    #[test]
    fn axis_kernels_are_bit_identical_across_thread_counts() {
        let (outer, n, inner) = (300, 257, 1);
        let x = rnd(outer * n * inner, 9);
        let run = |t: usize| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(t)
                .build()
                .expect("thread pool")
                .install(|| {
                    let mut s = vec![0.0; outer * inner];
                    sum_axis(&mut s, &x, outer, n, inner);
                    let mut y = vec![0.0; x.len()];
                    log_softmax(&mut y, &x, outer, n, inner);
                    (s, y)
                })
        };
        let (a, b) = (run(1), run(2));
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&a.0), bits(&b.0));
        assert_eq!(bits(&a.1), bits(&b.1));
    }

    #[test]
    fn axis_reductions_match_scalar_loops() {
        for (outer, n, inner) in [(2, 3, 4), (3, 17, 1), (1, 5, 7), (4, 1, 3), (70, 40, 30)] {
            let x = rnd(outer * n * inner, 3);
            let mut s = vec![0.0; outer * inner];
            sum_axis(&mut s, &x, outer, n, inner);
            let mut m = vec![0.0; outer * inner];
            let mut am = vec![0; outer * inner];
            max_axis(&mut m, Some(&mut am), &x, outer, n, inner);
            for o in 0..outer {
                for i in 0..inner {
                    let col: Vec<f32> = (0..n).map(|j| x[(o * n + j) * inner + i]).collect();
                    let want: f64 = col.iter().map(|&v| v as f64).sum();
                    assert!((s[o * inner + i] as f64 - want).abs() < 1e-5);
                    let (mut bj, mut bv) = (0, col[0]);
                    for (j, &v) in col.iter().enumerate() {
                        if v > bv {
                            (bj, bv) = (j, v);
                        }
                    }
                    assert_eq!((am[o * inner + i], m[o * inner + i]), (bj, bv));
                }
            }
            let g = rnd(outer * inner, 4);
            let mut dx = vec![1.0; x.len()];
            sum_axis_backward_acc(&mut dx, &g, 0.5, outer, n, inner);
            let mut dm = vec![0.0; x.len()];
            max_axis_backward_acc(&mut dm, &g, &am, outer, n, inner);
            for o in 0..outer {
                for j in 0..n {
                    for i in 0..inner {
                        let k = (o * n + j) * inner + i;
                        assert_eq!(dx[k], 1.0 + 0.5 * g[o * inner + i]);
                        let w = if am[o * inner + i] == j {
                            g[o * inner + i]
                        } else {
                            0.0
                        };
                        assert_eq!(dm[k], w);
                    }
                }
            }
        }
    }

    #[test]
    fn max_takes_the_first_of_ties() {
        let x = [1.0, 3.0, 3.0, 2.0];
        let (mut m, mut a) = ([0.0], [9]);
        max_axis(&mut m, Some(&mut a), &x, 1, 4, 1);
        assert_eq!((m[0], a[0]), (3.0, 1));
    }

    #[test]
    fn softmax_family_matches_f64_reference() {
        for (outer, n, inner) in [(3, 7, 1), (2, 19, 1), (2, 5, 3), (1, 1, 1)] {
            let mut x = rnd(outer * n * inner, 11);
            x[0] += 50.0; // large logits must not overflow
            let mut y = vec![0.0; x.len()];
            let mut ly = vec![0.0; x.len()];
            softmax(&mut y, &x, outer, n, inner);
            log_softmax(&mut ly, &x, outer, n, inner);
            let g = rnd(x.len(), 12);
            let mut dy = vec![0.0; x.len()];
            let mut dly = vec![0.0; x.len()];
            softmax_backward_acc(&mut dy, &y, &g, outer, n, inner);
            log_softmax_backward_acc(&mut dly, &ly, &g, outer, n, inner);
            for o in 0..outer {
                for i in 0..inner {
                    let at = |j: usize| (o * n + j) * inner + i;
                    let m = (0..n).map(|j| x[at(j)] as f64).fold(f64::MIN, f64::max);
                    let z: f64 = (0..n).map(|j| (x[at(j)] as f64 - m).exp()).sum();
                    let p: Vec<f64> = (0..n).map(|j| (x[at(j)] as f64 - m).exp() / z).collect();
                    let gp: f64 = (0..n).map(|j| g[at(j)] as f64 * p[j]).sum();
                    let gs: f64 = (0..n).map(|j| g[at(j)] as f64).sum();
                    for j in 0..n {
                        let lp = x[at(j)] as f64 - m - z.ln();
                        assert!((y[at(j)] as f64 - p[j]).abs() < 1e-6);
                        assert!((ly[at(j)] as f64 - lp).abs() < 1e-5 * lp.abs().max(1.0));
                        let want = p[j] * (g[at(j)] as f64 - gp);
                        assert!((dy[at(j)] as f64 - want).abs() < 1e-6);
                        let want = g[at(j)] as f64 - p[j] * gs;
                        assert!((dly[at(j)] as f64 - want).abs() < 1e-5);
                    }
                }
            }
        }
    }
}
