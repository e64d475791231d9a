//! `Linear`: y = x Wᵀ + b with W [out, in] (PyTorch's layout, spec §4.5).
//!
//! Parameters: `<prefix>.weight` [out, in], `<prefix>.bias` `[out]` (optional).

use crate::init::Init;
use autodiff::{ParamId, Params, Tape, Var};
use rand::Rng;
use serde::{Deserialize, Serialize};

/// Configuration of a [`Linear`] layer.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LinearConfig {
    /// Input features (`in` of W [out, in]).
    pub in_features: usize,
    /// Output features.
    pub out_features: usize,
    /// Whether the layer adds a bias.
    #[serde(default = "yes")]
    pub bias: bool,
    /// Initialisation scheme (PyTorch's default unless stated).
    #[serde(default)]
    pub init: Init,
}

fn yes() -> bool {
    true
}

impl LinearConfig {
    /// `in → out` with bias and PyTorch's default init.
    pub fn new(in_features: usize, out_features: usize) -> Self {
        Self {
            in_features,
            out_features,
            bias: true,
            init: Init::Default,
        }
    }

    pub fn no_bias(self) -> Self {
        Self {
            bias: false,
            ..self
        }
    }

    pub fn with_init(self, init: Init) -> Self {
        Self { init, ..self }
    }
}

/// A fully connected layer.
#[derive(Clone, Debug)]
pub struct Linear {
    pub cfg: LinearConfig,
    pub weight: ParamId,
    pub bias: Option<ParamId>,
}

impl Linear {
    /// Register `<prefix>.weight` (and `<prefix>.bias`) in `params`.
    ///
    /// # Panics
    /// If a name is already registered.
    #[track_caller]
    pub fn new<R: Rng + ?Sized>(
        cfg: &LinearConfig,
        params: &mut Params,
        prefix: &str,
        rng: &mut R,
    ) -> Self {
        let (fi, fo) = (cfg.in_features, cfg.out_features);
        let (weight, bias) = cfg
            .init
            .register(params, prefix, &[fo, fi], (fi, fo), cfg.bias, rng);
        Self {
            cfg: *cfg,
            weight,
            bias,
        }
    }

    /// x [N, in] → [N, out].
    ///
    /// # Panics
    /// If x is not [N, in_features].
    #[track_caller]
    pub fn forward(&self, tape: &mut Tape, params: &Params, x: Var) -> Var {
        let w = tape.param(params, self.weight);
        let b = self.bias.map(|b| tape.param(params, b));
        tape.linear(x, w, b)
    }
}
