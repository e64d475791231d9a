//! Module-level gradient checks by a directional derivative
//! (`autodiff::gradcheck::check_directional`): whole networks built directly
//! from tape ops, with parameters registered here.

use autodiff::gradcheck::{check_directional, CheckOptions};
use autodiff::{BnMode, ParamId, Params, Tape, Tensor, Var};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// The shared encoder E (spec §4.1): 3 × {conv 3×3 stride 2 pad 1, no bias →
/// BN2d (train) → ReLU}, channels 12 → 32 → 32 → 64.
/// How each block ends after its batch norm.
#[derive(Clone, Copy, Debug)]
enum Act {
    /// `batch_norm_relu` (what the agents use).
    FusedRelu,
    /// `batch_norm` then `relu`.
    Relu,
    /// No ReLU: a smooth network.
    Identity,
}

struct Encoder {
    layers: Vec<[ParamId; 5]>,
}

impl Encoder {
    fn new(params: &mut Params, rng: &mut ChaCha8Rng) -> Self {
        let mut layers = Vec::new();
        for (i, (cin, cout)) in [(12, 32), (32, 32), (32, 64)].into_iter().enumerate() {
            // Kaiming-normal scale keeps the activations of order 1.
            let std = (2.0 / (cin * 9) as f32).sqrt();
            let w = params.add(
                &format!("enc.{i}.conv.w"),
                Tensor::normal(&[cout, cin, 3, 3], 0.0, std, rng),
            );
            // γ, β away from their init so the check covers the general case.
            let g = params.add(
                &format!("enc.{i}.bn.gamma"),
                Tensor::uniform(&[cout], 0.5, 1.5, rng),
            );
            let b = params.add(
                &format!("enc.{i}.bn.beta"),
                Tensor::uniform(&[cout], -0.5, 0.5, rng),
            );
            let rm = params.add_buffer(&format!("enc.{i}.bn.running_mean"), Tensor::zeros(&[cout]));
            let rv = params.add_buffer(&format!("enc.{i}.bn.running_var"), Tensor::ones(&[cout]));
            layers.push([w, g, b, rm, rv]);
        }
        Self { layers }
    }

    fn forward(&self, t: &mut Tape, p: &Params, mut h: Var, act: Act) -> Var {
        for &[w, g, b, rm, rv] in &self.layers {
            let (wv, gv, bv) = (t.param(p, w), t.param(p, g), t.param(p, b));
            h = t.conv2d(h, wv, None, 2, 1);
            let mode = BnMode::Train {
                running_mean: rm,
                running_var: rv,
            };
            h = match act {
                Act::FusedRelu => t.batch_norm_relu(h, gv, bv, mode, 1e-5),
                Act::Relu => {
                    let z = t.batch_norm(h, gv, bv, mode, 1e-5);
                    t.relu(z)
                }
                Act::Identity => t.batch_norm(h, gv, bv, mode, 1e-5),
            };
        }
        h
    }
}

fn encoder_check(act: Act, eps: f32, tol: f64) -> autodiff::gradcheck::CheckReport {
    let mut rng = ChaCha8Rng::seed_from_u64(42);
    let mut params = Params::new();
    let enc = Encoder::new(&mut params, &mut rng);
    // Images are constants (no input gradient), as in the agents.
    let images = Tensor::uniform(&[2, 12, 56, 56], 0.0, 1.0, &mut rng);
    let f = move |t: &mut Tape, p: &Params, _: &[Var]| {
        let x = t.input(images.clone());
        let y = enc.forward(t, p, x, act);
        assert_eq!(t.shape(y), &[2, 64, 7, 7]);
        y
    };
    let opts = CheckOptions {
        eps,
        tol,
        ..CheckOptions::default()
    };
    let rep = check_directional(&params, &[], f, &opts);
    eprintln!("encoder {act:?} eps={eps}: {}", rep.worst);
    rep
}

/// The encoder as the agents run it, on [2, 12, 56, 56].
///
/// Step 1e-4, not the default 1e-3: the direction is U(−1, 1) on conv
/// weights of scale ~0.1, so a 1e-3 step moves the pre-activations by ~1 %
/// and a few hundred of the 56 000 ReLU inputs cross zero, each adding up to
/// its whole slope to the central difference (measured: 6.6 % at 1e-3, 1.7 %
/// at 3e-4, 0.3 % at 1e-4 — shrinking with the step, as kinks do, while the
/// same network without ReLU passes at 1e-3, below).
#[test]
///
/// One direction per tensor (9 tensors) with the Richardson stencil: the
/// conv weights' directions still cross kinks (measured 6.2e-2 on
/// enc.1.conv.w), so the tolerance is 0.1 here; the same chain without
/// ReLU holds 3e-3 (below), and the fused ReLU matches the composed one
/// to 1e-5 (`encoder_fused_relu_matches_composed`).
fn shared_encoder_directional_derivative() {
    encoder_check(Act::FusedRelu, 1e-4, 0.1).assert_ok("encoder directional");
    encoder_check(Act::Relu, 1e-4, 0.1).assert_ok("encoder-composed directional");
}

/// The same conv → BN chain without the ReLUs, at step 1e-3: measured
/// 1.0e-3 on enc.0.bn.gamma (train-mode BN over 2 images), hence 3e-3.
#[test]
fn shared_encoder_without_relu_directional_derivative() {
    encoder_check(Act::Identity, 1e-3, 3e-3).assert_ok("encoder-no-relu directional");
}

/// Forward and every parameter gradient of the encoder are bit-identical on
/// local rayon pools of 1 and 2 threads (fixed chunking everywhere).
#[test]
fn encoder_is_bit_identical_across_thread_counts() {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let mut params = Params::new();
    let enc = Encoder::new(&mut params, &mut rng);
    let images = Tensor::uniform(&[3, 12, 56, 56], 0.0, 1.0, &mut rng);
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .expect("a local thread pool");
        pool.install(|| {
            let mut t = Tape::new();
            let x = t.input(images.clone());
            let y = enc.forward(&mut t, &params, x, Act::FusedRelu);
            let seed = Tensor::uniform(t.shape(y), -1.0, 1.0, &mut ChaCha8Rng::seed_from_u64(8));
            let out = t.value(y).clone();
            let grads = t.backward_with(y, seed);
            let stats: Vec<Vec<f32>> = t
                .bn_updates
                .iter()
                .flat_map(|u| [u.batch_mean.clone(), u.batch_var_unbiased.clone()])
                .collect();
            (out, grads.params, stats)
        })
    };
    let (one, two) = (run(1), run(2));
    assert_eq!(
        one.1.len(),
        9,
        "every conv weight, gamma and beta has a gradient"
    );
    assert!(one == two, "encoder results depend on the thread count");
}

/// Forward and backward of the encoder repeated on one reused tape (2
/// threads): later steps get pooled buffers holding the earlier step's
/// values, and every result is bit-identical to the first step's.
#[test]
fn encoder_fwd_bwd_is_bit_identical_over_runs_on_a_reused_tape() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let mut params = Params::new();
    let enc = Encoder::new(&mut params, &mut rng);
    let images = Tensor::uniform(&[5, 12, 56, 56], 0.0, 1.0, &mut rng);
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(2)
        .build()
        .expect("a local thread pool");
    let mut t = Tape::new();
    let mut run = || {
        pool.install(|| {
            t.clear();
            let x = t.input(images.clone());
            let y = enc.forward(&mut t, &params, x, Act::FusedRelu);
            let seed = Tensor::uniform(t.shape(y), -1.0, 1.0, &mut ChaCha8Rng::seed_from_u64(12));
            let out = t.value(y).clone();
            (out, t.backward_with(y, seed).params)
        })
    };
    let first = run();
    for step in 1..3 {
        assert!(run() == first, "step {step} differs from the first");
    }
}

/// The encoder with `batch_norm_relu` against `batch_norm` + `relu`:
/// forward and every parameter gradient agree to 1e-5 relative.
#[test]
fn encoder_fused_matches_composed() {
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let mut params = Params::new();
    let enc = Encoder::new(&mut params, &mut rng);
    let images = Tensor::uniform(&[2, 12, 56, 56], 0.0, 1.0, &mut rng);
    let run = |act: Act| {
        let mut t = Tape::new();
        let x = t.input(images.clone());
        let y = enc.forward(&mut t, &params, x, act);
        let seed = Tensor::uniform(t.shape(y), -1.0, 1.0, &mut ChaCha8Rng::seed_from_u64(10));
        let out = t.value(y).clone();
        (out, t.backward_with(y, seed).params)
    };
    let (fused, composed) = (run(Act::FusedRelu), run(Act::Relu));
    let close = |a: &Tensor, b: &Tensor, what: &str| {
        for (u, v) in a.data().iter().zip(b.data()) {
            let rel = (u - v).abs() / 1f32.max(u.abs()).max(v.abs());
            assert!(rel < 1e-5, "encoder fused vs composed, {what}: {u} vs {v}");
        }
    };
    close(&fused.0, &composed.0, "forward");
    assert_eq!(fused.1.len(), composed.1.len());
    for ((id, a), (_, b)) in fused.1.iter().zip(&composed.1) {
        close(a, b, params.name(*id));
    }
}
