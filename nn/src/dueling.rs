//! `Dueling` head (Wang et al. 2016): Q = V + A − mean_a(A), spec §4.2.
//!
//! Parameters: `<prefix>.value.{weight, bias}` (in → 1) and
//! `<prefix>.advantage.{weight, bias}` (in → n_actions).

use crate::init::{join, Init};
use crate::linear::{Linear, LinearConfig};
use autodiff::{Params, Tape, Var};
use rand::Rng;
use serde::{Deserialize, Serialize};

/// Configuration of a [`Dueling`] head.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DuelingConfig {
    /// Input features (1032 for the R2D2 head).
    pub in_features: usize,
    /// Number of actions (7 in BabyAI).
    pub n_actions: usize,
    /// Init of both linears.
    #[serde(default)]
    pub init: Init,
}

impl DuelingConfig {
    pub fn new(in_features: usize, n_actions: usize) -> Self {
        Self {
            in_features,
            n_actions,
            init: Init::Default,
        }
    }
}

/// Dueling Q head.
#[derive(Clone, Debug)]
pub struct Dueling {
    pub cfg: DuelingConfig,
    pub value: Linear,
    pub advantage: Linear,
}

impl Dueling {
    #[track_caller]
    pub fn new<R: Rng + ?Sized>(
        cfg: &DuelingConfig,
        params: &mut Params,
        prefix: &str,
        rng: &mut R,
    ) -> Self {
        let v = LinearConfig::new(cfg.in_features, 1).with_init(cfg.init);
        let a = LinearConfig::new(cfg.in_features, cfg.n_actions).with_init(cfg.init);
        Self {
            cfg: *cfg,
            value: Linear::new(&v, params, &join(prefix, "value"), rng),
            advantage: Linear::new(&a, params, &join(prefix, "advantage"), rng),
        }
    }

    /// x [N, in] → Q [N, n_actions].
    #[track_caller]
    pub fn forward(&self, tape: &mut Tape, params: &Params, x: Var) -> Var {
        let v = self.value.forward(tape, params, x);
        let a = self.advantage.forward(tape, params, x);
        let mean_a = tape.mean_dim(a, 1, true);
        let centred = tape.broadcast_sub(a, mean_a);
        tape.broadcast_add(centred, v)
    }
}
