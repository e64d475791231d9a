//! Losses and similarity ops: cross-entropy (fused log-softmax + NLL, integer
//! targets, optional per-row weights), MSE, the impatient hinge (spec §5.3),
//! `−log(p[:, idx] + eps)` (the lazy speaker's one-hot KL, §5.5), row-wise
//! L2 normalisation and cosine similarity (§4.3, §5.6).
//!
//! Kernels live in `tensor::loss`. Small per-row context (log-sum-exp, norms,
//! targets) is saved in the op; targets and weights are copied only when a
//! gradient is wanted (the tape drops the op otherwise). To add a
//! loss: kernels there, a variant here, a `Tape` method, an arm in
//! [`backward`], and a check in `tests/suite/gradcheck_loss.rs`.

use crate::backward::BackwardCtx;
use crate::tape::{Op, Tape, Var};
use tensor::loss as k;
use tensor::Tensor;

/// Recorded ops of this family.
#[derive(Debug, Clone)]
pub enum LossOp {
    /// Scalar `mean_n w_n CE_n`; `lse` is the per-row log-sum-exp.
    CrossEntropy {
        logits: Var,
        targets: Vec<usize>,
        weights: Option<Vec<f32>>,
        lse: Vec<f32>,
    },
    /// Scalar `mean((a − b)²)`.
    Mse { a: Var, b: Var },
    /// `[B, L]` impatient hinge over scores `[B, L, K]`.
    Hinge { scores: Var, target: Vec<usize> },
    /// `[N]` `−log(p[:, idx] + eps)`.
    NegLogProbAt { p: Var, idx: usize, eps: f32 },
    /// Rows divided by `max(‖x‖, 1e-12)`; `norms` = ‖x‖ per row.
    L2Normalize { x: Var, norms: Vec<f32> },
    /// `[N]` row-wise cosine; `na`, `nb` the row norms.
    Cosine {
        a: Var,
        b: Var,
        na: Vec<f32>,
        nb: Vec<f32>,
    },
}

/// `(rows, cols)` of a 2-d node, or a panic naming the op.
#[track_caller]
fn dims2(op: &str, what: &str, shape: &[usize]) -> (usize, usize) {
    assert_eq!(shape.len(), 2, "{op}: {what} must be [N, C], got {shape:?}");
    (shape[0], shape[1])
}

impl Tape {
    /// Softmax cross-entropy `mean_n w_n (logsumexp(z_n) − z_{n,t_n})` → scalar
    /// (`[]`) for logits `[N, C]`, `targets` of length N and optional weights
    /// of length N (the mean divides by N, as spec §5.2's `mean_b w_b CE`).
    ///
    /// Derivative: `∂/∂z_n = g·w_n/N · (softmax(z_n) − onehot(t_n))`.
    ///
    /// # Panics
    /// If logits are not 2-d, lengths differ from N, or a target is `>= C`.
    #[track_caller]
    pub fn cross_entropy(
        &mut self,
        logits: Var,
        targets: &[usize],
        weights: Option<&[f32]>,
    ) -> Var {
        let (n, c) = dims2("cross_entropy", "logits", self.shape(logits));
        let mut lse = vec![0.0; n];
        let loss =
            k::cross_entropy_fwd(&mut lse, self.value(logits).data(), n, c, targets, weights);
        let mut out = self.alloc(&[]);
        out.data_mut()[0] = loss;
        let keep = self.any_requires_grad(&[logits]);
        let op = LossOp::CrossEntropy {
            logits,
            targets: if keep { targets.to_vec() } else { vec![] },
            weights: weights.filter(|_| keep).map(<[f32]>::to_vec),
            lse,
        };
        self.push(out, Op::Loss(op), &[logits])
    }

    /// Mean squared difference `mean((a − b)²)` → scalar; `a`, `b` same shape.
    ///
    /// Derivative: `∂/∂a = 2g(a − b)/n = −∂/∂b`.
    ///
    /// # Panics
    /// If the shapes differ.
    #[track_caller]
    pub fn mse(&mut self, a: Var, b: Var) -> Var {
        assert_eq!(
            self.shape(a),
            self.shape(b),
            "mse: shapes {:?} and {:?} differ",
            self.shape(a),
            self.shape(b)
        );
        let mut out = self.alloc(&[]);
        out.data_mut()[0] = k::mse_fwd(self.value(a).data(), self.value(b).data());
        self.push(out, Op::Loss(LossOp::Mse { a, b }), &[a, b])
    }

    /// Impatient hinge (Havrylov & Titov, spec §5.3) over per-position scores
    /// `[B, L, K]` with one target per item (`target.len() == B`):
    /// `H[b, l] = Σ_{j≠τ_b} max(0, 1 − s[b,l,τ_b] + s[b,l,j])` → `[B, L]`.
    ///
    /// Derivative: each active margin gives `+g` to `s_j` and `−g` to `s_τ`.
    ///
    /// # Panics
    /// If scores are not 3-d, `target.len() != B` or a target is `>= K`.
    #[track_caller]
    pub fn hinge_impatient(&mut self, scores: Var, target: &[usize]) -> Var {
        let s = self.shape(scores).to_vec();
        assert_eq!(
            s.len(),
            3,
            "hinge_impatient: scores must be [B, L, K], got {s:?}"
        );
        let (b, l, kk) = (s[0], s[1], s[2]);
        let mut out = self.alloc(&[b, l]);
        k::hinge_fwd(out.data_mut(), self.value(scores).data(), b, l, kk, target);
        let keep = self.any_requires_grad(&[scores]);
        let op = LossOp::Hinge {
            scores,
            target: if keep { target.to_vec() } else { vec![] },
        };
        self.push(out, Op::Loss(op), &[scores])
    }

    /// `−log(p[:, idx] + eps)` → `[N]` for probabilities `p` `[N, C]`: the
    /// lazy speaker's `KL(onehot_idx ‖ p)` (spec §5.5, idx = EoS).
    ///
    /// Derivative: `∂/∂p[n, idx] = −g_n / (p[n, idx] + eps)`, zero elsewhere.
    ///
    /// # Panics
    /// If `p` is not 2-d or `idx >= C`.
    #[track_caller]
    pub fn neg_log_prob_at(&mut self, p: Var, idx: usize, eps: f32) -> Var {
        let (n, c) = dims2("neg_log_prob_at", "p", self.shape(p));
        let mut out = self.alloc(&[n]);
        k::neg_log_prob_at_fwd(out.data_mut(), self.value(p).data(), c, idx, eps);
        self.push(out, Op::Loss(LossOp::NegLogProbAt { p, idx, eps }), &[p])
    }

    /// Rows of `x` `[N, D]` divided by `max(‖x_n‖, 1e-12)` (PyTorch's `F.normalize`).
    ///
    /// Derivative: `∂/∂x_n = (g − y⟨y, g⟩)/‖x_n‖` (or `g/1e-12` below the floor).
    ///
    /// # Panics
    /// If `x` is not 2-d.
    #[track_caller]
    pub fn l2_normalize(&mut self, x: Var) -> Var {
        let (n, d) = dims2("l2_normalize", "x", self.shape(x));
        let mut out = self.alloc(&[n, d]);
        let mut norms = vec![0.0; n];
        k::l2_normalize_fwd(out.data_mut(), &mut norms, self.value(x).data(), d);
        self.push(out, Op::Loss(LossOp::L2Normalize { x, norms }), &[x])
    }

    /// Row-wise cosine similarity of `a`, `b` `[N, D]` → `[N]`:
    /// `⟨a_n, b_n⟩ / (max(‖a_n‖, 1e-8) · max(‖b_n‖, 1e-8))` (PyTorch's definition).
    ///
    /// Derivative: `∂/∂a_n = g (b_n/(‖a_n‖‖b_n‖) − cos·a_n/‖a_n‖²)`, symmetric in b.
    ///
    /// # Panics
    /// If the shapes differ or are not 2-d.
    #[track_caller]
    pub fn cosine_similarity(&mut self, a: Var, b: Var) -> Var {
        let (n, d) = dims2("cosine_similarity", "a", self.shape(a));
        assert_eq!(
            self.shape(a),
            self.shape(b),
            "cosine_similarity: shapes {:?} and {:?} differ",
            self.shape(a),
            self.shape(b)
        );
        let mut out = self.alloc(&[n]);
        let (mut na, mut nb) = (vec![0.0; n], vec![0.0; n]);
        let (av, bv) = (self.value(a).data(), self.value(b).data());
        k::cosine_fwd(out.data_mut(), &mut na, &mut nb, av, bv, d);
        self.push(out, Op::Loss(LossOp::Cosine { a, b, na, nb }), &[a, b])
    }
}

pub(crate) fn backward(ctx: &mut BackwardCtx, out: Var, op: &LossOp, g: &Tensor) {
    match op {
        LossOp::CrossEntropy {
            logits,
            targets,
            weights,
            lse,
        } => {
            let z = ctx.value(*logits);
            let c = z.shape()[1];
            if let Some(dz) = ctx.grad_mut(*logits) {
                k::cross_entropy_bwd(dz, g.item(), z.data(), lse, c, targets, weights.as_deref());
            }
        }
        LossOp::Mse { a, b } => backward_mse(ctx, *a, *b, g.item()),
        LossOp::Hinge { scores, target } => {
            let s = ctx.value(*scores);
            let (l, kk) = (s.shape()[1], s.shape()[2]);
            if let Some(ds) = ctx.grad_mut(*scores) {
                k::hinge_bwd(ds, g.data(), s.data(), l, kk, target);
            }
        }
        LossOp::NegLogProbAt { p, idx, eps } => {
            let pv = ctx.value(*p);
            let c = pv.shape()[1];
            if let Some(dp) = ctx.grad_mut(*p) {
                k::neg_log_prob_at_bwd(dp, g.data(), pv.data(), c, *idx, *eps);
            }
        }
        LossOp::L2Normalize { x, norms } => {
            let y = ctx.value(out);
            let d = y.shape()[1];
            if let Some(dx) = ctx.grad_mut(*x) {
                k::l2_normalize_bwd(dx, g.data(), y.data(), norms, d);
            }
        }
        LossOp::Cosine { a, b, na, nb } => {
            let (av, bv, cos) = (ctx.value(*a), ctx.value(*b), ctx.value(out));
            if let Some(da) = ctx.grad_mut(*a) {
                k::cosine_bwd_side(da, g.data(), cos.data(), av.data(), bv.data(), na, nb);
            }
            if let Some(db) = ctx.grad_mut(*b) {
                k::cosine_bwd_side(db, g.data(), cos.data(), bv.data(), av.data(), nb, na);
            }
        }
    }
}

fn backward_mse(ctx: &mut BackwardCtx, a: Var, b: Var, g: f32) {
    let (av, bv) = (ctx.value(a).data(), ctx.value(b).data());
    // Two slots cannot be borrowed at once; each side is one pass anyway.
    if let Some(da) = ctx.grad_mut(a) {
        k::mse_bwd(Some(da), None, g, av, bv);
    }
    if let Some(db) = ctx.grad_mut(b) {
        k::mse_bwd(None, Some(db), g, av, bv);
    }
}
