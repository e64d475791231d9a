//! Gradient checks of the elementwise family (every op, every input), and
//! tape-level behaviour of the family (broadcast shapes, reuse of a Var).

use crate::common::{gradcheck, gradcheck_tol};
use autodiff::{Tape, Tensor};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn rnd(shape: &[usize], seed: u64) -> Tensor {
    Tensor::uniform(shape, -1.0, 1.0, &mut ChaCha8Rng::seed_from_u64(seed))
}

/// Values with |x| in [0.2, 1.2]: away from relu's kink and from 0 for division.
fn away_from_zero(shape: &[usize], seed: u64) -> Tensor {
    let mut t = rnd(shape, seed);
    for v in t.data_mut() {
        *v = v.signum() * (0.2 + v.abs());
    }
    t
}

fn positive(shape: &[usize], seed: u64) -> Tensor {
    Tensor::uniform(shape, 0.5, 2.0, &mut ChaCha8Rng::seed_from_u64(seed))
}

#[test]
fn same_shape_binary_ops() {
    let a = rnd(&[3, 5], 1);
    let b = away_from_zero(&[3, 5], 2);
    gradcheck("add", [a.clone(), b.clone()], |t, _, v| t.add(v[0], v[1]));
    gradcheck("sub", [a.clone(), b.clone()], |t, _, v| t.sub(v[0], v[1]));
    gradcheck("mul", [a.clone(), b.clone()], |t, _, v| t.mul(v[0], v[1]));
    gradcheck("div", [a.clone(), b.clone()], |t, _, v| t.div(v[0], v[1]));
    // One Var on both sides: both contributions land in one slot.
    gradcheck("mul same-var", [a.clone()], |t, _, v| t.mul(v[0], v[0]));
    // (x + x) / x + x: the quotient's exact gradient is 0 (its analytic one
    // is f32 rounding, ~1e-7), so + x keeps a gradient of 1 to compare to;
    // a lost path of the quotient would add ±2/x.
    gradcheck("div same-var-chain", [b.clone()], |t, _, v| {
        let s = t.add(v[0], v[0]);
        let q = t.div(s, v[0]);
        t.add(q, v[0])
    });
    // A constant operand gets no gradient but must not break the other side.
    let c = b.clone();
    gradcheck("mul const-rhs", [a], move |t, _, v| {
        let k = t.input(c.clone());
        t.mul(v[0], k)
    });
}

#[test]
fn broadcast_binary_ops_over_every_broadcast_pattern() {
    let cases: [(&[usize], &[usize]); 7] = [
        (&[2, 3, 4], &[1, 3, 1]),
        (&[2, 3, 4], &[2, 1, 4]),
        (&[2, 3, 4], &[1, 1, 1]),
        (&[2, 3, 4], &[2, 3, 4]),
        (&[4, 5], &[1, 5]),
        (&[4, 5], &[4, 1]),
        (&[2, 3, 2, 2], &[1, 3, 1, 1]),
    ];
    for (i, (sa, sb)) in cases.into_iter().enumerate() {
        let a = rnd(sa, 10 + i as u64);
        let b = away_from_zero(sb, 20 + i as u64);
        let ins = [a, b];
        let case = format!("{sa:?}+{sb:?}");
        gradcheck(&format!("broadcast_add {case}"), ins.clone(), |t, _, v| {
            t.broadcast_add(v[0], v[1])
        });
        gradcheck(&format!("broadcast_sub {case}"), ins.clone(), |t, _, v| {
            t.broadcast_sub(v[0], v[1])
        });
        gradcheck(&format!("broadcast_mul {case}"), ins.clone(), |t, _, v| {
            t.broadcast_mul(v[0], v[1])
        });
        gradcheck(&format!("broadcast_div {case}"), ins.clone(), |t, _, v| {
            t.broadcast_div(v[0], v[1])
        });
    }
}

#[test]
fn broadcast_matches_explicit_broadcast_to() {
    let a = rnd(&[3, 4], 30);
    let b = away_from_zero(&[3, 1], 31);
    let mut t = Tape::new();
    let (va, vb) = (t.input(a), t.input(b));
    let fused = t.broadcast_div(va, vb);
    let full = t.broadcast_to(vb, &[3, 4]);
    let composed = t.div(va, full);
    assert_eq!(t.value(fused), t.value(composed));
}

#[test]
fn unary_ops() {
    let x = rnd(&[3, 7], 40);
    let k = away_from_zero(&[3, 7], 41);
    let p = positive(&[3, 7], 42);
    gradcheck("neg", [x.clone()], |t, _, v| t.neg(v[0]));
    gradcheck("scale", [x.clone()], |t, _, v| t.scale(v[0], -2.5));
    gradcheck("add_scalar", [x.clone()], |t, _, v| t.add_scalar(v[0], 0.7));
    gradcheck("relu", [k], |t, _, v| t.relu(v[0]));
    gradcheck("sigmoid", [x.clone()], |t, _, v| t.sigmoid(v[0]));
    gradcheck("tanh", [x.clone()], |t, _, v| t.tanh(v[0]));
    gradcheck("exp", [x.clone()], |t, _, v| t.exp(v[0]));
    gradcheck("log", [p.clone()], |t, _, v| t.log(v[0]));
    gradcheck("softplus", [x.clone()], |t, _, v| t.softplus(v[0]));
    gradcheck("square", [x.clone()], |t, _, v| t.square(v[0]));
    gradcheck("sqrt", [p], |t, _, v| t.sqrt(v[0]));
    // Large-magnitude inputs for the saturating functions (stability).
    let big = Tensor::from_vec(&[6], vec![-30.0, -12.0, -3.0, 3.0, 12.0, 30.0]);
    gradcheck("softplus saturated", [big.clone()], |t, _, v| {
        t.softplus(v[0])
    });
    // sigmoid(12) = 1 − 6e-6 is stored to 6e-8 in f32, so the numeric slope
    // there is good to ~1 %, i.e. 4e-3 of the tensor's largest gradient
    // (measured 3.7e-3).
    gradcheck_tol("sigmoid saturated", [big], |t, _, v| t.sigmoid(v[0]), 1e-2);
}

#[test]
fn softplus_is_stable_and_matches_log1p_exp() {
    let x = Tensor::from_vec(&[5], vec![-100.0, -1.0, 0.0, 1.0, 100.0]);
    let mut t = Tape::no_grad();
    let v = t.input(x.clone());
    let y = t.softplus(v);
    for (&xi, &yi) in x.data().iter().zip(t.value(y).data()) {
        let want = (xi as f64).exp().ln_1p();
        let want = if xi > 50.0 { xi as f64 } else { want };
        assert!(yi.is_finite());
        assert!(
            (yi as f64 - want).abs() <= 1e-6 * want.max(1e-30),
            "softplus({xi}) = {yi}"
        );
    }
}

#[test]
#[should_panic(expected = "add: shapes [2, 3] and [3, 2] differ")]
fn same_shape_ops_reject_mismatch() {
    let mut t = Tape::new();
    let a = t.input(Tensor::zeros(&[2, 3]));
    let b = t.input(Tensor::zeros(&[3, 2]));
    let _ = t.add(a, b);
}

#[test]
#[should_panic(expected = "broadcast_mul: [2, 2] does not broadcast to [2, 3]")]
fn broadcast_ops_reject_bad_shapes() {
    let mut t = Tape::new();
    let a = t.input(Tensor::zeros(&[2, 3]));
    let b = t.input(Tensor::zeros(&[2, 2]));
    let _ = t.broadcast_mul(a, b);
}
