//! `nn` — layers, optimisers and checkpoints on the `autodiff` tape.
//!
//! A layer is `struct X` + `struct XConfig` (serde, documented fields) +
//! `X::new(&cfg, &mut params, "prefix", &mut rng)` registering dotted
//! parameter names (`prefix.weight`, `r2d2.core.lstm.w_ih`), and a
//! `forward(&self, tape, params, x) -> Var`; layers whose behaviour depends on
//! train/eval take a [`Mode`]. Recurrent layers add `zero_state(tape, batch)`
//! and `step(...)`.
//!
//! Files: one layer family per file ([`linear`], [`conv`], [`batch_norm`],
//! [`embedding`], [`rnn`] (LSTM, GRU), [`film`], [`dueling`], [`dropout`],
//! [`mlp`]); [`init`] for initialisers and [`init::join`] for names;
//! [`optim`] (Adam, gradient clipping); [`target`] (Polyak / hard target
//! updates); [`checkpoint`] (safetensors files).
//! To add a layer: a new file following [`linear`], a `pub mod` and
//! re-export here, and a test in `tests/suite/nn_layers.rs` (shapes + gradcheck).

pub mod batch_norm;
pub mod checkpoint;
pub mod conv;
pub mod dropout;
pub mod dueling;
pub mod embedding;
pub mod film;
pub mod init;
pub mod linear;
pub mod mlp;
pub mod optim;
pub mod rnn;
pub mod target;

pub use batch_norm::{
    conv_bn_relu_stack, fold_bn_updates, BatchNorm, BatchNorm1d, BatchNorm2d, BatchNormConfig,
    BN_EPS, BN_MOMENTUM,
};
pub use checkpoint::CheckpointError;
pub use conv::{Conv2d, Conv2dConfig};
pub use dropout::{Dropout, DropoutConfig};
pub use dueling::{Dueling, DuelingConfig};
pub use embedding::{Embedding, EmbeddingConfig};
pub use film::{Film, FilmConfig};
pub use init::Init;
pub use linear::{Linear, LinearConfig};
pub use mlp::{Mlp, MlpBlock, MlpConfig};
pub use optim::{clip_grad_norm, grad_norm, Adam, AdamConfig, AdamState};
pub use rnn::{Gru, GruConfig, Lstm, LstmConfig, LstmState, RnnConfig};
pub use target::{hard_update, soft_update, Buffers};

/// Train or eval behaviour of BatchNorm (batch vs running statistics) and
/// Dropout (active vs identity).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Mode {
    Train,
    Eval,
}
