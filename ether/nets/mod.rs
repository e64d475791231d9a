//! Network modules shared by several agents. `encoder.rs`: the observation
//! encoder `E` of spec §4.1 (the RL agent's, and in ETHER also the speaker's).
//! Agent-specific networks live with their agents (`r2d2/`, `rg/`).

pub mod encoder;

pub use encoder::Encoder;
