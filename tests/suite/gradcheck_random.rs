//! Gradient checks and properties of the random family: Gumbel-softmax with
//! fixed noise (soft path gradient-checked; the straight-through op's forward
//! is the one-hot of the soft sample's argmax and its backward is the soft
//! path's), the eval path (plain argmax), dropout with a fixed seed, and the
//! Gumbel noise sampler.

use autodiff::gradcheck::{check, CheckOptions};
use autodiff::ops::random::gumbel_noise;
use autodiff::{Params, Tape, Tensor, Var};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn rng(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed)
}

const N: usize = 3;
const C: usize = 5;

fn fixed() -> (Tensor, Tensor, Tensor) {
    let logits = Tensor::uniform(&[N, C], -2.0, 2.0, &mut rng(1));
    let noise = gumbel_noise(&[N, C], &mut rng(2));
    let tau = Tensor::uniform(&[N, 1], 0.5, 1.5, &mut rng(3));
    (logits, noise, tau)
}

#[test]
fn gumbel_softmax_soft_path_logits_and_tau() {
    let (logits, noise, tau) = fixed();
    let f = |t: &mut Tape, _: &Params, v: &[Var]| t.gumbel_softmax(v[0], &noise, v[1]);
    // Softmax outputs of O(1) with gradients down to 1e-4: the rounding of
    // the outputs limits the numeric slope to ~1e-3 of the largest
    // gradient (measured 1.1e-3).
    let opts = CheckOptions {
        tol: 3e-3,
        ..CheckOptions::default()
    };
    check(&Params::new(), &[logits, tau], f, &opts).assert_ok("gumbel_softmax soft");
}

#[test]
fn gumbel_st_forward_is_one_hot_of_soft_argmax_and_backward_is_soft() {
    let (logits, noise, tau) = fixed();
    let seed = Tensor::uniform(&[N, C], -1.0, 1.0, &mut rng(4));
    let run = |hard: bool| {
        let mut t = Tape::new();
        let (l, tv) = (
            t.input_with_grad(logits.clone()),
            t.input_with_grad(tau.clone()),
        );
        let y = if hard {
            t.gumbel_softmax_st(l, &noise, tv)
        } else {
            t.gumbel_softmax(l, &noise, tv)
        };
        let value = t.value(y).clone();
        let g = t.backward_with(y, seed.clone());
        (
            value,
            g.leaf(l).unwrap().clone(),
            g.leaf(tv).unwrap().clone(),
        )
    };
    let (hard, dl_h, dt_h) = run(true);
    let (soft, dl_s, dt_s) = run(false);
    for (hr, sr) in hard.data().chunks(C).zip(soft.data().chunks(C)) {
        let am = (0..C).fold(0, |b, j| if sr[j] > sr[b] { j } else { b });
        let want: Vec<f32> = (0..C).map(|j| (j == am) as u8 as f32).collect();
        assert_eq!(
            hr,
            &want[..],
            "hard sample is not the one-hot of the soft argmax"
        );
    }
    assert_eq!(dl_h, dl_s, "logits gradient differs from the soft path's");
    assert_eq!(dt_h, dt_s, "tau gradient differs from the soft path's");
    assert!(
        dt_h.data().iter().any(|&v| v != 0.0),
        "tau gets no gradient"
    );
}

#[test]
fn gumbel_st_argmax_uses_the_noise_and_ignores_tau() {
    // argmax((l + G)/tau) = argmax(l + G) for tau > 0.
    let (logits, noise, tau) = fixed();
    let mut t = Tape::no_grad();
    let (l, tv) = (t.input(logits.clone()), t.input(tau));
    let y = t.gumbel_softmax_st(l, &noise, tv);
    let sum: Vec<f32> = logits
        .data()
        .iter()
        .zip(noise.data())
        .map(|(a, b)| a + b)
        .collect();
    let s = t.input(Tensor::from_vec(&[N, C], sum));
    let want = t.argmax_one_hot(s);
    assert_eq!(t.value(y), t.value(want));
}

#[test]
fn eval_greedy_path_is_plain_argmax() {
    let x = Tensor::from_vec(
        &[3, 4],
        vec![
            0.1, 0.7, 0.2, -1.0, //
            3.0, 3.0, 1.0, 0.0, // tie: first maximum
            -5.0, -4.0, -6.0, -4.5,
        ],
    );
    let mut t = Tape::new();
    let xv = t.input_with_grad(x);
    let y = t.argmax_one_hot(xv);
    assert!(!t.requires_grad(y), "the greedy path carries no gradient");
    let want = [0., 1., 0., 0., 1., 0., 0., 0., 0., 1., 0., 0.];
    assert_eq!(t.value(y).data(), &want);
    // Zero noise, any temperature: the straight-through sample is the greedy one.
    let tau = t.input(Tensor::full(&[3, 1], 0.3));
    let st = t.gumbel_softmax_st(xv, &Tensor::zeros(&[3, 4]), tau);
    assert_eq!(t.value(st).data(), &want);
}

#[test]
fn dropout_fixed_seed() {
    let x = Tensor::uniform(&[4, 6], -1.0, 1.0, &mut rng(5));
    let f = |t: &mut Tape, _: &Params, v: &[Var]| t.dropout(v[0], 0.3, true, &mut rng(6));
    check(&Params::new(), &[x], f, &CheckOptions::default()).assert_ok("dropout");
}

#[test]
fn dropout_is_inverted_and_identity_in_eval() {
    let n = 20_000;
    let x = Tensor::ones(&[n]);
    let mut t = Tape::new();
    let xv = t.input_with_grad(x);
    assert_eq!(
        t.dropout(xv, 0.25, false, &mut rng(7)),
        xv,
        "eval mode must be identity"
    );
    assert_eq!(
        t.dropout(xv, 0.0, true, &mut rng(7)),
        xv,
        "p = 0 must be identity"
    );
    let y = t.dropout(xv, 0.25, true, &mut rng(7));
    let v = t.value(y).data();
    assert!(v.iter().all(|&a| a == 0.0 || (a - 1.0 / 0.75).abs() < 1e-6));
    let kept = v.iter().filter(|&&a| a != 0.0).count() as f64 / n as f64;
    assert!((kept - 0.75).abs() < 0.02, "kept fraction {kept}");
    let mean = v.iter().map(|&a| a as f64).sum::<f64>() / n as f64;
    assert!(
        (mean - 1.0).abs() < 0.03,
        "inverted dropout keeps the mean: {mean}"
    );
    let again = t.dropout(xv, 0.25, true, &mut rng(7));
    assert_eq!(t.value(again), t.value(y), "same seed, same mask");
    let all = t.dropout(xv, 1.0, true, &mut rng(7));
    assert!(t.value(all).data().iter().all(|&a| a == 0.0));
}

#[test]
fn gumbel_noise_range_and_mean() {
    let g = gumbel_noise(&[50_000], &mut rng(8));
    let (lo, hi) = (-(-(1e-6f32).ln()).ln(), -(-(0.999f32).ln()).ln());
    assert!(g.data().iter().all(|&v| v >= lo - 1e-4 && v <= hi + 1e-4));
    // Gumbel(0, 1) has mean γ ≈ 0.5772 (the truncation of u shifts it by < 0.01).
    let mean = g.data().iter().map(|&v| v as f64).sum::<f64>() / 50_000.0;
    assert!((mean - 0.5772).abs() < 0.03, "mean {mean}");
    assert_eq!(
        g,
        gumbel_noise(&[50_000], &mut rng(8)),
        "noise is a function of the seed"
    );
}
