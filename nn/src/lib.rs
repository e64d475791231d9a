//! `nn` — layers, optimisers and checkpoints on the `autodiff` tape.
//!
//! A layer is `struct X` + `struct XConfig` (serde) + `X::new(&cfg, &mut
//! params, "prefix", &mut rng)` registering dotted parameter names, and a
//! `forward(&self, tape, params, x) -> Var`. Recurrent cells add
//! `zero_state(batch)` and `step(...)`.
//!
//! Files: one layer per file (`linear.rs`, ...), [`init`] for initialisers
//! and [`init::join`] for names, [`optim`] (Adam, gradient clipping),
//! [`target`] (Polyak / hard target updates), [`batch_norm`] (BN layers and
//! folding running statistics), [`checkpoint`] (safetensors files).
//! To add a layer: a new file following [`linear`], a `pub mod` and
//! re-export here, and a test in `tests/nn_layers.rs` (shapes + gradcheck).

pub mod batch_norm;
pub mod checkpoint;
pub mod init;
pub mod linear;
pub mod optim;
pub mod target;

pub use batch_norm::{fold_bn_updates, BN_EPS, BN_MOMENTUM};
pub use checkpoint::CheckpointError;
pub use init::Init;
pub use linear::{Linear, LinearConfig};
pub use optim::{clip_grad_norm, grad_norm, Adam, AdamConfig, AdamState};
pub use target::{hard_update, soft_update, Buffers};
