//! `Film`: feature-wise linear modulation of a feature map by a conditioning
//! vector, out = γ(e) ⊙ x + β(e) per channel (spec §4.2's FiLM blocks).
//!
//! Parameters: `<prefix>.gamma.{weight, bias}` and `<prefix>.beta.{weight,
//! bias}`, two linears cond_dim → channels with bias.

use crate::init::{join, Init};
use crate::linear::{Linear, LinearConfig};
use autodiff::{Params, Tape, Var};
use rand::Rng;
use serde::{Deserialize, Serialize};

/// Configuration of a [`Film`] layer.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FilmConfig {
    /// Features of the conditioning vector e (256 in the spec).
    pub cond_dim: usize,
    /// Channels C of the modulated map.
    pub channels: usize,
    /// Init of both linears (spec §4.1: Kaiming gain 1 for FiLM linears).
    #[serde(default)]
    pub init: Init,
}

impl FilmConfig {
    pub fn new(cond_dim: usize, channels: usize) -> Self {
        Self {
            cond_dim,
            channels,
            init: Init::Default,
        }
    }

    pub fn with_init(self, init: Init) -> Self {
        Self { init, ..self }
    }
}

/// FiLM: γ = Linear(e), β = Linear(e), out = γ[n, c]·x[n, c, ..] + β[n, c].
#[derive(Clone, Debug)]
pub struct Film {
    pub cfg: FilmConfig,
    pub gamma: Linear,
    pub beta: Linear,
}

impl Film {
    #[track_caller]
    pub fn new<R: Rng + ?Sized>(
        cfg: &FilmConfig,
        params: &mut Params,
        prefix: &str,
        rng: &mut R,
    ) -> Self {
        let lc = LinearConfig::new(cfg.cond_dim, cfg.channels).with_init(cfg.init);
        Self {
            cfg: *cfg,
            gamma: Linear::new(&lc, params, &join(prefix, "gamma"), rng),
            beta: Linear::new(&lc, params, &join(prefix, "beta"), rng),
        }
    }

    /// x [N, C, H, W] (or [N, C, ...]) modulated by cond [N, cond_dim] → x's shape.
    ///
    /// # Panics
    /// If cond is not [N, cond_dim] or x is not [N, channels, ...].
    #[track_caller]
    pub fn forward(&self, tape: &mut Tape, params: &Params, x: Var, cond: Var) -> Var {
        let g = self.gamma.forward(tape, params, cond);
        let b = self.beta.forward(tape, params, cond);
        tape.film(x, g, b)
    }
}
