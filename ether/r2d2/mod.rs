//! R2D2 (Kapturowski et al. 2019) as the ETHER paper uses it (spec §3.1, §5.1,
//! §6, §7.1): recurrent replay of fixed-length sequences with stored states,
//! burn-in, double-Q mixed n-step targets and sequence priorities.
//!
//! Files: `sum_tree.rs` (priorities), `loss.rs` (targets, masks, loss and its
//! gradient on plain arrays), `epsilon.rs` (per-actor exploration), `network.rs` (the §4.2 agent),
//! `learner.rs` (one §5.1 update), `train.rs` (the §7.1 loop and `ether train`).

pub mod epsilon;
pub mod feedback;
pub mod learner;
pub mod loss;
pub mod network;
pub mod progress;
pub mod replay;
pub mod snapshot;
pub mod sum_tree;
pub mod summary;
pub mod train;
