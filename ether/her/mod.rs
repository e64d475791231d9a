//! Hindsight agents on top of R2D2 (spec §3.3, §3.6, §6, §7.3–7.9): HIGhER
//! (instruction generator trained on successes, oracle predicate), HIGhER+
//! (derived predicate), HIGhER++(n) (n contrastive all-EoS negatives), ETHER
//! (the referential game's speaker, sharing the agent's encoder, as the
//! instruction generator; listener predicate) and ETHER+ (co-occurrence
//! loss).
//!
//! One concept per file:
//! - [`config`]: the `[her]` config section, agent kinds and presets.
//! - [`relabel`]: cut points, predicates, the oracle, building copies.
//! - [`dsup`]: D_sup (train / validation splits, prioritised sampling).
//! - [`agent`]: [`Hindsight`], the hooks the R2D2 loop calls, the
//!   supervised and RG schedules, logging.
//! - [`persist`]: its part of a checkpoint (serde JSON + safetensors), and
//!   the reader of older checkpoints.
//!
//! The actor loop itself stays in `r2d2/train.rs`; to add an agent, add an
//! [`AgentKind`] with its preset lines and, if it needs a new hook, a method
//! on [`Hindsight`].

pub mod agent;
pub mod config;
pub mod dsup;
pub mod persist;
pub mod relabel;

pub use agent::Hindsight;
pub use config::{preset_sets, AgentKind, Gate, HerConfig, Predicate, Preset, Strategy};
