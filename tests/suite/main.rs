//! Every integration test of the root package, one module per area (the
//! file names say which: `gradcheck_*`, `env_*`, `nn_*`, `rg_*`, `her_*`,
//! `train_cli`, ...), in a single test binary. One binary links the
//! workspace once instead of once per file, which took about an eighth of
//! a clean `cargo test` build on 2 cores.
//!
//! Run one area with a path filter: `cargo test --test suite gradcheck_conv::`;
//! the ignored long runs with `cargo test --test suite -- --ignored`.

mod common;

mod autodiff_tape;
mod bf16;
mod env_cli;
mod env_expert;
mod env_generator;
mod env_replay;
mod env_vec;
mod env_wrappers;
mod eval_cli;
mod fused_vs_composed;
mod gradcheck_conv;
mod gradcheck_elementwise;
mod gradcheck_loss;
mod gradcheck_matmul;
mod gradcheck_modules;
mod gradcheck_norm;
mod gradcheck_random;
mod gradcheck_reduce;
mod gradcheck_rnn;
mod gradcheck_shape;
mod her_cli;
mod her_persist;
mod her_relabel;
mod her_schedule;
mod kernel_variants;
mod language_metrics;
mod nn_checkpoint;
mod nn_layers;
mod nn_modules;
mod nn_optim;
mod report_cli;
mod rg_augment;
mod rg_candidates;
mod rg_cli;
mod rg_game;
mod rg_models;
mod sweep_cli;
mod train_cli;
mod train_cycles;
mod train_stop;
