//! Optimisers and gradient utilities: [`Adam`] and [`clip_grad_norm`].
//!
//! Both follow PyTorch's definitions (spec §4.5), because the reference
//! hyperparameters (Adam eps 1e-12 / 1e-16, clip 0.5 / 10) were tuned there.
//! To add an optimiser: a `XConfig` (serde) + `X` with
//! `step(&mut self, &mut Params, &Gradients)` that skips buffers and
//! parameters without a gradient, and whose state can be checkpointed (see
//! `checkpoint.rs`, which reads and writes [`Adam`]'s state by name).

use autodiff::{Gradients, ParamId, ParamKind, Params};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use tensor::par::{CHUNK, ELEMENTWISE_MIN};

/// Hyperparameters of [`Adam`] (no weight decay).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AdamConfig {
    /// Learning rate.
    pub lr: f32,
    /// Decay of the first-moment estimate (β₁), kept in f64 like PyTorch's
    /// Python float, so that 1 − β₁ is formed before the cast to f32.
    #[serde(default = "default_beta1")]
    pub beta1: f64,
    /// Decay of the second-moment estimate (β₂); f64 for the same reason:
    /// `1.0 - 0.999f32` is 9.99987e-4, 1.3e-5 below PyTorch's `(float)(1 - 0.999)`.
    #[serde(default = "default_beta2")]
    pub beta2: f64,
    /// Added to √v̂ (after the square root, as PyTorch does); 1e-12 and 1e-16
    /// are the reference values, so it must not be absorbed into v.
    #[serde(default = "default_eps")]
    pub eps: f32,
}

fn default_beta1() -> f64 {
    0.9
}
fn default_beta2() -> f64 {
    0.999
}
fn default_eps() -> f32 {
    1e-8
}

impl AdamConfig {
    /// `lr` with PyTorch's defaults β = (0.9, 0.999), eps = 1e-8.
    pub fn new(lr: f32) -> Self {
        Self {
            lr,
            beta1: default_beta1(),
            beta2: default_beta2(),
            eps: default_eps(),
        }
    }

    /// The same config with another eps.
    pub fn with_eps(self, eps: f32) -> Self {
        Self { eps, ..self }
    }
}

/// Per-parameter Adam state: moments and the number of steps this parameter
/// has taken (per parameter, as in PyTorch, so a parameter that misses some
/// updates keeps its own bias correction).
#[derive(Debug, PartialEq)]
pub struct AdamState {
    /// First moment m, same length as the parameter.
    pub m: Vec<f32>,
    /// Second moment v, same length as the parameter.
    pub v: Vec<f32>,
    /// Steps taken so far (t in the bias corrections).
    pub step: u64,
}

impl Clone for AdamState {
    fn clone(&self) -> Self {
        Self {
            m: self.m.clone(),
            v: self.v.clone(),
            step: self.step,
        }
    }

    /// Copies into the existing moment buffers (no allocation when the
    /// sizes match): the keep-best snapshots of the supervised path copy
    /// the optimiser after every update.
    fn clone_from(&mut self, source: &Self) {
        self.m.clone_from(&source.m);
        self.v.clone_from(&source.v);
        self.step = source.step;
    }
}

impl AdamState {
    /// Zero moments for a parameter of `n` elements, before its first step.
    pub fn zeros(n: usize) -> Self {
        Self {
            m: vec![0.0; n],
            v: vec![0.0; n],
            step: 0,
        }
    }
}

/// Adam (Kingma & Ba 2015) in PyTorch's form:
/// m ← β₁m + (1−β₁)g, v ← β₂v + (1−β₂)g², θ ← θ − (lr/(1−β₁ᵗ)) · m / (√v/√(1−β₂ᵗ) + eps).
///
/// State is created lazily the first time a parameter receives a gradient and
/// is indexed by [`ParamId`], so one `Adam` belongs to one [`Params`].
#[derive(Debug)]
pub struct Adam {
    config: AdamConfig,
    state: Vec<Option<AdamState>>,
}

impl Clone for Adam {
    fn clone(&self) -> Self {
        Self {
            config: self.config,
            state: self.state.clone(),
        }
    }

    /// Reuses the moment buffers already held (see [`AdamState`]'s `clone_from`).
    fn clone_from(&mut self, source: &Self) {
        self.config = source.config;
        self.state.clone_from(&source.state);
    }
}

impl Adam {
    pub fn new(config: AdamConfig) -> Self {
        Self {
            config,
            state: Vec::new(),
        }
    }

    pub fn config(&self) -> &AdamConfig {
        &self.config
    }

    /// Change the learning rate (schedules); the moments are kept.
    pub fn set_lr(&mut self, lr: f32) {
        self.config.lr = lr;
    }

    /// State of parameter `id`, if it has taken a step (or was loaded).
    pub fn state(&self, id: ParamId) -> Option<&AdamState> {
        self.state.get(id.0).and_then(|s| s.as_ref())
    }

    /// Replace the state of `id` (checkpoint loading).
    pub fn set_state(&mut self, id: ParamId, state: AdamState) {
        if self.state.len() <= id.0 {
            self.state.resize(id.0 + 1, None);
        }
        self.state[id.0] = Some(state);
    }

    /// One update of every trainable parameter that has a gradient in `grads`.
    /// Buffers and parameters without a gradient are left untouched.
    ///
    /// # Panics
    /// If a gradient's shape differs from its parameter's, or a gradient is
    /// given for a buffer (both are programming errors upstream).
    #[track_caller]
    pub fn step(&mut self, params: &mut Params, grads: &Gradients) {
        let c = self.config;
        for (&id, g) in &grads.params {
            assert_eq!(
                params.kind(id),
                ParamKind::Trainable,
                "Adam::step: gradient given for buffer `{}`",
                params.name(id)
            );
            assert_eq!(
                params.get(id).shape(),
                g.shape(),
                "Adam::step: gradient of `{}` has shape {:?}, parameter {:?}",
                params.name(id),
                g.shape(),
                params.get(id).shape()
            );
            if self.state.len() <= id.0 {
                self.state.resize(id.0 + 1, None);
            }
            let st = self.state[id.0].get_or_insert_with(|| AdamState::zeros(g.numel()));
            st.step += 1;
            // Bias corrections in f64: 1 − β₂ᵗ is ~1e-3 at t = 1 and loses
            // digits in f32 exactly when it matters most.
            let t = st.step as i32;
            let bc1 = 1.0 - c.beta1.powi(t);
            let bc2_sqrt = (1.0 - c.beta2.powi(t)).sqrt();
            let step_size = (c.lr as f64 / bc1) as f32;
            let inv_bc2_sqrt = (1.0 / bc2_sqrt) as f32;
            let theta = params.get_mut(id).data_mut();
            // Each element on its own: any split gives the same bits.
            let k = AdamFactors::new(&c, step_size, inv_bc2_sqrt);
            if theta.len() >= ELEMENTWISE_MIN {
                theta
                    .par_chunks_mut(CHUNK)
                    .zip(g.data().par_chunks(CHUNK))
                    .zip(st.m.par_chunks_mut(CHUNK))
                    .zip(st.v.par_chunks_mut(CHUNK))
                    .for_each(|(((p, g), m), v)| adam_piece(p, g, m, v, k));
            } else {
                adam_piece(theta, g.data(), &mut st.m, &mut st.v, k);
            }
        }
    }
}

/// The per-element factors of one Adam step, each formed in f64 and then
/// cast to f32 once, as PyTorch casts its Python-float scalars.
#[derive(Clone, Copy, Debug, PartialEq)]
struct AdamFactors {
    b1: f32,
    one_minus_b1: f32,
    b2: f32,
    one_minus_b2: f32,
    eps: f32,
    step_size: f32,
    inv_bc2_sqrt: f32,
}

impl AdamFactors {
    fn new(c: &AdamConfig, step_size: f32, inv_bc2_sqrt: f32) -> Self {
        Self {
            b1: c.beta1 as f32,
            one_minus_b1: (1.0 - c.beta1) as f32,
            b2: c.beta2 as f32,
            one_minus_b2: (1.0 - c.beta2) as f32,
            eps: c.eps,
            step_size,
            inv_bc2_sqrt,
        }
    }
}

/// One piece of an Adam step with the factors `k`.
fn adam_piece(p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32], k: AdamFactors) {
    let AdamFactors {
        b1,
        one_minus_b1,
        b2,
        one_minus_b2,
        eps,
        step_size,
        inv_bc2_sqrt,
    } = k;
    for (((p, &gi), m), v) in p.iter_mut().zip(g).zip(m.iter_mut()).zip(v.iter_mut()) {
        *m = b1 * *m + one_minus_b1 * gi;
        *v = b2 * *v + one_minus_b2 * gi * gi;
        let denom = v.sqrt() * inv_bc2_sqrt + eps;
        *p -= step_size * *m / denom;
    }
}

/// Scale all parameter gradients so their global L2 norm is at most
/// `max_norm`; returns the norm *before* clipping.
///
/// The norm is accumulated in f64 in [`ParamId`] order, so it is the same on
/// every run. As in PyTorch, the scale is `max_norm / (norm + 1e-6)`, applied
/// when it is below 1 (i.e. the norm exceeds the bound). A non-finite norm is
/// returned as is and the gradients are left unscaled, so the caller can see
/// and report the divergence.
pub fn clip_grad_norm(grads: &mut Gradients, max_norm: f32) -> f32 {
    let norm = grad_norm(grads);
    let coef = max_norm as f64 / (norm + 1e-6);
    if norm.is_finite() && coef < 1.0 {
        let coef = coef as f32;
        for g in grads.params.values_mut() {
            tensor::par::pieces_mut(g.data_mut(), |x| x.iter_mut().for_each(|x| *x *= coef));
        }
    }
    norm as f32
}

/// Global L2 norm of the parameter gradients, accumulated in f64: each
/// gradient in pieces of [`NORM_PIECE`] elements (on the threads), the
/// pieces' sums added in id and piece order, so the result depends on the
/// shapes only, never on the thread count.
pub fn grad_norm(grads: &Gradients) -> f64 {
    let pieces: Vec<&[f32]> = grads
        .params
        .values()
        .flat_map(|g| g.data().chunks(NORM_PIECE))
        .collect();
    let sums: Vec<f64> = pieces.par_iter().map(|p| sum_squares_f64(p)).collect();
    sums.iter().sum::<f64>().sqrt()
}

/// Piece length of [`grad_norm`]'s fixed-order sum.
const NORM_PIECE: usize = 4 * CHUNK;

/// `Σ x²` in f64 over eight interleaved accumulators (lane `i` takes the
/// elements `i mod 8`), combined in lane order: a fixed order, so the result
/// never depends on threads, and independent chains the compiler vectorises
/// (one sequential f64 chain made the clip phase of an R2D2 update ~50 ms).
fn sum_squares_f64(x: &[f32]) -> f64 {
    let mut acc = [0f64; 8];
    let chunks = x.chunks_exact(8);
    let tail = chunks.remainder();
    for c in chunks {
        for (a, &v) in acc.iter_mut().zip(c) {
            *a += v as f64 * v as f64;
        }
    }
    for (a, &v) in acc.iter_mut().zip(tail) {
        *a += v as f64 * v as f64;
    }
    acc.iter().sum()
}

#[cfg(test)]
mod tests {
    use super::*;
    use autodiff::Tensor;

    #[test]
    fn sum_of_squares_matches_a_plain_f64_sum() {
        for n in [0usize, 1, 7, 8, 9, 100, 1027] {
            let x: Vec<f32> = (0..n)
                .map(|i| ((i * 37 % 101) as f32 - 50.0) * 0.013)
                .collect();
            let plain: f64 = x.iter().map(|&v| v as f64 * v as f64).sum();
            let got = sum_squares_f64(&x);
            assert!(
                (got - plain).abs() <= 1e-12 * (1.0 + plain),
                "n {n}: {got} vs {plain}"
            );
        }
    }

    #[test]
    fn config_defaults_from_toml_like_json() {
        let c: AdamConfig = serde_json::from_str(r#"{"lr": 0.001, "eps": 1e-16}"#).unwrap();
        assert_eq!(c, AdamConfig::new(1e-3).with_eps(1e-16));
    }

    /// The moment factors are PyTorch's: `1 − β` formed in f64 from the
    /// decimal β and then cast (0.001f32 for β₂ = 0.999), not `1 − 0.999f32`
    /// (9.99987e-4), which stores a second moment 1.3e-5 low in relative terms.
    #[test]
    fn moment_factors_are_formed_in_f64_then_cast() {
        let mut p = Params::new();
        let w = p.add("w", Tensor::from_vec(&[2], vec![0.0, 0.0]));
        let gv = [3.0f32, -0.5];
        let mut g = Gradients::default();
        g.params.insert(w, Tensor::from_vec(&[2], gv.to_vec()));
        let mut opt = Adam::new(AdamConfig::new(1e-3));
        opt.step(&mut p, &g);
        let st = opt.state(w).unwrap();
        for (i, &gi) in gv.iter().enumerate() {
            // Hand-computed: (1 − 0.9) = 0.1 and (1 − 0.999) = 0.001 in f64.
            assert_eq!(st.m[i], 0.1f32 * gi, "m[{i}]");
            assert_eq!(st.v[i], 0.001f32 * gi * gi, "v[{i}]");
            let f32_way = (1.0f32 - 0.999f32) * gi * gi;
            assert_ne!(st.v[i], f32_way, "v[{i}] is the f32 1 − β₂");
        }
        assert!(((1.0f32 - 0.999f32) / 0.001 - 1.0).abs() > 1e-5);
    }

    #[test]
    fn first_step_moves_by_lr_times_sign() {
        // At t = 1, m̂ = g and √v̂ = |g|, so every coordinate moves by lr·sign(g)
        // (up to eps) whatever the gradient's scale.
        let mut p = Params::new();
        let w = p.add("w", Tensor::from_vec(&[3], vec![1.0, 2.0, 3.0]));
        let mut g = Gradients::default();
        g.params
            .insert(w, Tensor::from_vec(&[3], vec![1e-6, -50.0, 0.0]));
        let mut opt = Adam::new(AdamConfig::new(0.1).with_eps(1e-16));
        opt.step(&mut p, &g);
        let d = p.get(w).data();
        assert!((d[0] - 0.9).abs() < 1e-6, "{d:?}");
        assert!((d[1] - 2.1).abs() < 1e-6, "{d:?}");
        assert_eq!(d[2], 3.0, "zero gradient with zero moments must not move");
        assert_eq!(opt.state(w).unwrap().step, 1);
    }

    /// Adam and the clip on a parameter large enough to run in parallel
    /// pieces: the same bits as the per-element formula, on 1 and 2 threads.
    #[test]
    fn parallel_step_and_clip_match_the_formula_bit_for_bit() {
        let n = ELEMENTWISE_MIN + 4099;
        let w0: Vec<f32> = (0..n)
            .map(|i| ((i * 13 % 97) as f32 - 48.0) * 0.01)
            .collect();
        let g0: Vec<f32> = (0..n)
            .map(|i| ((i * 29 % 89) as f32 - 44.0) * 0.3)
            .collect();
        let cfg = AdamConfig::new(0.01).with_eps(1e-8);
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| {
                let mut p = Params::new();
                let w = p.add("w", Tensor::from_vec(&[n], w0.clone()));
                let mut opt = Adam::new(cfg);
                for _ in 0..2 {
                    let mut g = Gradients::default();
                    g.params.insert(w, Tensor::from_vec(&[n], g0.clone()));
                    clip_grad_norm(&mut g, 0.5);
                    opt.step(&mut p, &g);
                }
                p.get(w).data().to_vec()
            })
        };
        // The formula, element by element (two steps, clipped gradient).
        let norm = g0
            .chunks(NORM_PIECE)
            .map(sum_squares_f64)
            .sum::<f64>()
            .sqrt();
        let coef = (0.5 / (norm + 1e-6)) as f32;
        let (mut want, mut m, mut v) = (w0.clone(), vec![0f32; n], vec![0f32; n]);
        for t in 1..=2 {
            let bc1 = 1.0 - cfg.beta1.powi(t);
            let step_size = (cfg.lr as f64 / bc1) as f32;
            let inv = (1.0 / (1.0 - cfg.beta2.powi(t)).sqrt()) as f32;
            let (b1, b2) = (cfg.beta1 as f32, cfg.beta2 as f32);
            let (c1, c2) = ((1.0 - cfg.beta1) as f32, (1.0 - cfg.beta2) as f32);
            for i in 0..n {
                let gi = g0[i] * coef;
                m[i] = b1 * m[i] + c1 * gi;
                v[i] = b2 * v[i] + c2 * gi * gi;
                want[i] -= step_size * m[i] / (v[i].sqrt() * inv + cfg.eps);
            }
        }
        let plain = g0.iter().map(|&v| v as f64 * v as f64).sum::<f64>().sqrt();
        assert!((norm - plain).abs() <= 1e-12 * plain, "{norm} vs {plain}");
        for threads in [1, 2] {
            let got = run(threads);
            let same = got
                .iter()
                .zip(&want)
                .all(|(a, b)| a.to_bits() == b.to_bits());
            assert!(same, "{threads} thread(s): differs from the formula");
        }
    }
}
