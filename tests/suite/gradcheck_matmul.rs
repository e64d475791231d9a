//! Gradient checks of the matmul family, and of the checker itself.

use autodiff::gradcheck::{check, CheckOptions};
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

#[test]
fn matmul_every_transpose_combination() {
    let (m, k, n) = (3, 4, 5);
    for ta in [false, true] {
        for tb in [false, true] {
            let a = rnd(&if ta { [k, m] } else { [m, k] }, 2);
            let b = rnd(&if tb { [n, k] } else { [k, n] }, 3);
            let f = move |t: &mut Tape, _: &Params, v: &[Var]| t.matmul_t(v[0], ta, v[1], tb);
            check(&Params::new(), &[a, b], f, &CheckOptions::default())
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
        check(&Params::new(), &[a, b], f, &CheckOptions::default()).assert_ok("batched matmul");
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
