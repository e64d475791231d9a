//! Gradient checks of the matmul family, and of the checker itself.

use autodiff::gradcheck::{check, check_directional, CheckOptions};
use autodiff::{Params, Tape, Tensor, Var};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn rnd(shape: &[usize], seed: u64) -> Tensor {
    Tensor::uniform(shape, -1.0, 1.0, &mut ChaCha8Rng::seed_from_u64(seed))
}

#[test]
fn checker_rejects_a_wrong_backward() {
    let x = rnd(&[3, 4], 1);
    let f = |t: &mut Tape, _: &Params, v: &[Var]| t.broken_square_for_test(v[0]);
    let rep = check(
        &Params::new(),
        std::slice::from_ref(&x),
        f,
        &CheckOptions::default(),
    );
    assert!(
        !rep.passed(),
        "the checker passed a backward that is off by a factor 2: {rep:?}"
    );
    let f = |t: &mut Tape, _: &Params, v: &[Var]| t.square_for_test(v[0]);
    check(&Params::new(), &[x], f, &CheckOptions::default()).assert_ok("square");
}

/// `0.01 · x²` with the backward `0.01 · k · x`: gradients of at most 0.02,
/// where an absolute floor of 1 would pass anything within 1e-2.
fn small_square(k: f32) -> impl Fn(&mut Tape, &Params, &[Var]) -> Var {
    move |t: &mut Tape, _: &Params, v: &[Var]| {
        let y = t.square_with_backward_factor_for_test(v[0], k);
        t.scale(y, 0.01)
    }
}

#[test]
fn checker_rejects_a_backward_5_percent_wrong_on_a_small_gradient() {
    let x = rnd(&[3, 4], 1);
    let opts = CheckOptions::default();
    check(
        &Params::new(),
        std::slice::from_ref(&x),
        small_square(2.0),
        &opts,
    )
    .assert_ok("0.01 x^2");
    let rep = check(
        &Params::new(),
        std::slice::from_ref(&x),
        small_square(1.9),
        &opts,
    );
    assert!(
        !rep.passed() && rep.max_rel_err > 0.04,
        "the checker passed a backward 5 % wrong on gradients <= 0.02: {rep:?}"
    );
    let rep = check_directional(&Params::new(), &[x], small_square(1.9), &opts);
    assert!(!rep.passed(), "directional: passed 5 % wrong: {rep:?}");
}

#[test]
fn checker_rejects_non_finite_gradients() {
    let x = rnd(&[3, 4], 1);
    for k in [f32::NAN, f32::INFINITY] {
        let opts = CheckOptions::default();
        let rep = check(
            &Params::new(),
            std::slice::from_ref(&x),
            small_square(k),
            &opts,
        );
        assert!(
            !rep.passed() && rep.max_rel_err == f64::INFINITY,
            "the checker passed a gradient of {k}: {rep:?}"
        );
        // Also when the non-finite element is outside the checked subset.
        let few = CheckOptions {
            max_elems: 1,
            ..CheckOptions::default()
        };
        let f = |t: &mut Tape, _: &Params, v: &[Var]| {
            let y = t.square_with_backward_factor_for_test(v[0], k);
            let z = t.square_for_test(v[1]);
            t.concat(&[y, z], 0)
        };
        let rep = check(&Params::new(), &[x.clone(), x.clone()], f, &few);
        assert!(!rep.passed(), "{k} outside the subset passed: {rep:?}");
        let rep = check_directional(
            &Params::new(),
            std::slice::from_ref(&x),
            small_square(k),
            &opts,
        );
        assert!(
            !rep.passed() && rep.max_rel_err == f64::INFINITY,
            "directional: passed a gradient of {k}: {rep:?}"
        );
    }
}

#[test]
fn checker_rejects_a_parameter_without_gradient_and_an_empty_check() {
    let mut p = Params::new();
    let w = p.add("lin.w", rnd(&[4, 3], 6));
    let b = p.add("lin.b", rnd(&[4], 7));
    let x = rnd(&[5, 3], 8);
    // The bias is read as a constant: right value, no gradient.
    let f = move |t: &mut Tape, p: &Params, v: &[Var]| {
        let (wv, bv) = (t.param(p, w), t.param_const(p, b));
        t.linear(v[0], wv, Some(bv))
    };
    let opts = CheckOptions::default();
    for rep in [
        check(&p, std::slice::from_ref(&x), f, &opts),
        check_directional(&p, std::slice::from_ref(&x), f, &opts),
    ] {
        assert!(
            !rep.passed() && rep.missing == ["lin.b"],
            "a bias without gradient passed: {rep:?}"
        );
    }
    let nothing = |t: &mut Tape, _: &Params, _: &[Var]| t.input(Tensor::zeros(&[2]));
    let rep = check(&Params::new(), &[], nothing, &opts);
    assert!(
        !rep.passed() && rep.comparisons == 0,
        "an empty check passed: {rep:?}"
    );
    let rep = check_directional(&Params::new(), &[], nothing, &opts);
    assert!(!rep.passed(), "an empty directional check passed: {rep:?}");
}

/// One direction per tensor: a bias 5 % wrong next to a 64×64 weight is
/// caught, which a single direction over all 4160 parameters dilutes away.
#[test]
fn directional_checker_catches_a_small_wrong_tensor_beside_a_big_one() {
    let mut p = Params::new();
    let w = p.add("w", rnd(&[64, 64], 9));
    let b = p.add("b", rnd(&[64], 10));
    let x = rnd(&[2, 64], 11);
    let f = move |k: f32| {
        move |t: &mut Tape, p: &Params, v: &[Var]| {
            let (wv, bv) = (t.param(p, w), t.param(p, b));
            let h = t.linear(v[0], wv, None);
            let b2 = t.square_with_backward_factor_for_test(bv, k);
            let b2 = t.scale(b2, 0.1);
            let b2 = t.reshape(b2, &[1, 64]);
            t.broadcast_add(h, b2)
        }
    };
    let opts = CheckOptions::default();
    check_directional(&p, std::slice::from_ref(&x), f(2.0), &opts).assert_ok("linear + 0.1 b^2");
    let rep = check_directional(&p, &[x], f(1.9), &opts);
    let worst_b = rep
        .per_tensor
        .iter()
        .find(|(n, _)| n == "param b")
        .expect("b checked")
        .1;
    assert!(
        !rep.passed() && worst_b > 0.04,
        "a bias gradient 5 % wrong passed the per-tensor check: {rep:?}"
    );
}

/// Matmul is linear in each operand, so the difference quotient has no
/// truncation error at any step: a step of 0.1 shrinks the f32 rounding
/// noise (measured worst 2.3e-4, against 2e-3 at the default 1e-2).
fn linear_opts() -> CheckOptions {
    CheckOptions {
        eps: 0.1,
        ..CheckOptions::default()
    }
}

#[test]
fn matmul_every_transpose_combination() {
    let (m, k, n) = (3, 4, 5);
    for ta in [false, true] {
        for tb in [false, true] {
            let a = rnd(&if ta { [k, m] } else { [m, k] }, 2);
            let b = rnd(&if tb { [n, k] } else { [k, n] }, 3);
            let f = move |t: &mut Tape, _: &Params, v: &[Var]| t.matmul_t(v[0], ta, v[1], tb);
            check(&Params::new(), &[a, b], f, &linear_opts())
                .assert_ok(&format!("matmul ta={ta} tb={tb}"));
        }
    }
}

#[test]
fn matmul_batched() {
    for (ta, tb) in [(false, false), (true, true), (false, true), (true, false)] {
        let a = rnd(if ta { &[2, 4, 3] } else { &[2, 3, 4] }, 4);
        let b = rnd(if tb { &[2, 5, 4] } else { &[2, 4, 5] }, 5);
        let f = move |t: &mut Tape, _: &Params, v: &[Var]| t.matmul_t(v[0], ta, v[1], tb);
        check(&Params::new(), &[a, b], f, &linear_opts()).assert_ok("batched matmul");
    }
}

#[test]
fn linear_with_and_without_bias() {
    let mut p = Params::new();
    let w = p.add("lin.w", rnd(&[4, 3], 6));
    let b = p.add("lin.b", rnd(&[4], 7));
    let x = rnd(&[5, 3], 8);
    let f = move |t: &mut Tape, p: &Params, v: &[Var]| {
        let (wv, bv) = (t.param(p, w), t.param(p, b));
        t.linear(v[0], wv, Some(bv))
    };
    check(&p, std::slice::from_ref(&x), f, &CheckOptions::default()).assert_ok("linear+bias");
    // Without the bias: a set without it (an unused trainable one would fail).
    let mut p = Params::new();
    let w = p.add("lin.w", rnd(&[4, 3], 6));
    let f = move |t: &mut Tape, p: &Params, v: &[Var]| {
        let wv = t.param(p, w);
        t.linear(v[0], wv, None)
    };
    check(&p, &[x], f, &CheckOptions::default()).assert_ok("linear");
}

/// The weight gradient of `linear` (`Gᵀ · x`) at sizes that take each GEMM
/// route: faer with a transposed view, faer after materialising `Gᵀ`, and
/// (where the CPU has AVX-512) our kernel reading `G` transposed in place;
/// against an f64 product.
#[test]
fn linear_weight_gradient_on_every_gemm_route() {
    for (rows, fin, fout) in [(16, 24, 40), (256, 128, 768), (256, 128, 1024)] {
        let (x, gy) = (rnd(&[rows, fin], 7), rnd(&[rows, fout], 8));
        let mut p = Params::new();
        let w = p.add("w", rnd(&[fout, fin], 9));
        let mut t = Tape::new();
        let xv = t.input(x.clone());
        let wv = t.param(&p, w);
        let y = t.linear(xv, wv, None);
        let g = t.backward_with(y, gy.clone());
        let got = g.param(w).expect("dW");
        for o in 0..fout {
            for i in 0..fin {
                let want: f64 = (0..rows)
                    .map(|r| gy.data()[r * fout + o] as f64 * x.data()[r * fin + i] as f64)
                    .sum();
                let v = got.data()[o * fin + i] as f64;
                assert!(
                    (v - want).abs() <= 1e-4 * want.abs().max(1.0),
                    "[{rows}, {fin}] -> {fout}: dW[{o}, {i}] = {v}, want {want}"
                );
            }
        }
    }
}
