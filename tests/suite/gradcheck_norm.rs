//! Gradient checks of the norm family: batch norm 1-d and 2-d in train mode
//! (input, γ, β) and eval mode (also the statistics), the fused
//! batch_norm_relu against BN followed by ReLU, FiLM, and the running-stat
//! update numbers against PyTorch's formulas (spec §4.5).

use autodiff::gradcheck::{check, CheckOptions};
use autodiff::{BnMode, ParamId, Params, Tape, Tensor, Var};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn rnd(shape: &[usize], seed: u64, lo: f32, hi: f32) -> Tensor {
    Tensor::uniform(shape, lo, hi, &mut ChaCha8Rng::seed_from_u64(seed))
}

/// γ ~ U(0.5, 1.5), β ~ U(−0.5, 0.5) and zero/one running buffers for `c` channels.
fn bn_params(c: usize) -> (Params, [ParamId; 4]) {
    let mut p = Params::new();
    let g = p.add("bn.gamma", rnd(&[c], 1, 0.5, 1.5));
    let b = p.add("bn.beta", rnd(&[c], 2, -0.5, 0.5));
    let rm = p.add_buffer("bn.running_mean", Tensor::zeros(&[c]));
    let rv = p.add_buffer("bn.running_var", Tensor::ones(&[c]));
    (p, [g, b, rm, rv])
}

fn check_train(name: &str, x: Tensor, relu: bool) {
    let (p, [g, b, rm, rv]) = bn_params(x.dim(1));
    let f = move |t: &mut Tape, p: &Params, v: &[Var]| {
        let (gv, bv) = (t.param(p, g), t.param(p, b));
        let mode = BnMode::Train {
            running_mean: rm,
            running_var: rv,
        };
        if relu {
            t.batch_norm_relu(v[0], gv, bv, mode, 1e-5)
        } else {
            t.batch_norm(v[0], gv, bv, mode, 1e-5)
        }
    };
    // With the ReLU, a kink lies within some steps (batch statistics move
    // every ReLU input): step 1e-3, measured 2.1e-2 in 1d, 2.9e-1 in 2d on an
    // input with a small gradient, hence 0.5 (it still catches a missing or
    // non-finite gradient). The parts hold tight bounds: plain BN 8e-4 at
    // the default step (below), the fused op = the composed one to 1e-5.
    let opts = CheckOptions {
        eps: if relu { 1e-3 } else { 1e-2 },
        tol: if relu { 0.5 } else { 1e-3 },
        ..CheckOptions::default()
    };
    let rep = check(&p, &[x], f, &opts);
    assert_eq!(rep.per_tensor.len(), 3, "input, gamma and beta checked");
    rep.assert_ok(name);
}

#[test]
fn batch_norm_1d_train() {
    check_train("batch_norm 1d train", rnd(&[6, 3], 3, -1.0, 1.0), false);
}

#[test]
fn batch_norm_2d_train() {
    check_train(
        "batch_norm 2d train",
        rnd(&[3, 2, 3, 4], 4, -1.0, 1.0),
        false,
    );
}

#[test]
fn batch_norm_eval_1d_and_2d() {
    for (name, shape) in [
        ("batch_norm 1d eval", vec![4, 3]),
        ("batch_norm 2d eval", vec![2, 3, 2, 3]),
    ] {
        let c = shape[1];
        let (p, [g, b, _, _]) = bn_params(c);
        let f = move |t: &mut Tape, p: &Params, v: &[Var]| {
            let (gv, bv) = (t.param(p, g), t.param(p, b));
            let mode = BnMode::Eval {
                mean: v[1],
                var: v[2],
            };
            t.batch_norm(v[0], gv, bv, mode, 1e-5)
        };
        let inputs = [
            rnd(&shape, 5, -1.0, 1.0),
            rnd(&[c], 6, -0.5, 0.5),
            rnd(&[c], 7, 0.5, 1.5),
        ];
        let rep = check(&p, &inputs, f, &CheckOptions::default());
        assert_eq!(rep.per_tensor.len(), 5, "input, mean, var, gamma, beta");
        rep.assert_ok(name);
    }
}

#[test]
fn batch_norm_relu_gradcheck() {
    check_train("batch_norm_relu 1d train", rnd(&[6, 3], 8, -1.0, 1.0), true);
    check_train(
        "batch_norm_relu 2d train",
        rnd(&[3, 2, 3, 4], 9, -1.0, 1.0),
        true,
    );
}

/// Fused ReLU(BN(x)) against `batch_norm` followed by `relu`, forward and
/// backward, in train and eval mode.
#[test]
fn batch_norm_relu_matches_composed() {
    let x = rnd(&[4, 3, 3, 3], 10, -1.0, 1.0);
    let (p, [g, b, rm, rv]) = bn_params(3);
    let (mean, var) = (rnd(&[3], 11, -0.3, 0.3), rnd(&[3], 12, 0.5, 1.5));
    for train in [true, false] {
        let run = |fused: bool| {
            let mut t = Tape::new();
            let xv = t.input_with_grad(x.clone());
            let (gv, bv) = (t.param(&p, g), t.param(&p, b));
            let mode = if train {
                BnMode::Train {
                    running_mean: rm,
                    running_var: rv,
                }
            } else {
                BnMode::Eval {
                    mean: t.input(mean.clone()),
                    var: t.input(var.clone()),
                }
            };
            let seed = rnd(&[4, 3, 3, 3], 13, -1.0, 1.0);
            let y = if fused {
                t.batch_norm_relu(xv, gv, bv, mode, 1e-5)
            } else {
                let z = t.batch_norm(xv, gv, bv, mode, 1e-5);
                t.relu(z)
            };
            let grads = t.backward_with(y, seed);
            let y = t.value(y).clone();
            let dx = grads.leaf(xv).expect("dx").clone();
            (y, dx, grads.param(g).cloned(), grads.param(b).cloned())
        };
        let (fused, composed) = (run(true), run(false));
        let close = |a: &Tensor, b: &Tensor, what: &str| {
            for (u, v) in a.data().iter().zip(b.data()) {
                let rel = (u - v).abs() / 1f32.max(u.abs()).max(v.abs());
                assert!(
                    rel < 1e-5,
                    "batch_norm_relu {what} (train={train}): {u} vs {v}"
                );
            }
        };
        close(&fused.0, &composed.0, "forward");
        close(&fused.1, &composed.1, "dx");
        close(
            &fused.2.expect("dgamma"),
            &composed.2.expect("dgamma"),
            "dgamma",
        );
        close(
            &fused.3.expect("dbeta"),
            &composed.3.expect("dbeta"),
            "dbeta",
        );
    }
}

#[test]
fn film_all_inputs() {
    let inputs = [
        rnd(&[2, 3, 2, 3], 14, -1.0, 1.0),
        rnd(&[2, 3], 15, -1.5, 1.5),
        rnd(&[2, 3], 16, -1.0, 1.0),
    ];
    let f = |t: &mut Tape, _: &Params, v: &[Var]| t.film(v[0], v[1], v[2]);
    let rep = check(&Params::new(), &inputs, f, &CheckOptions::default());
    assert_eq!(rep.per_tensor.len(), 3);
    rep.assert_ok("film");
}

/// Hand-computed numbers for PyTorch's rule (spec §4.5): normalise with the
/// biased variance, update the running variance with the unbiased one,
/// running ← 0.9·running + 0.1·batch.
#[test]
fn train_mode_records_pytorch_running_stat_update() {
    // 1-d, one channel: values 1, 2, 3, 6 → mean 3, biased var 3.5, unbiased 14/3.
    // Second channel: 0, 0, 4, 4 → mean 2, biased var 4, unbiased 16/3.
    let x = Tensor::from_vec(&[4, 2], vec![1., 0., 2., 0., 3., 4., 6., 4.]);
    let mut p = Params::new();
    let g = p.add("bn.gamma", Tensor::ones(&[2]));
    let b = p.add("bn.beta", Tensor::zeros(&[2]));
    let rm = p.add_buffer("bn.running_mean", Tensor::zeros(&[2]));
    let rv = p.add_buffer("bn.running_var", Tensor::ones(&[2]));
    let mut t = Tape::no_grad();
    let xv = t.input(x);
    let (gv, bv) = (t.param(&p, g), t.param(&p, b));
    let mode = BnMode::Train {
        running_mean: rm,
        running_var: rv,
    };
    let y = t.batch_norm(xv, gv, bv, mode, 1e-5);
    let want_y = [
        (1. - 3.) / 3.5f32.sqrt(),
        -2. / 4f32.sqrt(),
        (2. - 3.) / 3.5f32.sqrt(),
        -2. / 4f32.sqrt(),
        0.,
        2. / 4f32.sqrt(),
        3. / 3.5f32.sqrt(),
        2. / 4f32.sqrt(),
    ];
    for (a, e) in t.value(y).data().iter().zip(want_y) {
        assert!((a - e).abs() < 1e-5, "normalised {a} vs {e}");
    }
    assert_eq!(
        t.bn_updates.len(),
        1,
        "a no-grad tape still records the update"
    );
    let u = &t.bn_updates[0];
    assert_eq!((u.running_mean, u.running_var), (rm, rv));
    assert_eq!(u.batch_mean, vec![3.0, 2.0]);
    assert!((u.batch_var_unbiased[0] - 14.0 / 3.0).abs() < 1e-6);
    assert!((u.batch_var_unbiased[1] - 16.0 / 3.0).abs() < 1e-6);
    // Folding with momentum 0.1 from (0, 1) gives PyTorch's numbers.
    let fold = |run: f32, batch: f32| 0.9 * run + 0.1 * batch;
    assert!((fold(0.0, u.batch_mean[0]) - 0.3).abs() < 1e-7);
    assert!((fold(1.0, u.batch_var_unbiased[0]) - 1.366_666_7).abs() < 1e-6);

    // 2-d: statistics per channel over N·H·W. x [2, 1, 1, 2] = 0, 2 | 4, 6
    // → mean 3, biased var 5, unbiased 20/3.
    let mut t = Tape::new();
    let xv = t.input(Tensor::from_vec(&[2, 1, 1, 2], vec![0., 2., 4., 6.]));
    let p1 = {
        let mut p = Params::new();
        p.add("g", Tensor::ones(&[1]));
        p.add("b", Tensor::zeros(&[1]));
        p
    };
    let (gv, bv) = (t.param(&p1, ParamId(0)), t.param(&p1, ParamId(1)));
    let y = t.batch_norm(xv, gv, bv, mode, 0.0);
    let s = 5f32.sqrt();
    let want = [-3. / s, -1. / s, 1. / s, 3. / s];
    for (a, e) in t.value(y).data().iter().zip(want) {
        assert!((a - e).abs() < 1e-6);
    }
    assert_eq!(t.bn_updates[0].batch_mean, vec![3.0]);
    assert!((t.bn_updates[0].batch_var_unbiased[0] - 20.0 / 3.0).abs() < 1e-6);
}

#[test]
fn eval_mode_uses_the_given_statistics() {
    let (p, [g, b, _, _]) = bn_params(2);
    let mut t = Tape::no_grad();
    let x = rnd(&[3, 2], 17, -1.0, 1.0);
    let xv = t.input(x.clone());
    let (mean, var) = (
        t.input(Tensor::from_vec(&[2], vec![0.5, -0.25])),
        t.input(Tensor::from_vec(&[2], vec![2.0, 0.5])),
    );
    let (gv, bv) = (t.param(&p, g), t.param(&p, b));
    let y = t.batch_norm(xv, gv, bv, BnMode::Eval { mean, var }, 1e-5);
    assert!(t.bn_updates.is_empty(), "eval mode records no update");
    let (gd, bd) = (p.get(g).data(), p.get(b).data());
    for i in 0..3 {
        for c in 0..2 {
            let (m, v) = ([0.5, -0.25][c], [2.0f32, 0.5][c]);
            let want = (x.data()[i * 2 + c] - m) / (v + 1e-5).sqrt() * gd[c] + bd[c];
            assert!((t.value(y).data()[i * 2 + c] - want).abs() < 1e-6);
        }
    }
}

#[test]
#[should_panic(expected = "batch_norm: gamma [3] for input [2, 2, 3, 3] (need [2])")]
fn batch_norm_shape_mismatch_names_both_shapes() {
    let (p, [g, b, rm, rv]) = bn_params(3);
    let mut t = Tape::new();
    let x = t.input(Tensor::zeros(&[2, 2, 3, 3]));
    let (gv, bv) = (t.param(&p, g), t.param(&p, b));
    let mode = BnMode::Train {
        running_mean: rm,
        running_var: rv,
    };
    t.batch_norm(x, gv, bv, mode, 1e-5);
}
