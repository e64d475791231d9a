//! Batch normalisation (1-d `[N, C]` and 2-d `[N, C, H, W]`; train and eval
//! mode), its fusion with ReLU, and FiLM.
//!
//! Batch norm (spec §4.5, PyTorch's): y = γ·(x − μ)/√(σ² + eps) + β with
//! statistics per channel over N (1-d) or N·H·W (2-d). Train mode uses the
//! batch mean and the biased batch variance and records a
//! [`BnUpdate`](crate::tape::BnUpdate) (batch mean, unbiased variance) for
//! the layer owner to fold into the running buffers; eval mode uses the given
//! statistics.
//!
//! Derivatives with x̂ = (x − μ)·r, r = 1/√(σ² + eps), M values per channel:
//! - train: dx = γr·(dy − mean(dy) − x̂·mean(dy·x̂)), dγ = Σ dy·x̂, dβ = Σ dy;
//! - eval:  dx = γr·dy, dμ = −γr·Σ dy, dσ² = −½γr³·Σ dy·(x − μ);
//! - FiLM y = γ[n,c]·x + β[n,c]: dx = γ·dy, dγ = Σ_hw dy·x, dβ = Σ_hw dy.
//!
//! `batch_norm_relu` is ReLU(BN(x)) in the same two passes; its backward
//! recomputes the ReLU mask from x and the forward's scale and shift, so it
//! reads no output. `Tape::bn_relu_conv2d` (in `ops::conv`) folds ReLU(BN(x))
//! into the convolution that reads it and shares this module's statistics
//! and backward.
//!
//! To add an op: a variant in [`NormOp`], a `Tape` method, a `backward_<op>`,
//! and a check in `tests/suite/gradcheck_norm.rs`.

use crate::backward::BackwardCtx;
use crate::params::ParamId;
use crate::tape::{BnUpdate, Op, Tape, Var};
use tensor::norm::{
    bn_apply, bn_grad_sums, bn_input_grad, bn_stats, film_backward, film_forward, BnGradCoef,
    FilmGrads, Ncs, ReluMask,
};
use tensor::Tensor;

/// Which statistics a batch norm normalises with.
#[derive(Clone, Copy, Debug)]
pub enum BnMode {
    /// Batch statistics; the running buffers `running_mean`, `running_var`
    /// (both `[C]`) are named in the recorded [`BnUpdate`].
    Train {
        running_mean: ParamId,
        running_var: ParamId,
    },
    /// Given statistics `mean`, `var` (both `[C]`), usually the running
    /// buffers as constant leaves.
    Eval { mean: Var, var: Var },
}

/// A batch norm's own arguments, for the ops that fold one into another
/// ([`Tape::bn_relu_conv2d`](crate::Tape::bn_relu_conv2d)): γ, β `[C]`,
/// which statistics, eps.
#[derive(Clone, Copy, Debug)]
pub struct BnArgs {
    pub gamma: Var,
    pub beta: Var,
    pub mode: BnMode,
    pub eps: f32,
}

/// Statistics a batch-norm backward needs.
#[derive(Debug, Clone)]
pub enum BnSaved {
    /// Batch mean and 1/√(σ² + eps) per channel.
    Train { mean: Vec<f32>, rstd: Vec<f32> },
    /// The statistics' nodes and eps (r is recomputed, it is `[C]`).
    Eval { mean: Var, var: Var, eps: f32 },
}

/// Recorded ops of this family.
#[derive(Debug, Clone)]
pub enum NormOp {
    /// y = BN(x) (then ReLU when `relu`).
    BatchNorm {
        x: Var,
        gamma: Var,
        beta: Var,
        saved: BnSaved,
        relu: bool,
    },
    /// y = γ[n, c]·x[n, c, ..] + β[n, c].
    Film { x: Var, gamma: Var, beta: Var },
}

/// `[n, c, s]` view of a batch-norm input.
#[track_caller]
fn bn_dims(op: &str, shape: &[usize]) -> (usize, usize, usize) {
    match *shape {
        [n, c] => (n, c, 1),
        [n, c, h, w] => (n, c, h * w),
        _ => panic!("{op}: input {shape:?} must be [N, C] or [N, C, H, W]"),
    }
}

impl Tape {
    /// Batch normalisation of x `[N, C]` or `[N, C, H, W]` with γ, β `[C]`.
    ///
    /// Derivative (train): dx = γr·(dy − mean(dy) − x̂·mean(dy·x̂)),
    /// dγ = Σ dy·x̂, dβ = Σ dy (see the module doc for eval mode).
    ///
    /// # Panics
    /// If x is not 2-d or 4-d, γ, β or the eval statistics are not `[C]`, or
    /// train mode has only one value per channel (PyTorch refuses it too).
    #[track_caller]
    pub fn batch_norm(&mut self, x: Var, gamma: Var, beta: Var, mode: BnMode, eps: f32) -> Var {
        self.batch_norm_impl(x, gamma, beta, mode, eps, false)
    }

    /// ReLU(batch_norm(x, ...)) in one pass, with its own backward (dy is
    /// masked by the output). Same arguments and panics as [`Tape::batch_norm`].
    #[track_caller]
    pub fn batch_norm_relu(
        &mut self,
        x: Var,
        gamma: Var,
        beta: Var,
        mode: BnMode,
        eps: f32,
    ) -> Var {
        self.batch_norm_impl(x, gamma, beta, mode, eps, true)
    }

    #[track_caller]
    fn batch_norm_impl(
        &mut self,
        x: Var,
        gamma: Var,
        beta: Var,
        mode: BnMode,
        eps: f32,
        relu: bool,
    ) -> Var {
        let name = if relu {
            "batch_norm_relu"
        } else {
            "batch_norm"
        };
        let shape = self.shape(x).to_vec();
        let (n, c, s) = bn_dims(name, &shape);
        let bn = BnArgs {
            gamma,
            beta,
            mode,
            eps,
        };
        let (scale, shift, saved) = self.bn_prepare(name, x, bn);
        let mut out = self.alloc(&shape);
        bn_apply(
            out.data_mut(),
            self.value(x).data(),
            &scale,
            &shift,
            n,
            c,
            s,
            relu,
        );
        let mut parents = vec![x, gamma, beta];
        parents.extend(bn_stat_parents(mode));
        let op = NormOp::BatchNorm {
            x,
            gamma,
            beta,
            saved,
            relu,
        };
        self.push(out, Op::Norm(op), &parents)
    }

    /// The statistics of a batch norm of x (checked against γ, β), recorded
    /// in train mode: per-channel `(scale, shift)` (see [`bn_affine`]) and
    /// what the backward needs. Shared with the fused
    /// [`Tape::bn_relu_conv2d`](crate::Tape::bn_relu_conv2d).
    #[track_caller]
    pub(crate) fn bn_prepare(
        &mut self,
        name: &str,
        x: Var,
        bn: BnArgs,
    ) -> (Vec<f32>, Vec<f32>, BnSaved) {
        let BnArgs {
            gamma,
            beta,
            mode,
            eps,
        } = bn;
        let shape = self.shape(x).to_vec();
        let (n, c, s) = bn_dims(name, &shape);
        let mut checked = vec![("gamma", gamma), ("beta", beta)];
        if let BnMode::Eval { mean, var } = mode {
            checked.extend([("mean", mean), ("var", var)]);
        }
        for (what, v) in checked {
            assert_eq!(
                self.shape(v),
                &[c],
                "{name}: {what} {:?} for input {shape:?} (need [{c}])",
                self.shape(v)
            );
        }
        let mut mean = vec![0.0; c];
        let mut rstd = vec![0.0; c];
        let saved = match mode {
            BnMode::Train {
                running_mean,
                running_var,
            } => {
                let m = n * s;
                assert!(
                    m > 1,
                    "{name}: train mode needs more than one value per channel, input {shape:?}"
                );
                let mut var = vec![0.0; c];
                bn_stats(&mut mean, &mut var, self.value(x).data(), n, c, s);
                for (r, &v) in rstd.iter_mut().zip(&var) {
                    *r = 1.0 / (v + eps).sqrt();
                }
                let unbiased = m as f32 / (m - 1) as f32;
                for v in &mut var {
                    *v *= unbiased;
                }
                self.bn_updates.push(BnUpdate {
                    running_mean,
                    running_var,
                    batch_mean: mean.clone(),
                    batch_var_unbiased: var,
                });
                None
            }
            BnMode::Eval { mean: mv, var: vv } => {
                mean.copy_from_slice(self.value(mv).data());
                for (r, &v) in rstd.iter_mut().zip(self.value(vv).data()) {
                    *r = 1.0 / (v + eps).sqrt();
                }
                Some(BnSaved::Eval {
                    mean: mv,
                    var: vv,
                    eps,
                })
            }
        };
        let (gv, bv) = (self.value(gamma).data(), self.value(beta).data());
        let (scale, shift) = bn_affine(gv, bv, &mean, &rstd);
        let saved = saved.unwrap_or(BnSaved::Train { mean, rstd });
        (scale, shift, saved)
    }

    /// FiLM: x `[N, C, ...]`, γ, β `[N, C]` → γ[n, c]·x[n, c, ..] + β[n, c].
    ///
    /// Derivative: dx = γ·dy, dγ = Σ dy·x, dβ = Σ dy (sums over the trailing dims).
    ///
    /// # Panics
    /// If x has rank below 2 or γ, β are not `[N, C]`.
    #[track_caller]
    pub fn film(&mut self, x: Var, gamma: Var, beta: Var) -> Var {
        let shape = self.shape(x).to_vec();
        assert!(
            shape.len() >= 2,
            "film: input {shape:?} must be [N, C, ...]"
        );
        for (what, v) in [("gamma", gamma), ("beta", beta)] {
            assert_eq!(
                self.shape(v),
                &shape[..2],
                "film: {what} {:?} for input {shape:?} (need [N, C])",
                self.shape(v)
            );
        }
        let nc = shape[0] * shape[1];
        let s = shape[2..].iter().product();
        let mut out = self.alloc(&shape);
        film_forward(
            out.data_mut(),
            self.value(x).data(),
            self.value(gamma).data(),
            self.value(beta).data(),
            nc,
            s,
        );
        let op = NormOp::Film { x, gamma, beta };
        self.push(out, Op::Norm(op), &[x, gamma, beta])
    }
}

/// `(mean, rstd, scale, shift)` of a recorded batch norm, as its forward
/// computed them.
pub(crate) fn saved_affine(
    ctx: &BackwardCtx,
    gamma: Var,
    beta: Var,
    saved: &BnSaved,
) -> (Vec<f32>, Vec<f32>, Vec<f32>, Vec<f32>) {
    let (mean, rstd): (Vec<f32>, Vec<f32>) = match saved {
        BnSaved::Train { mean, rstd } => (mean.clone(), rstd.clone()),
        BnSaved::Eval { mean, var, eps } => (
            ctx.value(*mean).data().to_vec(),
            ctx.value(*var)
                .data()
                .iter()
                .map(|v| 1.0 / (v + eps).sqrt())
                .collect(),
        ),
    };
    let (gv, bv) = (ctx.value(gamma).data(), ctx.value(beta).data());
    let (scale, shift) = bn_affine(gv, bv, &mean, &rstd);
    (mean, rstd, scale, shift)
}

/// The statistics' nodes of an eval-mode batch norm (parents of its node).
pub(crate) fn bn_stat_parents(mode: BnMode) -> Vec<Var> {
    match mode {
        BnMode::Eval { mean, var } => vec![mean, var],
        BnMode::Train { .. } => Vec::new(),
    }
}

/// Batch norm as `y = x·scale + shift` per channel: `scale = γ·rstd`,
/// `shift = β − μ·scale`. The forward and the backward (which recomputes the
/// fused ReLU's mask from them) both call this, so both get the same bits.
fn bn_affine(gamma: &[f32], beta: &[f32], mean: &[f32], rstd: &[f32]) -> (Vec<f32>, Vec<f32>) {
    let scale: Vec<f32> = gamma.iter().zip(rstd).map(|(g, r)| g * r).collect();
    let shift = (0..scale.len())
        .map(|i| beta[i] - mean[i] * scale[i])
        .collect();
    (scale, shift)
}

pub(crate) fn backward(ctx: &mut BackwardCtx, op: &NormOp, g: &Tensor) {
    match op {
        NormOp::BatchNorm {
            x,
            gamma,
            beta,
            saved,
            relu,
        } => backward_batch_norm(ctx, g, [*x, *gamma, *beta], saved, *relu),
        NormOp::Film { x, gamma, beta } => backward_film(ctx, g, *x, *gamma, *beta),
    }
}

pub(crate) fn backward_batch_norm(
    ctx: &mut BackwardCtx,
    dy: &Tensor,
    [x, gamma, beta]: [Var; 3],
    saved: &BnSaved,
    relu: bool,
) {
    let xv = ctx.value(x);
    let (n, c, s) = bn_dims("batch_norm backward", xv.shape());
    // The forward's scale and shift (the same function, so the same bits):
    // the fused ReLU's mask is recomputed from x instead of read from `out`.
    let (mean, rstd, k, shift) = saved_affine(ctx, gamma, beta, saved);
    let mask = relu.then_some(ReluMask {
        scale: &k,
        shift: &shift,
    });
    let (mut sum_dy, mut sum_dyxc) = (vec![0.0; c], vec![0.0; c]);
    bn_grad_sums(
        &mut sum_dy,
        &mut sum_dyxc,
        dy.data(),
        xv.data(),
        mask,
        &mean,
        Ncs { n, c, s },
    );
    if let Some(db) = ctx.grad_mut(beta) {
        for (d, v) in db.iter_mut().zip(&sum_dy) {
            *d += v;
        }
    }
    if let Some(dg) = ctx.grad_mut(gamma) {
        for ((d, v), r) in dg.iter_mut().zip(&sum_dyxc).zip(&rstd) {
            *d += v * r;
        }
    }
    let (b, d) = match *saved {
        BnSaved::Train { .. } => {
            // dx = k·dy − k·m1 − k·r²·m2'·(x − μ), m1 = Σdy/M, m2' = Σdy(x−μ)/M.
            let inv_m = 1.0 / (n * s) as f32;
            let b: Vec<f32> = (0..c)
                .map(|i| -k[i] * rstd[i] * rstd[i] * sum_dyxc[i] * inv_m)
                .collect();
            let d: Vec<f32> = (0..c).map(|i| -k[i] * sum_dy[i] * inv_m).collect();
            (b, d)
        }
        BnSaved::Eval {
            mean: mv, var: vv, ..
        } => {
            if let Some(dm) = ctx.grad_mut(mv) {
                for i in 0..c {
                    dm[i] -= k[i] * sum_dy[i];
                }
            }
            if let Some(dv) = ctx.grad_mut(vv) {
                for i in 0..c {
                    dv[i] -= 0.5 * k[i] * rstd[i] * rstd[i] * sum_dyxc[i];
                }
            }
            (vec![0.0; c], vec![0.0; c])
        }
    };
    if let Some((dx, acc)) = ctx.grad_slot(x) {
        let coef = BnGradCoef {
            a: &k,
            b: &b,
            d: &d,
            center: &mean,
        };
        bn_input_grad(dx, dy.data(), xv.data(), mask, coef, acc, Ncs { n, c, s });
    }
}

fn backward_film(ctx: &mut BackwardCtx, dy: &Tensor, x: Var, gamma: Var, beta: Var) {
    let (xv, gv) = (ctx.value(x), ctx.value(gamma));
    let nc = gv.numel();
    let s = xv.numel().checked_div(nc).unwrap_or(0);
    // γ and β gradients are [N, C] (small): computed into pooled tensors so
    // the dx slot can be borrowed at the same time.
    let mut dg = ctx.needs(gamma).then(|| ctx.alloc_zeroed(gv.shape()));
    let mut db = ctx.needs(beta).then(|| ctx.alloc_zeroed(gv.shape()));
    let grads = FilmGrads {
        dx: ctx.grad_mut(x),
        dgamma: dg.as_mut().map(|t| t.data_mut()),
        dbeta: db.as_mut().map(|t| t.data_mut()),
    };
    film_backward(grads, dy.data(), xv.data(), gv.data(), nc, s);
    if let Some(t) = dg {
        ctx.accumulate(gamma, t);
    }
    if let Some(t) = db {
        ctx.accumulate(beta, t);
    }
}
