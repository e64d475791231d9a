//! The referential game of ETHER (spec §3.4–3.5, §4.3–4.4, §5.2–5.7, §8):
//! a speaker describes a target stimulus with 10 tokens of the shared
//! 64-id vocabulary, a listener picks it among K distractors.
//!
//! One concept per file:
//! - [`config`]: the `[rg]` section of the run config.
//! - [`speaker`]: the instruction generator / speaker (shared encoder, GRU
//!   decoder, semantic prior, STGS messages).
//! - [`listener`]: the listener's CNN, message LSTM and dot-product scores.
//! - [`data`]: D_RG (stimuli, goals, symbolic views), splits, distractors.
//! - [`augment`]: the per-stimulus Gaussian blur.
//! - [`losses`]: impatient hinge, lazy, supervised CE, co-occurrence.
//! - [`metrics`]: length, decision, histogram, entropy, alignment (§8).
//! - [`language`]: what the emergent language says (topographic
//!   similarity, posdis, bosdis, entropies, lexicon, message dumps, `ether rg show`).
//! - [`game`]: the model, batch assembly and train / validation passes.
//! - [`cli`]: `ether rg` (stimulus collection, training, run folder) and
//!   `ether cooccurrence`.
//! - [`cooccurrence`]: the paper's semantic co-occurrence histograms.
//!
//! To add a piece (a loss, an augmentation, a metric), give it its own file
//! and a line here.

pub mod augment;
pub mod cli;
pub mod config;
pub mod cooccurrence;
pub mod data;
pub mod game;
pub mod language;
pub mod listener;
pub mod losses;
pub mod metrics;
pub mod speaker;

pub use config::{Candidates, CoMode, RgConfig};
pub use data::{Split, Stimuli};
pub use game::{PassStats, RgModel};
pub use listener::Listener;
pub use speaker::{MessageMode, Speaker, SpeakerOutput};
