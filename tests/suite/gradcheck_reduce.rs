//! Gradient checks of the reduction family (sum / mean over all and per
//! axis, max, softmax, log_softmax), and determinism across thread counts.

use crate::common::{gradcheck, gradcheck_tol};
use autodiff::{Tape, Tensor};
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn rnd(shape: &[usize], seed: u64) -> Tensor {
    Tensor::uniform(shape, -1.0, 1.0, &mut ChaCha8Rng::seed_from_u64(seed))
}

/// Distinct values 0.1 apart in random order, so no max is within ε of a tie.
fn distinct(shape: &[usize], seed: u64) -> Tensor {
    let n: usize = shape.iter().product();
    let mut v: Vec<f32> = (0..n).map(|i| i as f32 * 0.1 - n as f32 * 0.05).collect();
    v.shuffle(&mut ChaCha8Rng::seed_from_u64(seed));
    Tensor::from_vec(shape, v)
}

/// Softmax rows of O(1) with gradients down to 1e-4: the outputs' rounding
/// limits the numeric slope to ~1e-3 of the largest gradient (measured
/// worst 1.3e-3).
const SOFTMAX_TOL: f64 = 3e-3;

#[test]
fn sum_and_mean_over_everything() {
    let x = rnd(&[3, 4, 2], 1);
    gradcheck("sum_all", [x.clone()], |t, _, v| t.sum_all(v[0]));
    gradcheck("mean_all", [x.clone()], |t, _, v| t.mean_all(v[0]));
    // A scalar output feeding further ops (shape []).
    gradcheck("mean_all chained", [x], |t, _, v| {
        let m = t.mean_all(v[0]);
        t.square(m)
    });
}

#[test]
fn sum_mean_max_over_each_axis() {
    let x = rnd(&[2, 3, 4], 2);
    let d = distinct(&[2, 3, 4], 3);
    for axis in 0..3 {
        for keepdim in [false, true] {
            let case = format!("axis={axis} keepdim={keepdim}");
            gradcheck(&format!("sum_dim {case}"), [x.clone()], |t, _, v| {
                t.sum_dim(v[0], axis, keepdim)
            });
            gradcheck(&format!("mean_dim {case}"), [x.clone()], |t, _, v| {
                t.mean_dim(v[0], axis, keepdim)
            });
            gradcheck(&format!("max_dim {case}"), [d.clone()], |t, _, v| {
                t.max_dim(v[0], axis, keepdim)
            });
        }
    }
}

#[test]
fn reduced_shapes_follow_keepdim() {
    let mut t = Tape::new();
    let x = t.input(rnd(&[2, 3, 4], 4));
    let a = t.sum_dim(x, 1, false);
    let b = t.mean_dim(x, 1, true);
    let c = t.max_dim(x, 2, false);
    let s = t.sum_all(x);
    assert_eq!(t.shape(a), &[2, 4]);
    assert_eq!(t.shape(b), &[2, 1, 4]);
    assert_eq!(t.shape(c), &[2, 3]);
    assert_eq!(t.shape(s), &[] as &[usize]);
}

#[test]
fn max_dim_sends_gradient_to_the_first_argmax() {
    let mut t = Tape::new();
    let x = t.input_with_grad(Tensor::from_vec(&[1, 4], vec![1.0, 3.0, 3.0, 2.0]));
    let m = t.max_dim(x, 1, false);
    let s = t.sum_all(m);
    let g = t.backward(s);
    assert_eq!(g.leaf(x).expect("grad").data(), &[0.0, 1.0, 0.0, 0.0]);
}

#[test]
fn softmax_family_over_each_axis() {
    let x = rnd(&[2, 3, 4], 5);
    for axis in 0..3 {
        gradcheck_tol(
            &format!("softmax axis={axis}"),
            [x.clone()],
            |t, _, v| t.softmax(v[0], axis),
            SOFTMAX_TOL,
        );
        gradcheck_tol(
            &format!("log_softmax axis={axis}"),
            [x.clone()],
            |t, _, v| t.log_softmax(v[0], axis),
            SOFTMAX_TOL,
        );
    }
    // A last axis long enough for the SIMD body plus a tail, with large logits.
    let mut y = rnd(&[2, 13], 6);
    y.data_mut()[3] += 40.0;
    gradcheck_tol(
        "softmax long-row",
        [y.clone()],
        |t, _, v| t.softmax(v[0], 1),
        SOFTMAX_TOL,
    );
    gradcheck_tol(
        "log_softmax long-row",
        [y],
        |t, _, v| t.log_softmax(v[0], 1),
        SOFTMAX_TOL,
    );
}

#[test]
fn log_softmax_matches_log_of_softmax() {
    let x = rnd(&[3, 9], 7);
    let mut t = Tape::new();
    let v = t.input_with_grad(x);
    let ls = t.log_softmax(v, 1);
    let s = t.softmax(v, 1);
    let ln = t.log(s);
    let d = t.value(ls).max_abs_diff(t.value(ln));
    assert!(d < 1e-6, "log_softmax vs log(softmax): {d}");
    let rows = t.sum_dim(s, 1, false);
    for &r in t.value(rows).data() {
        assert!((r - 1.0).abs() < 1e-6);
    }
}

#[test]
fn tape_reductions_are_bit_identical_with_one_and_two_threads() {
    let x = rnd(&[300, 700], 8);
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .expect("thread pool");
        pool.install(|| {
            let mut t = Tape::new();
            let v = t.input_with_grad(x.clone());
            let s = t.sum_dim(v, 0, false);
            let ls = t.log_softmax(v, 1);
            let p = t.mul(ls, v);
            let m = t.mean_all(p);
            let ss = t.sum_all(s);
            let total = t.add(m, ss);
            let g = t.backward(total);
            (t.value(total).item(), g.leaf(v).expect("grad").clone())
        })
    };
    let (a, b) = (run(1), run(2));
    assert_eq!(a.0.to_bits(), b.0.to_bits());
    let bits = |t: &Tensor| t.data().iter().map(|v| v.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(&a.1), bits(&b.1));
}
