//! `Dropout`: inverted dropout (kept units scaled by 1/(1 − p) in train mode,
//! identity in eval mode — spec §4.5). No parameters.

use crate::Mode;
use autodiff::{Tape, Var};
use rand::Rng;
use serde::{Deserialize, Serialize};

/// Configuration of a [`Dropout`] layer.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DropoutConfig {
    /// Probability of zeroing a unit, in [0, 1).
    pub p: f32,
}

/// Inverted dropout.
#[derive(Clone, Copy, Debug)]
pub struct Dropout {
    pub cfg: DropoutConfig,
}

impl Dropout {
    /// # Panics
    /// If p is outside [0, 1).
    #[track_caller]
    pub fn new(cfg: &DropoutConfig) -> Self {
        assert!(
            (0.0..1.0).contains(&cfg.p),
            "Dropout: p = {} is not in [0, 1)",
            cfg.p
        );
        Self { cfg: *cfg }
    }

    /// Same shape as x. Train mode draws one number per element from `rng`;
    /// eval mode (or p = 0) returns x itself and leaves `rng` untouched.
    pub fn forward<R: Rng>(&self, tape: &mut Tape, x: Var, mode: Mode, rng: &mut R) -> Var {
        tape.dropout(x, self.cfg.p, mode == Mode::Train, rng)
    }
}
