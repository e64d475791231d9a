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

use rayon::prelude::*;

#[inline]
fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// Pre-activation `j` of a row: `gi[j] (+ gh[j])`.
#[inline]
fn pre(gi: &[f32], gh: Option<&[f32]>, j: usize) -> f32 {
    gi[j] + gh.map_or(0.0, |g| g[j])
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
///
/// # Panics
/// If a buffer length disagrees with `[b, 4h]` / `[b, h]`.
#[allow(clippy::too_many_arguments)]
#[track_caller]
pub fn lstm_fwd(
    c_out: &mut [f32],
    h_out: &mut [f32],
    gi: &[f32],
    gh: Option<&[f32]>,
    c: &[f32],
    b: usize,
    h: usize,
) {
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
        for j in 0..h {
            let i = sigmoid(pre(gi, gh, j));
            let f = sigmoid(pre(gi, gh, h + j));
            let g = pre(gi, gh, 2 * h + j).tanh();
            let o = sigmoid(pre(gi, gh, 3 * h + j));
            let cn = f * c[j] + i * g;
            co[j] = cn;
            ho[j] = o * cn.tanh();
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
#[allow(clippy::too_many_arguments)]
#[track_caller]
pub fn lstm_bwd_c(
    dpre_ifg: &mut [f32],
    mut dc: Option<&mut [f32]>,
    gc: &[f32],
    gi: &[f32],
    gh: Option<&[f32]>,
    c: &[f32],
    b: usize,
    h: usize,
) {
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
            let i = sigmoid(pre(gi, gh, j));
            let f = sigmoid(pre(gi, gh, h + j));
            let g = pre(gi, gh, 2 * h + j).tanh();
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
#[allow(clippy::too_many_arguments)]
#[track_caller]
pub fn lstm_bwd_h(
    dpre_o: &mut [f32],
    mut dc_new: Option<&mut [f32]>,
    gh_out: &[f32],
    gi: &[f32],
    gh: Option<&[f32]>,
    c_new: &[f32],
    b: usize,
    h: usize,
) {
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
            let o = sigmoid(pre(gi, gh, 3 * h + j));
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

/// Backward of [`gru_fwd`] given `g = ∂L/∂h'` `[b, h]`.
///
/// Writes `dgi`, `dgh` `[b, 3h]` (replace): with `dn_pre = g(1−z)(1−n²)`,
/// `dz_pre = g(h−n)z(1−z)`, `dr_pre = dn_pre·gh_n·r(1−r)`:
/// `dgi = (dr_pre, dz_pre, dn_pre)`, `dgh = (dr_pre, dz_pre, dn_pre·r)`;
/// adds `g·z` into `dh` when given.
#[allow(clippy::too_many_arguments)]
#[track_caller]
pub fn gru_bwd(
    dgi: &mut [f32],
    dgh: &mut [f32],
    mut dh: Option<&mut [f32]>,
    g: &[f32],
    gi: &[f32],
    gh: &[f32],
    hs: &[f32],
    b: usize,
    h: usize,
) {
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
        lstm_fwd(&mut c1, &mut h1, &gi, Some(&gh), &c, b, h);
        let sum: Vec<f32> = gi.iter().zip(&gh).map(|(a, b)| a + b).collect();
        let (mut c2, mut h2) = (vec![0.0; b * h], vec![0.0; b * h]);
        lstm_fwd(&mut c2, &mut h2, &sum, None, &c, b, h);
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

    #[test]
    fn add_cols_hits_only_its_block() {
        let mut d = vec![0.0; 2 * 4];
        add_cols(&mut d, 4, 1, &[1.0, 2.0, 3.0, 4.0], 2);
        assert_eq!(d, [0.0, 1.0, 2.0, 0.0, 0.0, 3.0, 4.0, 0.0]);
    }
}
