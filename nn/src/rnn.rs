//! Recurrent layers: [`Lstm`] and [`Gru`] (PyTorch's `LSTMCell` / `GRUCell`
//! conventions, spec §4.5), each usable one step at a time (`step`) or
//! unrolled over a batch-first sequence [B, T, I] (`forward`).
//!
//! Parameters: `<prefix>.w_ih` [G·H, I], `<prefix>.w_hh` [G·H, H],
//! `<prefix>.b_ih`, `<prefix>.b_hh` [G·H] with G = 4 gate blocks (i, f, g, o)
//! for the LSTM and 3 (r, z, n) for the GRU. Init: every weight and bias
//! U(−1/√H, 1/√H), PyTorch's default.
//!
//! The unroll computes the input projection x·W_ihᵀ + b_ih for all T steps in
//! one GEMM over B·T rows (the cuDNN trick), then runs all steps in one
//! sequence node (`Tape::lstm_seq` / `Tape::gru_seq`: one recurrent GEMM and
//! one fused gate pass per step, BPTT inside the node). The sequence kernels
//! are time-major (row t·B + b); `forward_time_major` takes and returns that
//! layout directly, `forward` wraps it for batch-first [B, T, ·] tensors.

use crate::init::{join, uniform_sym};
use autodiff::{ParamId, Params, Tape, Var};
use rand::Rng;
use serde::{Deserialize, Serialize};

/// Configuration of an [`Lstm`] or a [`Gru`].
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RnnConfig {
    /// Input features I.
    pub input_size: usize,
    /// Hidden features H.
    pub hidden_size: usize,
}

/// Configuration of an [`Lstm`].
pub type LstmConfig = RnnConfig;
/// Configuration of a [`Gru`].
pub type GruConfig = RnnConfig;

impl RnnConfig {
    pub fn new(input_size: usize, hidden_size: usize) -> Self {
        Self {
            input_size,
            hidden_size,
        }
    }
}

/// The four parameters of a recurrent cell.
#[derive(Clone, Copy, Debug)]
pub struct RnnWeights {
    pub w_ih: ParamId,
    pub w_hh: ParamId,
    pub b_ih: ParamId,
    pub b_hh: ParamId,
}

impl RnnWeights {
    fn new<R: Rng + ?Sized>(
        cfg: &RnnConfig,
        gates: usize,
        params: &mut Params,
        prefix: &str,
        rng: &mut R,
    ) -> Self {
        let (i, h) = (cfg.input_size, cfg.hidden_size);
        let b = 1.0 / (h as f32).sqrt();
        let g = gates * h;
        // Registration order = PyTorch's parameter order.
        let w_ih = params.add(&join(prefix, "w_ih"), uniform_sym(&[g, i], b, rng));
        let w_hh = params.add(&join(prefix, "w_hh"), uniform_sym(&[g, h], b, rng));
        let b_ih = params.add(&join(prefix, "b_ih"), uniform_sym(&[g], b, rng));
        let b_hh = params.add(&join(prefix, "b_hh"), uniform_sym(&[g], b, rng));
        Self {
            w_ih,
            w_hh,
            b_ih,
            b_hh,
        }
    }

    fn vars(&self, tape: &mut Tape, params: &Params) -> [Var; 4] {
        [self.w_ih, self.w_hh, self.b_ih, self.b_hh].map(|id| tape.param(params, id))
    }
}

/// Batch-first x [B, T, I] → time-major [T·B, I].
#[track_caller]
fn to_time_major(tape: &mut Tape, what: &str, x: Var, input: usize) -> (Var, usize, usize) {
    let s = tape.shape(x).to_vec();
    assert!(
        s.len() == 3 && s[2] == input && s[1] > 0,
        "{what}: input {s:?} must be [B, T, {input}] with T ≥ 1"
    );
    let (b, t) = (s[0], s[1]);
    let xt = tape.permute(x, &[1, 0, 2]);
    (tape.reshape(xt, &[t * b, input]), b, t)
}

/// Time-major hs [T·B, H] → batch-first [B, T, H].
fn to_batch_first(tape: &mut Tape, hs: Var, b: usize, t: usize) -> Var {
    let h = tape.shape(hs)[1];
    let hs = tape.reshape(hs, &[t, b, h]);
    tape.permute(hs, &[1, 0, 2])
}

/// Hidden and cell state of an [`Lstm`], both [B, H].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct LstmState {
    pub h: Var,
    pub c: Var,
}

/// An LSTM (cell + sequence unroll).
#[derive(Clone, Debug)]
pub struct Lstm {
    pub cfg: RnnConfig,
    pub weights: RnnWeights,
}

impl Lstm {
    /// Register `<prefix>.{w_ih, w_hh, b_ih, b_hh}` (4H rows, gates i, f, g, o).
    #[track_caller]
    pub fn new<R: Rng + ?Sized>(
        cfg: &RnnConfig,
        params: &mut Params,
        prefix: &str,
        rng: &mut R,
    ) -> Self {
        Self {
            cfg: *cfg,
            weights: RnnWeights::new(cfg, 4, params, prefix, rng),
        }
    }

    /// Zero h and c, [batch, H] each (constants, no gradient).
    pub fn zero_state(&self, tape: &mut Tape, batch: usize) -> LstmState {
        let shape = [batch, self.cfg.hidden_size];
        let h = tape.alloc_zeroed(&shape);
        let c = tape.alloc_zeroed(&shape);
        LstmState {
            h: tape.input(h),
            c: tape.input(c),
        }
    }

    /// One step: x [B, I] and the state → the next state.
    ///
    /// # Panics
    /// On shape mismatch (see `Tape::lstm_cell`).
    #[track_caller]
    pub fn step(&self, tape: &mut Tape, params: &Params, x: Var, state: LstmState) -> LstmState {
        let [w_ih, w_hh, b_ih, b_hh] = self.weights.vars(tape, params);
        let (h, c) = tape.lstm_cell(x, state.h, state.c, w_ih, w_hh, b_ih, b_hh);
        LstmState { h, c }
    }

    /// Unroll over x [B, T, I] (T ≥ 1) from `state` (zeros if `None`) →
    /// (all hidden states [B, T, H], final state).
    ///
    /// # Panics
    /// If x is not [B, T, input_size] with T ≥ 1, or `state` is not [B, H].
    #[track_caller]
    pub fn forward(
        &self,
        tape: &mut Tape,
        params: &Params,
        x: Var,
        state: Option<LstmState>,
    ) -> (Var, LstmState) {
        let (xt, b, t) = to_time_major(tape, "Lstm::forward", x, self.cfg.input_size);
        let st = state.unwrap_or_else(|| self.zero_state(tape, b));
        let (hs, st) = self.forward_time_major(tape, params, xt, st, None);
        (to_batch_first(tape, hs, b, t), st)
    }

    /// Unroll over time-major x [T·B, I] (row t·B + b) from `state` [B, H]
    /// → (all hidden states [T·B, H], final state). With `keep` [T·B] (0 or
    /// 1), row b's state is multiplied by `keep[t·B + b]` before step t
    /// (0 = reset to zero, e.g. after an episode end).
    ///
    /// # Panics
    /// If x is not [T·B, input_size] for the state's B, or `keep` has another length.
    #[track_caller]
    pub fn forward_time_major(
        &self,
        tape: &mut Tape,
        params: &Params,
        x: Var,
        state: LstmState,
        keep: Option<&[f32]>,
    ) -> (Var, LstmState) {
        let [w_ih, w_hh, b_ih, b_hh] = self.weights.vars(tape, params);
        let gi = tape.linear(x, w_ih, Some(b_ih));
        let (hs, h, c) = tape.lstm_seq(gi, w_hh, Some(b_hh), state.h, state.c, keep);
        (hs, LstmState { h, c })
    }
}

/// A GRU (cell + sequence unroll).
#[derive(Clone, Debug)]
pub struct Gru {
    pub cfg: RnnConfig,
    pub weights: RnnWeights,
}

impl Gru {
    /// Register `<prefix>.{w_ih, w_hh, b_ih, b_hh}` (3H rows, gates r, z, n).
    #[track_caller]
    pub fn new<R: Rng + ?Sized>(
        cfg: &RnnConfig,
        params: &mut Params,
        prefix: &str,
        rng: &mut R,
    ) -> Self {
        Self {
            cfg: *cfg,
            weights: RnnWeights::new(cfg, 3, params, prefix, rng),
        }
    }

    /// Zero h, [batch, H] (a constant, no gradient).
    pub fn zero_state(&self, tape: &mut Tape, batch: usize) -> Var {
        let h = tape.alloc_zeroed(&[batch, self.cfg.hidden_size]);
        tape.input(h)
    }

    /// One step: x [B, I], h [B, H] → h′.
    ///
    /// # Panics
    /// On shape mismatch (see `Tape::gru_cell`).
    #[track_caller]
    pub fn step(&self, tape: &mut Tape, params: &Params, x: Var, h: Var) -> Var {
        let [w_ih, w_hh, b_ih, b_hh] = self.weights.vars(tape, params);
        tape.gru_cell(x, h, w_ih, w_hh, b_ih, b_hh)
    }

    /// Unroll over x [B, T, I] (T ≥ 1) from `h0` (zeros if `None`) →
    /// (all hidden states [B, T, H], final hidden state).
    ///
    /// # Panics
    /// If x is not [B, T, input_size] with T ≥ 1, or `h0` is not [B, H].
    #[track_caller]
    pub fn forward(&self, tape: &mut Tape, params: &Params, x: Var, h0: Option<Var>) -> (Var, Var) {
        let (xt, b, t) = to_time_major(tape, "Gru::forward", x, self.cfg.input_size);
        let (hs, h) = self.forward_time_major(tape, params, xt, b, h0);
        (to_batch_first(tape, hs, b, t), h)
    }

    /// Unroll over time-major x [T·B, I] (row t·B + b) of `batch` sequences
    /// from `h0` (zeros if `None`) → (all hidden states [T·B, H], final h).
    ///
    /// # Panics
    /// If x is not [T·batch, input_size] or `h0` is not [batch, H].
    #[track_caller]
    pub fn forward_time_major(
        &self,
        tape: &mut Tape,
        params: &Params,
        x: Var,
        batch: usize,
        h0: Option<Var>,
    ) -> (Var, Var) {
        let [w_ih, w_hh, b_ih, b_hh] = self.weights.vars(tape, params);
        let gi = tape.linear(x, w_ih, Some(b_ih));
        let h0 = h0.unwrap_or_else(|| self.zero_state(tape, batch));
        tape.gru_seq(gi, w_hh, Some(b_hh), h0)
    }
}
