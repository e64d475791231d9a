//! Loss and similarity kernels, forward and backward: softmax cross-entropy
//! with integer targets, MSE, the impatient hinge of Havrylov & Titov,
//! `−log(p[:, idx] + eps)`, row-wise L2 normalisation and cosine similarity.
//!
//! Every kernel works on row-major `[rows, cols]` slices. Backward kernels
//! *add* into their destination (the autodiff gradient slots accumulate).
//! Scalar losses accumulate in f64 in index order, so they are reproducible.
//! To add a loss: forward + backward pair here with `#[track_caller]` shape
//! asserts, a unit test at the bottom, then the tape op in
//! `autodiff/src/ops/loss.rs`.

/// Forward of `mean_n w_n · CE(z_n, t_n)` for logits `z` `[n, c]`.
///
/// Writes the per-row log-sum-exp into `lse` (saved for backward) and returns
/// the loss. Stable: `lse = m + ln Σ exp(z − m)` with `m` the row maximum.
///
/// # Panics
/// If a length disagrees with `[n, c]` or a target is `>= c`.
#[track_caller]
pub fn cross_entropy_fwd(
    lse: &mut [f32],
    logits: &[f32],
    n: usize,
    c: usize,
    targets: &[usize],
    weights: Option<&[f32]>,
) -> f32 {
    check_ce("cross_entropy", logits, n, c, targets, weights);
    assert_eq!(lse.len(), n, "cross_entropy: lse buffer for {n} rows");
    let mut total = 0.0f64;
    for (r, (row, l)) in logits.chunks_exact(c).zip(lse.iter_mut()).enumerate() {
        *l = log_sum_exp(row);
        let w = weights.map_or(1.0, |w| w[r]);
        total += w as f64 * (*l - row[targets[r]]) as f64;
    }
    (total / n.max(1) as f64) as f32
}

/// Backward of [`cross_entropy_fwd`]: `dz[r] += g·w_r/n · (softmax(z_r) − onehot(t_r))`.
#[track_caller]
pub fn cross_entropy_bwd(
    dz: &mut [f32],
    g: f32,
    logits: &[f32],
    lse: &[f32],
    c: usize,
    targets: &[usize],
    weights: Option<&[f32]>,
) {
    let n = lse.len();
    check_ce("cross_entropy backward", logits, n, c, targets, weights);
    assert_eq!(dz.len(), n * c, "cross_entropy backward: gradient buffer");
    let scale = g / n.max(1) as f32;
    for (r, (d, row)) in dz
        .chunks_exact_mut(c)
        .zip(logits.chunks_exact(c))
        .enumerate()
    {
        let s = scale * weights.map_or(1.0, |w| w[r]);
        for (dj, &zj) in d.iter_mut().zip(row) {
            *dj += s * (zj - lse[r]).exp();
        }
        d[targets[r]] -= s;
    }
}

#[track_caller]
fn check_ce(op: &str, logits: &[f32], n: usize, c: usize, t: &[usize], w: Option<&[f32]>) {
    assert_eq!(
        logits.len(),
        n * c,
        "{op}: logits have {} elements, [{n}, {c}] expected",
        logits.len()
    );
    assert_eq!(t.len(), n, "{op}: {} targets for {n} rows", t.len());
    if let Some(w) = w {
        assert_eq!(w.len(), n, "{op}: {} weights for {n} rows", w.len());
    }
    if let Some((r, &bad)) = t.iter().enumerate().find(|(_, &x)| x >= c) {
        panic!("{op}: target {bad} of row {r} out of range for {c} classes");
    }
}

/// `ln Σ exp(x)`, shifted by the maximum so no term overflows.
pub fn log_sum_exp(x: &[f32]) -> f32 {
    let m = x.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    if m == f32::NEG_INFINITY {
        return m;
    }
    let s: f32 = x.iter().map(|&v| (v - m).exp()).sum();
    m + s.ln()
}

/// `mean((a − b)²)`, accumulated in f64.
#[track_caller]
pub fn mse_fwd(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len(), "mse: {} vs {} elements", a.len(), b.len());
    let s: f64 = a
        .iter()
        .zip(b)
        .map(|(&x, &y)| ((x - y) as f64).powi(2))
        .sum();
    (s / a.len().max(1) as f64) as f32
}

/// Backward of [`mse_fwd`]: `da += 2g(a−b)/n`, `db −= 2g(a−b)/n` (each optional).
#[track_caller]
pub fn mse_bwd(da: Option<&mut [f32]>, db: Option<&mut [f32]>, g: f32, a: &[f32], b: &[f32]) {
    assert_eq!(a.len(), b.len(), "mse backward: {} vs {}", a.len(), b.len());
    let k = 2.0 * g / a.len().max(1) as f32;
    if let Some(da) = da {
        for ((d, &x), &y) in da.iter_mut().zip(a).zip(b) {
            *d += k * (x - y);
        }
    }
    if let Some(db) = db {
        for ((d, &x), &y) in db.iter_mut().zip(a).zip(b) {
            *d -= k * (x - y);
        }
    }
}

/// Impatient hinge: `out[b, l] = Σ_{j≠τ_b} max(0, 1 − s[b,l,τ_b] + s[b,l,j])`
/// for scores `[bsz, len, k]` (Havrylov & Titov; spec §5.3).
///
/// # Panics
/// If lengths disagree or a target is `>= k`.
#[track_caller]
pub fn hinge_fwd(out: &mut [f32], s: &[f32], bsz: usize, len: usize, k: usize, target: &[usize]) {
    check_hinge("hinge_impatient", s, bsz, len, k, target);
    assert_eq!(out.len(), bsz * len, "hinge_impatient: output buffer");
    for (r, (o, row)) in out.iter_mut().zip(s.chunks_exact(k)).enumerate() {
        let t = target[r / len];
        let st = row[t];
        *o = row
            .iter()
            .enumerate()
            .filter(|&(j, _)| j != t)
            .map(|(_, &sj)| (1.0 - st + sj).max(0.0))
            .sum();
    }
}

/// Backward of [`hinge_fwd`]: every active margin adds `g` to `ds_j` and
/// subtracts it from `ds_τ` (subgradient 0 exactly at the kink).
#[track_caller]
pub fn hinge_bwd(ds: &mut [f32], g: &[f32], s: &[f32], len: usize, k: usize, target: &[usize]) {
    let bsz = target.len();
    check_hinge("hinge_impatient backward", s, bsz, len, k, target);
    assert_eq!(
        ds.len(),
        s.len(),
        "hinge_impatient backward: gradient buffer"
    );
    for (r, (d, row)) in ds.chunks_exact_mut(k).zip(s.chunks_exact(k)).enumerate() {
        let (t, gv) = (target[r / len], g[r]);
        let st = row[t];
        for j in (0..k).filter(|&j| j != t) {
            if 1.0 - st + row[j] > 0.0 {
                d[j] += gv;
                d[t] -= gv;
            }
        }
    }
}

#[track_caller]
fn check_hinge(op: &str, s: &[f32], bsz: usize, len: usize, k: usize, t: &[usize]) {
    assert_eq!(
        s.len(),
        bsz * len * k,
        "{op}: scores have {} elements, [{bsz}, {len}, {k}] expected",
        s.len()
    );
    assert_eq!(t.len(), bsz, "{op}: {} targets for batch {bsz}", t.len());
    if let Some((b, &bad)) = t.iter().enumerate().find(|(_, &x)| x >= k) {
        panic!("{op}: target {bad} of item {b} out of range for {k} candidates");
    }
}

/// `out[r] = −ln(p[r, idx] + eps)` for `p` `[rows, c]`.
#[track_caller]
pub fn neg_log_prob_at_fwd(out: &mut [f32], p: &[f32], c: usize, idx: usize, eps: f32) {
    assert!(
        idx < c,
        "neg_log_prob_at: index {idx} out of range for {c} columns"
    );
    assert_eq!(
        p.len(),
        out.len() * c,
        "neg_log_prob_at: p vs output buffer"
    );
    for (o, row) in out.iter_mut().zip(p.chunks_exact(c)) {
        *o = -(row[idx] + eps).ln();
    }
}

/// Backward of [`neg_log_prob_at_fwd`]: `dp[r, idx] −= g[r] / (p[r, idx] + eps)`.
#[track_caller]
pub fn neg_log_prob_at_bwd(dp: &mut [f32], g: &[f32], p: &[f32], c: usize, idx: usize, eps: f32) {
    assert_eq!(
        dp.len(),
        p.len(),
        "neg_log_prob_at backward: gradient buffer"
    );
    assert_eq!(p.len(), g.len() * c, "neg_log_prob_at backward: p vs g");
    for ((d, row), &gv) in dp.chunks_exact_mut(c).zip(p.chunks_exact(c)).zip(g) {
        d[idx] -= gv / (row[idx] + eps);
    }
}

/// Floor of the norm in [`l2_normalize_fwd`] (PyTorch's `F.normalize` default).
pub const NORMALIZE_EPS: f32 = 1e-12;
/// Floor of each norm in [`cosine_fwd`] (PyTorch's `cosine_similarity` default).
pub const COSINE_EPS: f32 = 1e-8;

/// Euclidean norm of every row of `[rows, d]` (f64 accumulation).
pub fn row_norms(out: &mut [f32], x: &[f32], d: usize) {
    for (o, row) in out.iter_mut().zip(x.chunks_exact(d)) {
        *o = row.iter().map(|&v| v as f64 * v as f64).sum::<f64>().sqrt() as f32;
    }
}

/// `y[r] = x[r] / max(‖x[r]‖, 1e-12)`; `norms[r] = ‖x[r]‖` (saved for backward).
#[track_caller]
pub fn l2_normalize_fwd(y: &mut [f32], norms: &mut [f32], x: &[f32], d: usize) {
    assert_eq!(y.len(), x.len(), "l2_normalize: output buffer");
    assert_eq!(norms.len() * d, x.len(), "l2_normalize: norms buffer");
    row_norms(norms, x, d);
    for ((yr, xr), &n) in y.chunks_exact_mut(d).zip(x.chunks_exact(d)).zip(&*norms) {
        let inv = 1.0 / n.max(NORMALIZE_EPS);
        for (a, &b) in yr.iter_mut().zip(xr) {
            *a = b * inv;
        }
    }
}

/// Backward of [`l2_normalize_fwd`]: `dx += (g − y⟨y, g⟩)/‖x‖`, or `g/1e-12`
/// on rows whose norm is below the floor (there y = x/1e-12 is linear).
#[track_caller]
pub fn l2_normalize_bwd(dx: &mut [f32], g: &[f32], y: &[f32], norms: &[f32], d: usize) {
    assert!(
        dx.len() == g.len() && g.len() == y.len() && y.len() == norms.len() * d,
        "l2_normalize backward: buffer lengths disagree"
    );
    let rows = dx.chunks_exact_mut(d).zip(g.chunks_exact(d));
    for (((dr, gr), yr), &n) in rows.zip(y.chunks_exact(d)).zip(norms) {
        let (proj, inv) = if n > NORMALIZE_EPS {
            (dot(yr, gr), 1.0 / n)
        } else {
            (0.0, 1.0 / NORMALIZE_EPS)
        };
        for ((a, &gv), &yv) in dr.iter_mut().zip(gr).zip(yr) {
            *a += (gv - yv * proj) * inv;
        }
    }
}

/// Row-wise cosine `out[r] = ⟨a_r, b_r⟩ / (max(‖a_r‖, 1e-8) · max(‖b_r‖, 1e-8))`;
/// the norms go to `na`, `nb` (saved for backward).
#[track_caller]
pub fn cosine_fwd(out: &mut [f32], na: &mut [f32], nb: &mut [f32], a: &[f32], b: &[f32], d: usize) {
    assert!(
        a.len() == b.len() && a.len() == out.len() * d && na.len() == out.len(),
        "cosine_similarity: buffer lengths disagree"
    );
    assert_eq!(nb.len(), out.len(), "cosine_similarity: norm buffer");
    row_norms(na, a, d);
    row_norms(nb, b, d);
    for (r, o) in out.iter_mut().enumerate() {
        let (ar, br) = (&a[r * d..(r + 1) * d], &b[r * d..(r + 1) * d]);
        *o = dot(ar, br) / (na[r].max(COSINE_EPS) * nb[r].max(COSINE_EPS));
    }
}

/// Backward of [`cosine_fwd`] for one side: with `x` the side being
/// differentiated and `y` the other (rows of `d = x.len() / g.len()`),
/// `dx += g (y/(n'_x n'_y) − [n_x > eps] cos·x/n'_x²)`.
#[track_caller]
pub fn cosine_bwd_side(
    dx: &mut [f32],
    g: &[f32],
    cos: &[f32],
    x: &[f32],
    y: &[f32],
    nx: &[f32],
    ny: &[f32],
) {
    let d = x.len().checked_div(g.len()).unwrap_or(0);
    assert!(
        dx.len() == x.len() && x.len() == y.len() && x.len() == g.len() * d,
        "cosine_similarity backward: buffer lengths disagree"
    );
    for r in 0..g.len() {
        let (px, py) = (nx[r].max(COSINE_EPS), ny[r].max(COSINE_EPS));
        let ky = g[r] / (px * py);
        let kx = if nx[r] > COSINE_EPS {
            g[r] * cos[r] / (px * px)
        } else {
            0.0
        };
        let span = r * d..(r + 1) * d;
        let rows = dx[span.clone()].iter_mut().zip(&x[span.clone()]);
        for ((a, &xv), &yv) in rows.zip(&y[span]) {
            *a += ky * yv - kx * xv;
        }
    }
}

fn dot(a: &[f32], b: &[f32]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(&x, &y)| x as f64 * y as f64)
        .sum::<f64>() as f32
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cross_entropy_matches_naive_and_is_stable() {
        let z = [1.0, 2.0, 3.0, 1000.0, 0.0, -1000.0];
        let mut lse = [0.0; 2];
        let loss = cross_entropy_fwd(&mut lse, &z, 2, 3, &[0, 0], Some(&[1.0, 3.0]));
        let ce0 = (1f32.exp() + 2f32.exp() + 3f32.exp()).ln() - 1.0;
        // Row 1: lse = 1000 + ln(1 + e^-1000 + e^-2000) = 1000, CE = 0.
        assert!((loss - ce0 / 2.0).abs() < 1e-6, "{loss} vs {}", ce0 / 2.0);
        assert!(loss.is_finite());
        let mut dz = [0.0; 6];
        cross_entropy_bwd(&mut dz, 1.0, &z, &lse, 3, &[0, 0], Some(&[1.0, 3.0]));
        // Gradient rows sum to zero (softmax minus one-hot).
        assert!((dz[0] + dz[1] + dz[2]).abs() < 1e-6);
        assert!(dz[3].abs() < 1e-6 && dz[5].abs() < 1e-6);
    }

    #[test]
    fn hinge_counts_only_active_margins() {
        // One item, one position, target 1: margins 1−2+0 = −1 (off), 1−2+1.5 = 0.5.
        let s = [0.0, 2.0, 1.5];
        let mut out = [0.0];
        hinge_fwd(&mut out, &s, 1, 1, 3, &[1]);
        assert_eq!(out[0], 0.5);
        let mut ds = [0.0; 3];
        hinge_bwd(&mut ds, &[2.0], &s, 1, 3, &[1]);
        assert_eq!(ds, [0.0, -2.0, 2.0]);
    }

    #[test]
    fn normalize_and_cosine_agree() {
        let a = [3.0, 4.0, 0.0, 0.0];
        let b = [6.0, 8.0, 1.0, 0.0];
        let (mut y, mut n) = ([0.0; 4], [0.0; 2]);
        l2_normalize_fwd(&mut y, &mut n, &a, 2);
        assert_eq!(n, [5.0, 0.0]);
        assert_eq!(&y[..2], &[0.6, 0.8]);
        assert_eq!(&y[2..], &[0.0, 0.0]);
        let (mut c, mut na, mut nb) = ([0.0; 2], [0.0; 2], [0.0; 2]);
        cosine_fwd(&mut c, &mut na, &mut nb, &a, &b, 2);
        assert!((c[0] - 1.0).abs() < 1e-6);
        assert_eq!(c[1], 0.0);
    }
}
