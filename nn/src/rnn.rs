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
use autodiff::{CellWeights, ParamId, Params, Tape, Var};
use rand::Rng;
use serde::{Deserialize, Serialize};
use std::sync::{Arc, Mutex};
use tensor::sgemm::PackedA;
use tensor::Tensor;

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

    fn vars(&self, tape: &mut Tape, params: &Params) -> CellWeights {
        [self.w_ih, self.w_hh, self.b_ih, self.b_hh]
            .map(|id| tape.param(params, id))
            .into()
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
    /// W_ih and W_hh packed for the single no-grad steps of acting (see
    /// [`Lstm::forward_time_major`]).
    step_cache: StepCache,
}

/// W_ih and W_hh packed for our GEMM kernel ([`tensor::sgemm::PackedA`]),
/// with the shared parameter values they were packed from.
///
/// Why the handles tell whether the packing is current: a [`Params`] value
/// changes only through `Params::get_mut` (copy-on-write, and this cache's
/// handle keeps the old value shared, so the write lands in a new
/// allocation) or `Params::set` (a new allocation). Both leave the stored
/// handle pointing at the old value, which the cache keeps alive, so
/// pointer equality with the current handle means the values are the ones
/// packed.
struct PackedStep {
    w_ih: Arc<Tensor>,
    w_hh: Arc<Tensor>,
    p_ih: PackedA,
    p_hh: PackedA,
}

/// The [`PackedStep`] of one [`Lstm`]; a clone starts empty.
#[derive(Default)]
struct StepCache(Mutex<Option<PackedStep>>);

impl Clone for StepCache {
    fn clone(&self) -> Self {
        Self::default()
    }
}

impl std::fmt::Debug for StepCache {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let packed = self.0.lock().map(|g| g.is_some()).unwrap_or(false);
        write!(f, "StepCache {{ packed: {packed} }}")
    }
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
            step_cache: StepCache::default(),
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
        let w = self.weights.vars(tape, params);
        let (h, c) = tape.lstm_cell(x, state.h, state.c, w);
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
    ///
    /// A single step on a no-grad tape (acting) whose product is large
    /// enough for our GEMM kernel runs as `W_ih·xᵀ + W_hh·hᵀ` on W_ih and
    /// W_hh packed once and kept until the parameters change (see
    /// [`PackedStep`]): the 32-actor step of the paper's 1024-unit LSTM then
    /// skips faer's packing of 22 MB of weights per call. Same values up to
    /// rounding (a different summation order); deterministic either way.
    #[track_caller]
    pub fn forward_time_major(
        &self,
        tape: &mut Tape,
        params: &Params,
        x: Var,
        state: LstmState,
        keep: Option<&[f32]>,
    ) -> (Var, LstmState) {
        if self.packed_step_applies(tape, x, state) {
            return self.step_packed(tape, params, x, state, keep);
        }
        let w = self.weights.vars(tape, params);
        let gi = tape.linear(x, w.w_ih, Some(w.b_ih));
        let (hs, h, c) = tape.lstm_seq(gi, w.w_hh, Some(w.b_hh), state.h, state.c, keep);
        (hs, LstmState { h, c })
    }

    /// Whether [`Lstm::forward_time_major`] takes the packed single-step
    /// path: no gradient, one step (x has as many rows as the state), our
    /// GEMM kernel available, and a product above its size threshold.
    fn packed_step_applies(&self, tape: &Tape, x: Var, state: LstmState) -> bool {
        let (i, h) = (self.cfg.input_size, self.cfg.hidden_size);
        let b = tape.shape(state.h)[0];
        !tape.grad_enabled()
            && tape.shape(x) == [b, i]
            && tensor::sgemm::available()
            && 4 * h * (i + h) * b >= tensor::matmul::SGEMM_MIN
    }

    /// One no-grad step with packed weights: the pre-activations
    /// `x·W_ihᵀ + (keep ⊙ h)·W_hhᵀ + b_ih + b_hh`, computed as `[4H, B]` and
    /// stored transposed, then the fused gate kernel. Returns (h′ as the
    /// one-step sequence, (h′, c′)).
    fn step_packed(
        &self,
        tape: &mut Tape,
        params: &Params,
        x: Var,
        state: LstmState,
        keep: Option<&[f32]>,
    ) -> (Var, LstmState) {
        let (i, hd) = (self.cfg.input_size, self.cfg.hidden_size);
        let g = 4 * hd;
        let b = tape.shape(state.h)[0];
        assert!(
            tape.shape(x) == [b, i]
                && tape.shape(state.h) == [b, hd]
                && tape.shape(state.c) == [b, hd]
                && keep.is_none_or(|k| k.len() == b),
            "Lstm::step_packed: x {:?}, h {:?}, c {:?}, keep {:?} for [B {b}, I {i}], H {hd}",
            tape.shape(x),
            tape.shape(state.h),
            tape.shape(state.c),
            keep.map(<[f32]>::len)
        );
        let threads = tensor::par::par_threads(tensor::par::faer_par(g * (i + hd) * b));
        let (w_ih, w_hh) = (
            params.get_arc(self.weights.w_ih),
            params.get_arc(self.weights.w_hh),
        );
        let mut cache = self
            .step_cache
            .0
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        let current = cache
            .as_ref()
            .is_some_and(|p| Arc::ptr_eq(&p.w_ih, &w_ih) && Arc::ptr_eq(&p.w_hh, &w_hh));
        if !current {
            // Reuse the old buffers' memory (no fresh pages per refresh).
            let (mut p_ih, mut p_hh) = cache
                .take()
                .map_or_else(|| (PackedA::new(), PackedA::new()), |p| (p.p_ih, p.p_hh));
            p_ih.repack(w_ih.data(), g, i, true, threads);
            p_hh.repack(w_hh.data(), g, hd, true, threads);
            *cache = Some(PackedStep {
                w_ih,
                w_hh,
                p_ih,
                p_hh,
            });
        }
        let packed = cache.as_ref().expect("packed just above");
        // The state with reset rows zeroed (copies only when some row resets).
        let (hk, ck) = match keep {
            None => (state.h, state.c),
            Some(k) => {
                let (mut hk, mut ck) = (tape.alloc_copy(state.h), tape.alloc_copy(state.c));
                for ((hr, cr), &kv) in hk
                    .data_mut()
                    .chunks_exact_mut(hd)
                    .zip(ck.data_mut().chunks_exact_mut(hd))
                    .zip(k)
                {
                    hr.iter_mut().for_each(|v| *v *= kv);
                    cr.iter_mut().for_each(|v| *v *= kv);
                }
                (tape.input(hk), tape.input(ck))
            }
        };
        // preᵀ [4H, B] = W_ih · xᵀ + W_hh · hᵀ.
        let mut pre_t = tape.alloc(&[g, b]);
        let out = pre_t.data_mut().as_mut_ptr();
        for (w, v, cols, accumulate) in [
            (&packed.p_ih, tape.value(x), i, false),
            (&packed.p_hh, tape.value(hk), hd, true),
        ] {
            // SAFETY: the packed matrices are [4H, I] and [4H, H]; x is
            // [B, I] and hk [B, H] (checked above), read transposed with row
            // stride 1 and column stride I or H; `pre_t` holds 4H · B values.
            unsafe {
                tensor::sgemm::sgemm_packed(
                    w,
                    b,
                    1.0,
                    tensor::sgemm::Strided {
                        ptr: v.data().as_ptr(),
                        rs: 1,
                        cs: cols,
                    },
                    out,
                    b,
                    accumulate,
                    threads,
                );
            }
        }
        drop(cache);
        let mut pre = tape.alloc(&[b, g]);
        tensor::matmul::transpose(pre.data_mut(), pre_t.data(), g, b);
        let (bi, bh) = (params.get(self.weights.b_ih), params.get(self.weights.b_hh));
        let bias: Vec<f32> = bi
            .data()
            .iter()
            .zip(bh.data())
            .map(|(p, q)| p + q)
            .collect();
        for row in pre.data_mut().chunks_exact_mut(g) {
            row.iter_mut().zip(&bias).for_each(|(v, &bv)| *v += bv);
        }
        let mut h_out = tape.alloc(&[b, hd]);
        let mut c_out = tape.alloc(&[b, hd]);
        tensor::rnn::lstm_fwd(
            c_out.data_mut(),
            h_out.data_mut(),
            tensor::rnn::Pre {
                gi: pre.data(),
                gh: None,
            },
            tape.value(ck).data(),
            b,
            hd,
        );
        // Scratch on the tape too, so its buffers go back to the pool on clear.
        tape.input(pre_t);
        tape.input(pre);
        let h = tape.input(h_out);
        let c = tape.input(c_out);
        (h, LstmState { h, c })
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
        let w = self.weights.vars(tape, params);
        tape.gru_cell(x, h, w)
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
        let w = self.weights.vars(tape, params);
        let gi = tape.linear(x, w.w_ih, Some(w.b_ih));
        let h0 = h0.unwrap_or_else(|| self.zero_state(tape, batch));
        tape.gru_seq(gi, w.w_hh, Some(w.b_hh), h0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn close(a: &Tensor, b: &Tensor, what: &str) {
        assert_eq!(a.shape(), b.shape(), "{what}: shapes");
        for (k, (x, y)) in a.data().iter().zip(b.data()).enumerate() {
            assert!(
                (x - y).abs() <= 1e-5 * (1.0 + y.abs()),
                "{what}[{k}]: packed {x} vs sequence {y}"
            );
        }
    }

    /// (h′, c′) of one step by the sequence path (a recording tape) and by
    /// the packed path, from the same inputs.
    fn both(
        lstm: &Lstm,
        p: &Params,
        x: &Tensor,
        h: &Tensor,
        c: &Tensor,
        keep: Option<&[f32]>,
    ) -> [(Tensor, Tensor); 2] {
        let mut seq = Tape::new();
        let st = LstmState {
            h: seq.input(h.clone()),
            c: seq.input(c.clone()),
        };
        let xv = seq.input(x.clone());
        let (_, s) = lstm.forward_time_major(&mut seq, p, xv, st, keep);
        let mut ng = Tape::no_grad();
        let st = LstmState {
            h: ng.input(h.clone()),
            c: ng.input(c.clone()),
        };
        let xv = ng.input(x.clone());
        let (hs, s2) = lstm.step_packed(&mut ng, p, xv, st, keep);
        assert_eq!(hs, s2.h, "the one-step sequence is h′");
        [
            (seq.value(s.h).clone(), seq.value(s.c).clone()),
            (ng.value(s2.h).clone(), ng.value(s2.c).clone()),
        ]
    }

    /// The packed single step matches the sequence path, with and without
    /// reset rows, and repacks after the weights change (both ways they can:
    /// copy-on-write through `get_mut`, and `set`).
    #[test]
    fn packed_step_matches_the_sequence_path_and_follows_weight_changes() {
        if !tensor::sgemm::available() {
            eprintln!("skipped: this CPU has no AVX2 + FMA, so the packed step never runs");
            return;
        }
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let mut p = Params::new();
        // 13 rows of a 6-row register tile and 3 columns: every tail.
        let (i, hd, b) = (7, 13, 3);
        let lstm = Lstm::new(&RnnConfig::new(i, hd), &mut p, "l", &mut rng);
        let x = Tensor::uniform(&[b, i], -1.0, 1.0, &mut rng);
        let h = Tensor::uniform(&[b, hd], -1.0, 1.0, &mut rng);
        let c = Tensor::uniform(&[b, hd], -1.0, 1.0, &mut rng);
        let keep = [1.0, 0.0, 1.0];
        for k in [None, Some(&keep[..])] {
            let [(hs, cs), (hp, cp)] = both(&lstm, &p, &x, &h, &c, k);
            close(&hp, &hs, "h′");
            close(&cp, &cs, "c′");
        }
        let before = both(&lstm, &p, &x, &h, &c, None)[1].0.clone();
        p.get_mut(lstm.weights.w_hh).data_mut()[0] += 0.5;
        let [(hs, _), (hp, _)] = both(&lstm, &p, &x, &h, &c, None);
        close(&hp, &hs, "h′ after get_mut");
        assert_ne!(hp.data(), before.data(), "the changed W_hh was used");
        let w = Tensor::uniform(&[4 * hd, i], -1.0, 1.0, &mut rng);
        p.set(lstm.weights.w_ih, w);
        let [(hs, cs), (hp, cp)] = both(&lstm, &p, &x, &h, &c, None);
        close(&hp, &hs, "h′ after set");
        close(&cp, &cs, "c′ after set");
    }

    /// Acting's step (the paper's sizes, 32 actors, no gradient) takes the
    /// packed path; a recording tape or a multi-step sequence does not.
    #[test]
    fn packed_step_applies_only_to_single_no_grad_steps() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(6);
        let mut p = Params::new();
        let lstm = Lstm::new(&RnnConfig::new(321, 1024), &mut p, "l", &mut rng);
        let vars = |t: &mut Tape, rows: usize| {
            let x = t.input(Tensor::zeros(&[rows, 321]));
            let h = t.input(Tensor::zeros(&[32, 1024]));
            let c = t.input(Tensor::zeros(&[32, 1024]));
            (x, LstmState { h, c })
        };
        let mut ng = Tape::no_grad();
        let (x, st) = vars(&mut ng, 32);
        assert_eq!(
            lstm.packed_step_applies(&ng, x, st),
            tensor::sgemm::available()
        );
        let (x, st) = vars(&mut ng, 64);
        assert!(!lstm.packed_step_applies(&ng, x, st), "two steps");
        let mut rec = Tape::new();
        let (x, st) = vars(&mut rec, 32);
        assert!(!lstm.packed_step_applies(&rec, x, st), "recording tape");
    }
}
