//! `Conv2d`: cross-correlation with zero padding, weight [out, in, k, k]
//! (PyTorch's convention, spec §4.5).
//!
//! Parameters: `<prefix>.weight` [O, C, k, k], `<prefix>.bias` `[O]` (optional).

use crate::init::Init;
use autodiff::{ParamId, Params, Tape, Var};
use rand::Rng;
use serde::{Deserialize, Serialize};

/// Configuration of a [`Conv2d`] layer (square kernels, as every layer of
/// the spec uses).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Conv2dConfig {
    /// Input channels C.
    pub in_channels: usize,
    /// Output channels O.
    pub out_channels: usize,
    /// Kernel height and width k.
    pub kernel_size: usize,
    /// Stride (both axes).
    #[serde(default = "one")]
    pub stride: usize,
    /// Zero padding on every side.
    #[serde(default)]
    pub padding: usize,
    /// Whether the layer adds a bias.
    #[serde(default = "yes")]
    pub bias: bool,
    /// Initialisation scheme (fan_in = C·k², fan_out = O·k²).
    #[serde(default)]
    pub init: Init,
}

fn one() -> usize {
    1
}
fn yes() -> bool {
    true
}

impl Conv2dConfig {
    /// `in → out` channels, k×k kernel, stride 1, no padding, with bias.
    pub fn new(in_channels: usize, out_channels: usize, kernel_size: usize) -> Self {
        Self {
            in_channels,
            out_channels,
            kernel_size,
            stride: 1,
            padding: 0,
            bias: true,
            init: Init::Default,
        }
    }

    pub fn stride(self, stride: usize) -> Self {
        Self { stride, ..self }
    }

    pub fn padding(self, padding: usize) -> Self {
        Self { padding, ..self }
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

    /// Output side for an input side `n`: (n + 2·padding − k) / stride + 1.
    pub fn out_size(&self, n: usize) -> usize {
        (n + 2 * self.padding - self.kernel_size) / self.stride + 1
    }
}

/// A 2-d convolution layer.
#[derive(Clone, Debug)]
pub struct Conv2d {
    pub cfg: Conv2dConfig,
    pub weight: ParamId,
    pub bias: Option<ParamId>,
}

impl Conv2d {
    /// Register `<prefix>.weight` (and `<prefix>.bias`).
    #[track_caller]
    pub fn new<R: Rng + ?Sized>(
        cfg: &Conv2dConfig,
        params: &mut Params,
        prefix: &str,
        rng: &mut R,
    ) -> Self {
        let (c, o, k) = (cfg.in_channels, cfg.out_channels, cfg.kernel_size);
        let (fan_in, fan_out) = (c * k * k, o * k * k);
        let shape = [o, c, k, k];
        let (weight, bias) =
            cfg.init
                .register(params, prefix, &shape, (fan_in, fan_out), cfg.bias, rng);
        Self {
            cfg: *cfg,
            weight,
            bias,
        }
    }

    /// x [N, C, H, W] → [N, O, out_size(H), out_size(W)].
    ///
    /// # Panics
    /// If x does not have `in_channels` channels (see `Tape::conv2d`).
    #[track_caller]
    pub fn forward(&self, tape: &mut Tape, params: &Params, x: Var) -> Var {
        let w = tape.param(params, self.weight);
        let b = self.bias.map(|b| tape.param(params, b));
        tape.conv2d(x, w, b, self.cfg.stride, self.cfg.padding)
    }
}
