//! Weight initialisers (all take an explicit RNG) and the dotted-name helper.
//!
//! Schemes, with their source:
//! - PyTorch's default for `nn.Linear`, `nn.Conv2d`, `nn.LSTM`, `nn.GRU`:
//!   U(−b, b) with b = 1/√fan_in (or 1/√hidden for recurrent cells) — spec §4.5;
//! - Kaiming-normal, fan-out mode, N(0, gain²/fan_out) with ReLU gain √2, biases
//!   U(−0.08, 0.08): the original code's encoder/MLP layers — spec §4.1;
//! - N(0, 1) for embedding tables — PyTorch's `nn.Embedding`.
//!
//! Layers with a weight and an optional bias register both through
//! [`Init::register`].
//!
//! To add a scheme: a variant of [`Init`] (serde, documented) and its arm in
//! [`Init::weight`] / [`Init::bias`].

use autodiff::{ParamId, Params, Tensor};
use rand::Rng;
use serde::{Deserialize, Serialize};

/// `prefix.name`, or `name` alone when the prefix is empty.
pub fn join(prefix: &str, name: &str) -> String {
    if prefix.is_empty() {
        name.to_string()
    } else {
        format!("{prefix}.{name}")
    }
}

/// How a linear or convolution layer initialises its weight and bias.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize, Default)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Init {
    /// PyTorch's default: weight and bias ~ U(−1/√fan_in, 1/√fan_in).
    #[default]
    Default,
    /// Kaiming-normal in fan-out mode: weight ~ N(0, (gain/√fan_out)²) with
    /// fan_out = out_features (× kh·kw for a convolution); bias ~ U(−bias_bound, bias_bound).
    KaimingNormalFanOut {
        /// √2 for layers followed by ReLU (spec §4.1), 1 for FiLM / decoder linears.
        gain: f32,
        /// Half-width of the bias's uniform init (0.08 in spec §4.1).
        bias_bound: f32,
    },
}

impl Init {
    /// Spec §4.1's rule for encoder and MLP layers: ReLU gain √2, biases U(±0.08).
    pub fn kaiming_relu() -> Self {
        Init::KaimingNormalFanOut {
            gain: std::f32::consts::SQRT_2,
            bias_bound: 0.08,
        }
    }

    /// A weight of `shape` with the given fans.
    pub fn weight<R: Rng + ?Sized>(
        &self,
        shape: &[usize],
        fan_in: usize,
        fan_out: usize,
        rng: &mut R,
    ) -> Tensor {
        match *self {
            Init::Default => uniform_sym(shape, 1.0 / (fan_in as f32).sqrt(), rng),
            Init::KaimingNormalFanOut { gain, .. } => {
                Tensor::normal(shape, 0.0, gain / (fan_out as f32).sqrt(), rng)
            }
        }
    }

    /// A bias of `n` elements.
    pub fn bias<R: Rng + ?Sized>(&self, n: usize, fan_in: usize, rng: &mut R) -> Tensor {
        match *self {
            Init::Default => uniform_sym(&[n], 1.0 / (fan_in as f32).sqrt(), rng),
            Init::KaimingNormalFanOut { bias_bound, .. } => uniform_sym(&[n], bias_bound, rng),
        }
    }
}

impl Init {
    /// Register a layer's `<prefix>.weight` of `shape` and, with `bias`,
    /// `<prefix>.bias` of `shape[0]` elements (weight drawn first): the
    /// parameters of a linear or convolution layer, `fans` = (fan_in, fan_out).
    ///
    /// # Panics
    /// If a name is already registered.
    #[track_caller]
    pub fn register<R: Rng + ?Sized>(
        &self,
        params: &mut Params,
        prefix: &str,
        shape: &[usize],
        (fan_in, fan_out): (usize, usize),
        bias: bool,
        rng: &mut R,
    ) -> (ParamId, Option<ParamId>) {
        let w = self.weight(shape, fan_in, fan_out, rng);
        let weight = params.add(&join(prefix, "weight"), w);
        let bias =
            bias.then(|| params.add(&join(prefix, "bias"), self.bias(shape[0], fan_in, rng)));
        (weight, bias)
    }
}

/// U(−bound, bound) (a zero bound gives zeros).
pub fn uniform_sym<R: Rng + ?Sized>(shape: &[usize], bound: f32, rng: &mut R) -> Tensor {
    if bound > 0.0 {
        Tensor::uniform(shape, -bound, bound, rng)
    } else {
        Tensor::zeros(shape)
    }
}
