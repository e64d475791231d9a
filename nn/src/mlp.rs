//! `Mlp`: a stack of blocks {linear → BN1d → dropout → ReLU} (bias off by
//! default, BN and dropout optional),
//! the shape of the RL agent's MLP (256 → 128 → 64 with BN) and the speaker's
//! (1024 → 512 → 256 with BN and dropout 0.25), spec §4.2–4.3.
//!
//! Parameters of block i: `<prefix>.<i>.linear.{weight, bias}` and, with BN,
//! `<prefix>.<i>.bn.{weight, bias, running_mean, running_var}`.

use crate::batch_norm::{BatchNorm, BatchNormConfig};
use crate::dropout::{Dropout, DropoutConfig};
use crate::init::{join, Init};
use crate::linear::{Linear, LinearConfig};
use crate::Mode;
use autodiff::{Params, Tape, Var};
use rand::Rng;
use serde::{Deserialize, Serialize};

/// Configuration of an [`Mlp`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MlpConfig {
    /// Input features.
    pub in_features: usize,
    /// Output features of each block, in order.
    pub hidden: Vec<usize>,
    /// Whether the linears add a bias (the spec's MLPs have none: BN follows).
    #[serde(default)]
    pub bias: bool,
    /// Whether each block has a BatchNorm1d after its linear.
    #[serde(default)]
    pub batch_norm: bool,
    /// Dropout probability after the BN (0 = no dropout).
    #[serde(default)]
    pub dropout: f32,
    /// Init of the linears (spec §4.1: Kaiming fan-out, ReLU gain).
    #[serde(default)]
    pub init: Init,
}

impl MlpConfig {
    /// Blocks `in → hidden[0] → hidden[1] …`, no bias, no BN, no dropout.
    pub fn new(in_features: usize, hidden: &[usize]) -> Self {
        Self {
            in_features,
            hidden: hidden.to_vec(),
            bias: false,
            batch_norm: false,
            dropout: 0.0,
            init: Init::Default,
        }
    }

    pub fn with_batch_norm(self) -> Self {
        Self {
            batch_norm: true,
            ..self
        }
    }

    pub fn with_dropout(self, dropout: f32) -> Self {
        Self { dropout, ..self }
    }

    pub fn with_bias(self) -> Self {
        Self { bias: true, ..self }
    }

    pub fn with_init(self, init: Init) -> Self {
        Self { init, ..self }
    }

    /// Output features (the last block's, or the input's for no blocks).
    pub fn out_features(&self) -> usize {
        self.hidden.last().copied().unwrap_or(self.in_features)
    }
}

/// One block of an [`Mlp`].
#[derive(Clone, Debug)]
pub struct MlpBlock {
    pub linear: Linear,
    pub bn: Option<BatchNorm>,
}

/// A stack of linear → (BN) → (dropout) → ReLU blocks.
#[derive(Clone, Debug)]
pub struct Mlp {
    pub cfg: MlpConfig,
    pub blocks: Vec<MlpBlock>,
    dropout: Dropout,
}

impl Mlp {
    /// # Panics
    /// If the dropout probability is outside [0, 1).
    #[track_caller]
    pub fn new<R: Rng + ?Sized>(
        cfg: &MlpConfig,
        params: &mut Params,
        prefix: &str,
        rng: &mut R,
    ) -> Self {
        let dropout = Dropout::new(&DropoutConfig { p: cfg.dropout });
        let mut fin = cfg.in_features;
        let mut blocks = Vec::with_capacity(cfg.hidden.len());
        for (i, &fout) in cfg.hidden.iter().enumerate() {
            let p = join(prefix, &i.to_string());
            let mut lc = LinearConfig::new(fin, fout).with_init(cfg.init);
            lc.bias = cfg.bias;
            let linear = Linear::new(&lc, params, &join(&p, "linear"), rng);
            let bn = cfg
                .batch_norm
                .then(|| BatchNorm::new(&BatchNormConfig::new(fout), params, &join(&p, "bn")));
            blocks.push(MlpBlock { linear, bn });
            fin = fout;
        }
        Self {
            cfg: cfg.clone(),
            blocks,
            dropout,
        }
    }

    /// x [N, in] → [N, out_features]. `rng` is drawn from only by dropout in
    /// train mode; BN uses batch statistics in train mode and records its
    /// updates on the tape (fold them with `nn::fold_bn_updates`).
    #[track_caller]
    pub fn forward<R: Rng>(
        &self,
        tape: &mut Tape,
        params: &Params,
        x: Var,
        mode: Mode,
        rng: &mut R,
    ) -> Var {
        let mut h = x;
        for b in &self.blocks {
            h = b.linear.forward(tape, params, h);
            let dropout_on = self.cfg.dropout > 0.0 && mode == Mode::Train;
            h = match (&b.bn, dropout_on) {
                // Nothing between BN and ReLU: the fused op.
                (Some(bn), false) => bn.forward_relu(tape, params, h, mode),
                (Some(bn), true) => {
                    let n = bn.forward(tape, params, h, mode);
                    let d = self.dropout.forward(tape, n, mode, rng);
                    tape.relu(d)
                }
                (None, _) => {
                    let d = self.dropout.forward(tape, h, mode, rng);
                    tape.relu(d)
                }
            };
        }
        h
    }
}
