//! Batch normalisation layers (1-d [N, C] and 2-d [N, C, H, W]) and folding
//! the batch statistics of train-mode passes into the running buffers.
//!
//! Parameters: `<prefix>.weight` (γ, init 1) and `<prefix>.bias` (β, init 0),
//! buffers `<prefix>.running_mean` (init 0) and `<prefix>.running_var`
//! (init 1), all `[C]` — PyTorch's names and defaults (spec §4.5).
//!
//! A train-mode `batch_norm` op cannot write the running statistics itself
//! (parameters live outside the tape), so it pushes a `BnUpdate` onto
//! `tape.bn_updates`; after the forward pass the model's owner calls
//! [`fold_bn_updates`] (or [`BatchNorm::fold`]).

use crate::init::join;
use crate::Mode;
use autodiff::tape::BnUpdate;
use autodiff::{BnMode, ParamId, Params, Tape, Tensor, Var};
use serde::{Deserialize, Serialize};

/// PyTorch's BatchNorm momentum (spec §4.5).
pub const BN_MOMENTUM: f32 = 0.1;
/// PyTorch's BatchNorm eps (spec §4.5).
pub const BN_EPS: f32 = 1e-5;

/// Configuration of a [`BatchNorm`] layer.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BatchNormConfig {
    /// Channels C (features for 1-d).
    pub num_features: usize,
    /// Added to the variance before the square root.
    #[serde(default = "default_eps")]
    pub eps: f32,
    /// Weight of the batch statistic in the running average.
    #[serde(default = "default_momentum")]
    pub momentum: f32,
}

fn default_eps() -> f32 {
    BN_EPS
}
fn default_momentum() -> f32 {
    BN_MOMENTUM
}

impl BatchNormConfig {
    /// `num_features` channels, eps 1e-5, momentum 0.1.
    pub fn new(num_features: usize) -> Self {
        Self {
            num_features,
            eps: BN_EPS,
            momentum: BN_MOMENTUM,
        }
    }
}

/// Batch normalisation over [N, C] (1-d) or [N, C, H, W] (2-d, statistics per
/// channel over N·H·W); the op accepts both ranks.
#[derive(Clone, Debug)]
pub struct BatchNorm {
    pub cfg: BatchNormConfig,
    pub weight: ParamId,
    pub bias: ParamId,
    pub running_mean: ParamId,
    pub running_var: ParamId,
}

/// [`BatchNorm`] used on [N, C].
pub type BatchNorm1d = BatchNorm;
/// [`BatchNorm`] used on [N, C, H, W].
pub type BatchNorm2d = BatchNorm;

impl BatchNorm {
    /// Register γ, β and the two running buffers under `prefix`. (No RNG:
    /// the init is deterministic.)
    #[track_caller]
    pub fn new(cfg: &BatchNormConfig, params: &mut Params, prefix: &str) -> Self {
        let c = cfg.num_features;
        Self {
            cfg: *cfg,
            weight: params.add(&join(prefix, "weight"), Tensor::ones(&[c])),
            bias: params.add(&join(prefix, "bias"), Tensor::zeros(&[c])),
            running_mean: params.add_buffer(&join(prefix, "running_mean"), Tensor::zeros(&[c])),
            running_var: params.add_buffer(&join(prefix, "running_var"), Tensor::ones(&[c])),
        }
    }

    fn mode(&self, tape: &mut Tape, params: &Params, mode: Mode) -> BnMode {
        match mode {
            Mode::Train => BnMode::Train {
                running_mean: self.running_mean,
                running_var: self.running_var,
            },
            Mode::Eval => BnMode::Eval {
                mean: tape.param(params, self.running_mean),
                var: tape.param(params, self.running_var),
            },
        }
    }

    /// x [N, C] or [N, C, H, W] → same shape. Train mode normalises with the
    /// batch statistics and records a `BnUpdate` on the tape; eval mode uses
    /// the running buffers.
    ///
    /// # Panics
    /// If x has the wrong rank or channel count (see `Tape::batch_norm`).
    #[track_caller]
    pub fn forward(&self, tape: &mut Tape, params: &Params, x: Var, mode: Mode) -> Var {
        let m = self.mode(tape, params, mode);
        let (g, b) = (
            tape.param(params, self.weight),
            tape.param(params, self.bias),
        );
        tape.batch_norm(x, g, b, m, self.cfg.eps)
    }

    /// ReLU(forward(x)) through the fused op.
    #[track_caller]
    pub fn forward_relu(&self, tape: &mut Tape, params: &Params, x: Var, mode: Mode) -> Var {
        let m = self.mode(tape, params, mode);
        let (g, b) = (
            tape.param(params, self.weight),
            tape.param(params, self.bias),
        );
        tape.batch_norm_relu(x, g, b, m, self.cfg.eps)
    }

    /// `conv.forward(forward_relu(x))` through one fused op
    /// (`Tape::bn_relu_conv2d`): the activation is applied as the convolution
    /// reads x and never stored. Same values and recorded statistics as the
    /// two calls.
    ///
    /// # Panics
    /// If `conv` has a bias (the fused op takes none), or as the two calls.
    #[track_caller]
    pub fn forward_relu_conv(
        &self,
        tape: &mut Tape,
        params: &Params,
        x: Var,
        mode: Mode,
        conv: &crate::Conv2d,
    ) -> Var {
        assert!(
            conv.bias.is_none(),
            "BatchNorm::forward_relu_conv: the convolution {:?} has a bias; the fused op takes none",
            params.name(conv.weight)
        );
        let bn = autodiff::BnArgs {
            mode: self.mode(tape, params, mode),
            gamma: tape.param(params, self.weight),
            beta: tape.param(params, self.bias),
            eps: self.cfg.eps,
        };
        let w = tape.param(params, conv.weight);
        let (stride, pad) = (conv.cfg.stride, conv.cfg.padding);
        tape.bn_relu_conv2d(x, bn, w, stride, pad)
    }

    /// Fold the updates this layer recorded on `tape` into its running buffers
    /// (other layers' updates are left for their owners).
    pub fn fold(&self, params: &mut Params, tape: &Tape) {
        let mine: Vec<BnUpdate> = tape
            .bn_updates
            .iter()
            .filter(|u| u.running_mean == self.running_mean)
            .cloned()
            .collect();
        fold_bn_updates(params, &mine, self.cfg.momentum);
    }
}

/// running ← (1 − m)·running + m·batch for the mean and the (unbiased)
/// variance of every update, in recording order (a layer applied twice in
/// one forward pass updates twice, as in PyTorch).
///
/// # Panics
/// If an update's length differs from its buffers'.
#[track_caller]
pub fn fold_bn_updates(params: &mut Params, updates: &[BnUpdate], momentum: f32) {
    for u in updates {
        for (id, batch) in [
            (u.running_mean, &u.batch_mean),
            (u.running_var, &u.batch_var_unbiased),
        ] {
            let name = params.name(id).to_string();
            let run = params.get_mut(id).data_mut();
            assert_eq!(
                run.len(),
                batch.len(),
                "fold_bn_updates: `{name}` has {} entries, the batch statistic {}",
                run.len(),
                batch.len()
            );
            for (r, &b) in run.iter_mut().zip(batch.iter()) {
                *r = (1.0 - momentum) * *r + momentum * b;
            }
        }
    }
}

/// `conv → BN → ReLU` layers in a row, `convs[i]` then `bns[i]`: each BN +
/// ReLU but the last runs inside the next convolution
/// ([`BatchNorm::forward_relu_conv`]), so only the convolutions' outputs and
/// the last activation are stored. Same values as the layer-by-layer calls.
///
/// # Panics
/// If the lists are empty or of different lengths, a convolution after the
/// first has a bias, or as the layers.
#[track_caller]
pub fn conv_bn_relu_stack(
    tape: &mut Tape,
    params: &Params,
    convs: &[crate::Conv2d],
    bns: &[BatchNorm],
    x: Var,
    mode: Mode,
) -> Var {
    assert!(
        !convs.is_empty() && convs.len() == bns.len(),
        "conv_bn_relu_stack: {} convolutions and {} batch norms",
        convs.len(),
        bns.len()
    );
    let mut h = convs[0].forward(tape, params, x);
    for (bn, conv) in bns.iter().zip(&convs[1..]) {
        h = bn.forward_relu_conv(tape, params, h, mode, conv);
    }
    bns[bns.len() - 1].forward_relu(tape, params, h, mode)
}

#[cfg(test)]
mod tests {
    use super::*;
    use autodiff::Tensor;

    #[test]
    fn fold_applies_momentum_in_order() {
        let mut p = Params::new();
        let rm = p.add_buffer("bn.running_mean", Tensor::zeros(&[2]));
        let rv = p.add_buffer("bn.running_var", Tensor::ones(&[2]));
        let u = BnUpdate {
            running_mean: rm,
            running_var: rv,
            batch_mean: vec![1.0, -1.0],
            batch_var_unbiased: vec![3.0, 1.0],
        };
        fold_bn_updates(&mut p, &[u.clone(), u], 0.1);
        // 0 → 0.1 → 0.19;  1 → 1.2 → 1.38
        let m = p.get(rm).data();
        let v = p.get(rv).data();
        assert!(
            (m[0] - 0.19).abs() < 1e-6 && (m[1] + 0.19).abs() < 1e-6,
            "{m:?}"
        );
        assert!(
            (v[0] - 1.38).abs() < 1e-6 && (v[1] - 1.0).abs() < 1e-6,
            "{v:?}"
        );
    }
}
