//! Gradient checks of the loss family: cross-entropy (with and without
//! weights), MSE, impatient hinge, −log p at an index, L2 normalise, cosine.

use autodiff::gradcheck::{check, CheckOptions};
use autodiff::{Params, Tape, Tensor, Var};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn rnd(shape: &[usize], lo: f32, hi: f32, seed: u64) -> Tensor {
    Tensor::uniform(shape, lo, hi, &mut ChaCha8Rng::seed_from_u64(seed))
}

/// Losses average over their rows, so their gradients are small next to
/// the loss value whose f32 rounding sets the noise of the numeric slope:
/// measured worst 1.2e-3 (cross_entropy weighted) at the default step, so
/// the family runs at 3e-3.
fn opts() -> CheckOptions {
    CheckOptions {
        tol: 3e-3,
        ..CheckOptions::default()
    }
}

#[test]
fn cross_entropy_without_and_with_weights() {
    let z = rnd(&[5, 4], -2.0, 2.0, 1);
    let t = [3, 0, 1, 1, 2];
    let f = |tp: &mut Tape, _: &Params, v: &[Var]| tp.cross_entropy(v[0], &t, None);
    check(&Params::new(), std::slice::from_ref(&z), f, &opts())
        .assert_ok("cross_entropy unweighted");
    let w = [0.5, 2.0, 1.0, 0.0, 1.5];
    let f = |tp: &mut Tape, _: &Params, v: &[Var]| tp.cross_entropy(v[0], &t, Some(&w));
    check(&Params::new(), &[z], f, &opts()).assert_ok("cross_entropy weighted");
}

#[test]
fn cross_entropy_value_is_mean_weighted_nll() {
    let z = rnd(&[3, 4], -2.0, 2.0, 2);
    let (t, w) = ([1, 3, 0], [1.0, 0.5, 2.0]);
    let mut tape = Tape::new();
    let zv = tape.input(z.clone());
    let loss = tape.cross_entropy(zv, &t, Some(&w));
    let got = tape.value(loss).item() as f64;
    let mut want = 0.0f64;
    for r in 0..3 {
        let row: Vec<f64> = z.data()[r * 4..(r + 1) * 4]
            .iter()
            .map(|&x| x as f64)
            .collect();
        let lse = row.iter().map(|x| x.exp()).sum::<f64>().ln();
        want += w[r] as f64 * (lse - row[t[r]]);
    }
    want /= 3.0;
    assert!((got - want).abs() < 1e-6, "{got} vs {want}");
}

#[test]
fn mse_both_inputs() {
    let a = rnd(&[3, 4], -1.0, 1.0, 3);
    let b = rnd(&[3, 4], -1.0, 1.0, 4);
    let f = |t: &mut Tape, _: &Params, v: &[Var]| t.mse(v[0], v[1]);
    check(&Params::new(), &[a, b], f, &opts()).assert_ok("mse");
}

/// Scores whose margins `1 − s_τ + s_j` all stay at least 0.05 from the kink,
/// with both active and inactive margins present.
fn hinge_scores(b: usize, l: usize, k: usize, target: &[usize]) -> Tensor {
    for seed in 0.. {
        let s = rnd(&[b, l, k], -1.5, 1.5, 100 + seed);
        let (mut on, mut off, mut near) = (0, 0, false);
        for (r, row) in s.data().chunks_exact(k).enumerate() {
            let t = target[r / l];
            for j in (0..k).filter(|&j| j != t) {
                let m = 1.0 - row[t] + row[j];
                near |= m.abs() < 0.05;
                if m > 0.0 {
                    on += 1;
                } else {
                    off += 1;
                }
            }
        }
        if !near && on > 0 && off > 0 {
            return s;
        }
    }
    unreachable!()
}

#[test]
fn hinge_impatient_scores() {
    let target = [1, 3];
    let s = hinge_scores(2, 3, 4, &target);
    let f = |t: &mut Tape, _: &Params, v: &[Var]| t.hinge_impatient(v[0], &target);
    check(&Params::new(), &[s], f, &opts()).assert_ok("hinge_impatient");
}

#[test]
fn neg_log_prob_at_probabilities() {
    let p = rnd(&[3, 5], 0.1, 1.0, 5);
    let f = |t: &mut Tape, _: &Params, v: &[Var]| t.neg_log_prob_at(v[0], 4, 1e-8);
    check(&Params::new(), &[p], f, &opts()).assert_ok("neg_log_prob_at");
}

#[test]
fn l2_normalize_rows() {
    let x = rnd(&[3, 4], -1.0, 1.0, 6);
    let f = |t: &mut Tape, _: &Params, v: &[Var]| t.l2_normalize(v[0]);
    check(&Params::new(), &[x], f, &opts()).assert_ok("l2_normalize");
}

#[test]
fn cosine_similarity_both_inputs() {
    let a = rnd(&[3, 4], -1.0, 1.0, 7);
    let b = rnd(&[3, 4], -1.0, 1.0, 8);
    let f = |t: &mut Tape, _: &Params, v: &[Var]| t.cosine_similarity(v[0], v[1]);
    check(&Params::new(), &[a, b], f, &opts()).assert_ok("cosine_similarity");
}

#[test]
#[should_panic(expected = "cross_entropy: target 4 of row 1 out of range for 4 classes")]
fn cross_entropy_rejects_a_bad_target() {
    let mut t = Tape::new();
    let z = t.input(Tensor::zeros(&[2, 4]));
    t.cross_entropy(z, &[0, 4], None);
}
