//! Ops that take randomness as an input, so each op is a pure function of
//! its arguments (STYLE §7): the straight-through Gumbel-softmax (noise passed
//! in as a tensor, temperature a `Var` so it can be learned, spec §4.3), its
//! soft relaxation (same backward; what the ST gradient is checked against) and
//! inverted dropout (RNG passed in). Also the noise sampler [`gumbel_noise`]
//! and the eval/greedy path [`Tape::argmax_one_hot`].
//!
//! Context too big for the op (the tempered logits, the dropout mask) is kept
//! in a constant node on the tape, so its buffer is pooled like any other and
//! is only created when a gradient is wanted. To add an op: a variant here, a
//! `Tape` method, an arm in [`backward`], and a check with fixed randomness in
//! `tests/suite/gradcheck_random.rs`.

use crate::backward::BackwardCtx;
use crate::tape::{Op, Tape, Var};
use rand::Rng;
use tensor::Tensor;

/// Recorded ops of this family.
#[derive(Debug, Clone)]
pub enum RandomOp {
    /// Backward of `softmax(z)` with `z = (logits + G)/tau` saved in the
    /// constant node `z`; the forward was the hard one-hot (`hard`, the
    /// straight-through estimator) or the soft sample itself.
    GumbelSoftmax {
        logits: Var,
        tau: Var,
        z: Var,
        hard: bool,
    },
    /// `y = x ⊙ mask`, mask entries `0` or `1/(1 − p)` in the constant node `mask`.
    Dropout { x: Var, mask: Var },
}

/// Gumbel(0, 1) noise `G = −log(−log u)`, `u ~ U[1e-6, 0.999)` (spec §4.5).
pub fn gumbel_noise<R: Rng + ?Sized>(shape: &[usize], rng: &mut R) -> Tensor {
    let mut t = Tensor::uniform(shape, 1e-6, 0.999, rng);
    for v in t.data_mut() {
        *v = -(-v.ln()).ln();
    }
    t
}

/// `out = softmax(z)` for one row, shifted by the maximum.
fn softmax_row(out: &mut [f32], z: &[f32]) {
    let m = z.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let mut sum = 0.0f32;
    for (o, &v) in out.iter_mut().zip(z) {
        *o = (v - m).exp();
        sum += *o;
    }
    for o in out.iter_mut() {
        *o /= sum;
    }
}

use tensor::reduce::argmax;

impl Tape {
    /// Straight-through Gumbel-softmax: logits `[N, C]`, fixed Gumbel noise
    /// `[N, C]` (see [`gumbel_noise`]), temperature `tau` `[N, 1]` (> 0) → `[N, C]`.
    ///
    /// Forward: `onehot(argmax((logits + G)/tau))` (first maximum on ties).
    /// Backward: the gradient of the soft sample (see [`Tape::gumbel_softmax`]).
    ///
    /// # Panics
    /// If shapes disagree or a temperature is not finite and positive.
    #[track_caller]
    pub fn gumbel_softmax_st(&mut self, logits: Var, noise: &Tensor, tau: Var) -> Var {
        self.gumbel_impl(logits, noise, tau, true)
    }

    /// Soft Gumbel-softmax sample `s = softmax(z)`, `z = (logits + G)/tau`, with
    /// the shapes of [`Tape::gumbel_softmax_st`].
    ///
    /// Derivative: with `dz = s ⊙ (g − ⟨s, g⟩)`, `∂/∂logits = dz/tau` and
    /// `∂/∂tau = −Σ_c dz_c z_c / tau` (per row).
    #[track_caller]
    pub fn gumbel_softmax(&mut self, logits: Var, noise: &Tensor, tau: Var) -> Var {
        self.gumbel_impl(logits, noise, tau, false)
    }

    #[track_caller]
    fn gumbel_impl(&mut self, logits: Var, noise: &Tensor, tau: Var, hard: bool) -> Var {
        let op_name = if hard {
            "gumbel_softmax_st"
        } else {
            "gumbel_softmax"
        };
        let sl = self.shape(logits).to_vec();
        assert_eq!(sl.len(), 2, "{op_name}: logits must be [N, C], got {sl:?}");
        assert_eq!(
            noise.shape(),
            &sl[..],
            "{op_name}: noise {:?} differs from logits {sl:?}",
            noise.shape()
        );
        assert_eq!(
            self.shape(tau),
            &[sl[0], 1],
            "{op_name}: tau {:?} for logits {sl:?} (need [N, 1])",
            self.shape(tau)
        );
        let c = sl[1].max(1);
        let mut z = self.alloc(&sl);
        {
            let (lv, tv) = (self.value(logits).data(), self.value(tau).data());
            let rows = z.data_mut().chunks_exact_mut(c);
            for (r, zr) in rows.enumerate() {
                let t = tv[r];
                assert!(
                    t.is_finite() && t > 0.0,
                    "{op_name}: temperature {t} of row {r} is not positive"
                );
                let span = r * c..(r + 1) * c;
                for ((zj, &l), &g) in zr
                    .iter_mut()
                    .zip(&lv[span.clone()])
                    .zip(&noise.data()[span])
                {
                    *zj = (l + g) / t;
                }
            }
        }
        let mut out = self.alloc_zeroed(&sl);
        for (o, zr) in out
            .data_mut()
            .chunks_exact_mut(c)
            .zip(z.data().chunks_exact(c))
        {
            if hard {
                o[argmax(zr)] = 1.0;
            } else {
                softmax_row(o, zr);
            }
        }
        if !self.any_requires_grad(&[logits, tau]) {
            self.pool.put(z.into_vec());
            return self.push(out, Op::Leaf, &[]);
        }
        let z = self.input(z);
        let op = RandomOp::GumbelSoftmax {
            logits,
            tau,
            z,
            hard,
        };
        self.push(out, Op::Random(op), &[logits, tau])
    }

    /// `onehot(argmax(x))` per row of `x` `[N, C]`, a constant (no gradient):
    /// the greedy/eval message path of spec §4.3.
    ///
    /// # Panics
    /// If `x` is not 2-d.
    #[track_caller]
    pub fn argmax_one_hot(&mut self, x: Var) -> Var {
        let s = self.shape(x).to_vec();
        assert_eq!(s.len(), 2, "argmax_one_hot: x must be [N, C], got {s:?}");
        let c = s[1].max(1);
        let mut out = self.alloc_zeroed(&s);
        let xv = self.value(x).data();
        for (o, row) in out.data_mut().chunks_exact_mut(c).zip(xv.chunks_exact(c)) {
            o[argmax(row)] = 1.0;
        }
        self.input(out)
    }

    /// Inverted dropout: in train mode each element is zeroed with probability
    /// `p` and kept ones are scaled by `1/(1 − p)`; identity (the same `Var`) in
    /// eval mode or when `p == 0`. One draw from `rng` per element in train mode.
    ///
    /// Derivative: `∂/∂x = g ⊙ mask`.
    ///
    /// # Panics
    /// If `p` is not in `[0, 1]`.
    #[track_caller]
    pub fn dropout(&mut self, x: Var, p: f32, train: bool, rng: &mut impl Rng) -> Var {
        assert!(
            (0.0..=1.0).contains(&p),
            "dropout: p = {p} is not in [0, 1]"
        );
        if !train || p == 0.0 {
            return x;
        }
        let keep = if p < 1.0 { 1.0 / (1.0 - p) } else { 0.0 };
        let shape = self.shape(x).to_vec();
        let mut mask = self.alloc(&shape);
        for m in mask.data_mut() {
            *m = if rng.random::<f32>() >= p { keep } else { 0.0 };
        }
        let mut out = self.alloc_copy(x);
        for (o, &m) in out.data_mut().iter_mut().zip(mask.data()) {
            *o *= m;
        }
        if !self.any_requires_grad(&[x]) {
            self.pool.put(mask.into_vec());
            return self.push(out, Op::Leaf, &[]);
        }
        let mask = self.input(mask);
        self.push(out, Op::Random(RandomOp::Dropout { x, mask }), &[x])
    }
}

pub(crate) fn backward(ctx: &mut BackwardCtx, _out: Var, op: &RandomOp, g: &Tensor) {
    match *op {
        // The hard forward only changes the value; both use the soft gradient.
        RandomOp::GumbelSoftmax { logits, tau, z, .. } => backward_gumbel(ctx, g, logits, tau, z),
        RandomOp::Dropout { x, mask } => {
            let m = ctx.value(mask).data();
            if let Some(dx) = ctx.grad_mut(x) {
                for ((d, &gv), &mv) in dx.iter_mut().zip(g.data()).zip(m) {
                    *d += gv * mv;
                }
            }
        }
    }
}

fn backward_gumbel(ctx: &mut BackwardCtx, g: &Tensor, logits: Var, tau: Var, z: Var) {
    let (zt, tv) = (ctx.value(z), ctx.value(tau).data());
    let c = zt.shape()[1].max(1);
    // dz = s ⊙ (g − ⟨s, g⟩) with s = softmax(z) recomputed row by row.
    let mut dz = ctx.alloc(zt.shape());
    let rows = dz
        .data_mut()
        .chunks_exact_mut(c)
        .zip(zt.data().chunks_exact(c));
    for ((d, zr), gr) in rows.zip(g.data().chunks_exact(c)) {
        softmax_row(d, zr);
        let sg: f32 = d.iter().zip(gr).map(|(&s, &gj)| s * gj).sum();
        for (dj, &gj) in d.iter_mut().zip(gr) {
            *dj *= gj - sg;
        }
    }
    if let Some(dl) = ctx.grad_mut(logits) {
        for ((a, &dj), r) in dl.iter_mut().zip(dz.data()).zip(0..) {
            *a += dj / tv[r / c];
        }
    }
    if let Some(dt) = ctx.grad_mut(tau) {
        for (r, (dr, zr)) in dz
            .data()
            .chunks_exact(c)
            .zip(zt.data().chunks_exact(c))
            .enumerate()
        {
            let s: f32 = dr.iter().zip(zr).map(|(&d, &zj)| d * zj).sum();
            dt[r] -= s / tv[r];
        }
    }
    ctx.recycle(dz);
}
