//! Gradient checks of the conv family: conv2d at every kernel/stride/padding
//! combination the agents use, with and without bias, and the path that skips
//! the input gradient.

use autodiff::gradcheck::{check, CheckOptions};
use autodiff::{Params, Tape, Tensor, Var};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn rnd(shape: &[usize], seed: u64) -> Tensor {
    Tensor::uniform(shape, -1.0, 1.0, &mut ChaCha8Rng::seed_from_u64(seed))
}

/// Check conv2d over the input (as a checked input) and weight / bias (as parameters).
fn check_conv(name: &str, x: [usize; 4], w: [usize; 4], stride: usize, pad: usize, bias: bool) {
    check_conv_with(name, x, w, stride, pad, bias, &linear_opts());
}

fn check_conv_with(
    name: &str,
    x: [usize; 4],
    w: [usize; 4],
    stride: usize,
    pad: usize,
    bias: bool,
    opts: &CheckOptions,
) {
    let mut p = Params::new();
    let wid = p.add("conv.w", rnd(&w, 1));
    let bid = bias.then(|| p.add("conv.b", rnd(&[w[0]], 2)));
    let f = move |t: &mut Tape, p: &Params, v: &[Var]| {
        let wv = t.param(p, wid);
        let bv = bid.map(|b| t.param(p, b));
        t.conv2d(v[0], wv, bv, stride, pad)
    };
    let rep = check(&p, &[rnd(&x, 3)], f, opts);
    assert_eq!(
        rep.per_tensor.len(),
        2 + bias as usize,
        "every input checked"
    );
    rep.assert_ok(name);
}

/// Convolution is linear in its input and in its weight, so the difference
/// quotient has no truncation error at any step: a step of 0.1 shrinks the
/// f32 rounding noise of the outputs 10× against the default 1e-2 (measured
/// worst 2e-4 against up to 4.5e-3 at 1e-2), at the default tolerance 1e-3.
fn linear_opts() -> CheckOptions {
    CheckOptions {
        eps: 0.1,
        ..CheckOptions::default()
    }
}

#[test]
fn conv2d_3x3_stride2_pad1_no_bias() {
    check_conv("conv2d 3x3/2 pad1", [2, 3, 7, 8], [4, 3, 3, 3], 2, 1, false);
}

#[test]
fn conv2d_3x3_stride1_pad1() {
    check_conv("conv2d 3x3/1 pad1", [2, 3, 5, 5], [2, 3, 3, 3], 1, 1, false);
    check_conv(
        "conv2d 3x3/1 pad1 bias",
        [2, 3, 5, 5],
        [2, 3, 3, 3],
        1,
        1,
        true,
    );
}

/// 64 images (chunks of 8) with 16 input and output channels: the Winograd
/// F(2×2, 3×3) path of `tensor::winograd`, with and without bias.
#[test]
fn conv2d_3x3_stride1_pad1_winograd() {
    let (x, w) = ([64, 16, 5, 5], [16, 16, 3, 3]);
    // The tape's convolutions run on the process's kernel policy (`auto`
    // in the suite: Winograd on).
    let g = tensor::conv::Conv2dGeom::new(&x, &w, 1, 1);
    assert_eq!(
        g.winograd(),
        tensor::Kernels::current().winograd,
        "{g:?} should take the Winograd path"
    );
    // The convolution is linear in each argument, so a central difference
    // has no truncation error and a wide step only shrinks the rounding
    // noise. At the default 1e-3 that noise reached 1.1e-2 here (the
    // projected loss sums 25 600 outputs, and the Winograd forward rounds
    // differently from one perturbation to the next). The element-by-element
    // comparison with f64 gradients is in tensor's conv tests. At 0.05 the
    // tensor-scaled error was 1.2e-3, at 0.5 1.5e-4.
    let opts = CheckOptions {
        eps: 0.5,
        ..CheckOptions::default()
    };
    check_conv_with("conv2d 3x3/1 pad1 winograd", x, w, 1, 1, false, &opts);
    check_conv_with("conv2d 3x3/1 pad1 winograd bias", x, w, 1, 1, true, &opts);
}

#[test]
fn conv2d_1x1() {
    check_conv("conv2d 1x1", [2, 4, 3, 3], [3, 4, 1, 1], 1, 0, false);
    check_conv("conv2d 1x1 bias", [2, 4, 3, 3], [3, 4, 1, 1], 1, 0, true);
}

#[test]
fn conv2d_7x7_stride2() {
    check_conv(
        "conv2d 7x7/2 pad1",
        [2, 2, 11, 10],
        [3, 2, 7, 7],
        2,
        1,
        true,
    );
}

#[test]
fn conv2d_4x4_stride2_with_bias() {
    check_conv(
        "conv2d 4x4/2 pad1 bias",
        [2, 3, 8, 9],
        [2, 3, 4, 4],
        2,
        1,
        true,
    );
}

/// With a constant input (images), backward skips the input gradient and the
/// weight gradient is unchanged.
#[test]
fn conv2d_constant_input_gets_no_gradient() {
    let x = rnd(&[3, 2, 6, 6], 4);
    let mut p = Params::new();
    let wid = p.add("conv.w", rnd(&[3, 2, 3, 3], 5));
    let f = {
        let x = x.clone();
        move |t: &mut Tape, p: &Params, _: &[Var]| {
            let xv = t.input(x.clone());
            let wv = t.param(p, wid);
            t.conv2d(xv, wv, None, 2, 1)
        }
    };
    check(&p, &[], f, &linear_opts()).assert_ok("conv2d const-input");

    let grads = |with_x: bool| {
        let mut t = Tape::new();
        let xv = if with_x {
            t.input_with_grad(x.clone())
        } else {
            t.input(x.clone())
        };
        let wv = t.param(&p, wid);
        let y = t.conv2d(xv, wv, None, 2, 1);
        let seed = rnd(t.shape(y), 6);
        let g = t.backward_with(y, seed);
        (
            g.leaf(xv).is_some(),
            g.param(wid).expect("weight grad").clone(),
        )
    };
    let (has_dx, dw_skip) = grads(false);
    let (has_dx_full, dw_full) = grads(true);
    assert!(!has_dx && has_dx_full);
    assert_eq!(dw_skip, dw_full, "skipping dx must not change dw");
}

/// γ, β, running buffers and a weight for `bn_relu_conv2d` over `c` input channels.
fn bn_conv_params(c: usize, w: [usize; 4]) -> (Params, [autodiff::ParamId; 5]) {
    let mut p = Params::new();
    let g = p.add(
        "bn.gamma",
        Tensor::uniform(&[c], 0.5, 1.5, &mut ChaCha8Rng::seed_from_u64(7)),
    );
    let b = p.add(
        "bn.beta",
        Tensor::uniform(&[c], -0.5, 0.5, &mut ChaCha8Rng::seed_from_u64(8)),
    );
    let rm = p.add_buffer("bn.running_mean", Tensor::zeros(&[c]));
    let rv = p.add_buffer("bn.running_var", Tensor::ones(&[c]));
    let wid = p.add("conv.w", rnd(&w, 9));
    (p, [g, b, rm, rv, wid])
}

/// The fused `bn_relu_conv2d` over x, γ, β and the weight; in eval mode
/// also over the statistics.
#[test]
fn bn_relu_conv2d_gradcheck() {
    let (xs, ws) = ([3, 2, 6, 6], [3, 2, 3, 3]);
    let (p, [g, b, rm, rv, wid]) = bn_conv_params(2, ws);
    for train in [true, false] {
        let f = move |t: &mut Tape, p: &Params, v: &[Var]| {
            let (gv, bv, wv) = (t.param(p, g), t.param(p, b), t.param(p, wid));
            let mode = if train {
                autodiff::BnMode::Train {
                    running_mean: rm,
                    running_var: rv,
                }
            } else {
                autodiff::BnMode::Eval {
                    mean: v[1],
                    var: v[2],
                }
            };
            let bn = autodiff::BnArgs {
                gamma: gv,
                beta: bv,
                mode,
                eps: 1e-5,
            };
            t.bn_relu_conv2d(v[0], bn, wv, 2, 1)
        };
        let mut inputs = vec![rnd(&xs, 10)];
        if !train {
            inputs.push(Tensor::uniform(
                &[2],
                -0.3,
                0.3,
                &mut ChaCha8Rng::seed_from_u64(11),
            ));
            inputs.push(Tensor::uniform(
                &[2],
                0.5,
                1.5,
                &mut ChaCha8Rng::seed_from_u64(12),
            ));
        }
        // In train mode every input moves the batch statistics and so every
        // ReLU input: any step crosses some kink, and the numeric slope of
        // the inputs with small gradients is off by up to 15 % (measured
        // 1.3e-1 at eps 1e-2, 1.5e-1 at 1e-3). The parts are checked tightly
        // elsewhere: batch_norm 2d train and relu at 1e-3 (gradcheck_norm,
        // gradcheck_elementwise), the fused op against the composed one to
        // 1e-5 (gradcheck_norm::batch_norm_relu_matches_composed).
        // Step 1e-3: at the default 1e-2 a ReLU input lies within the
        // stencil's ±2h in eval mode too.
        let opts = CheckOptions {
            eps: 1e-3,
            tol: if train { 0.3 } else { 1e-2 },
            ..CheckOptions::default()
        };
        let rep = check(&p, &inputs, f, &opts);
        assert_eq!(
            rep.per_tensor.len(),
            4 + 2 * !train as usize,
            "every input checked"
        );
        rep.assert_ok(&format!("bn_relu_conv2d (train={train})"));
    }
}

/// `bn_relu_conv2d` gives the same values as `batch_norm_relu` then
/// `conv2d`, forward and every gradient, and records the same batch
/// statistics: on the 3×3/2 path, a grouped one (7×7 outputs) and Winograd.
#[test]
fn bn_relu_conv2d_matches_batch_norm_relu_then_conv2d() {
    let cases: [([usize; 4], [usize; 4], usize); 3] = [
        ([3, 4, 10, 12], [5, 4, 3, 3], 2),
        ([9, 3, 14, 14], [4, 3, 3, 3], 2),
        ([64, 16, 5, 5], [16, 16, 3, 3], 1),
    ];
    for (xs, ws, stride) in cases {
        let (p, [g, b, rm, rv, wid]) = bn_conv_params(xs[1], ws);
        let x = rnd(&xs, 13);
        let (mean, var) = (
            Tensor::uniform(&[xs[1]], -0.3, 0.3, &mut ChaCha8Rng::seed_from_u64(14)),
            Tensor::uniform(&[xs[1]], 0.5, 1.5, &mut ChaCha8Rng::seed_from_u64(15)),
        );
        for train in [true, false] {
            let run = |fused: bool| {
                let mut t = Tape::new();
                let xv = t.input_with_grad(x.clone());
                let (gv, bv, wv) = (t.param(&p, g), t.param(&p, b), t.param(&p, wid));
                let (mv, vv) = (
                    t.input_with_grad(mean.clone()),
                    t.input_with_grad(var.clone()),
                );
                let mode = if train {
                    autodiff::BnMode::Train {
                        running_mean: rm,
                        running_var: rv,
                    }
                } else {
                    autodiff::BnMode::Eval { mean: mv, var: vv }
                };
                let y = if fused {
                    let bn = autodiff::BnArgs {
                        gamma: gv,
                        beta: bv,
                        mode,
                        eps: 1e-5,
                    };
                    t.bn_relu_conv2d(xv, bn, wv, stride, 1)
                } else {
                    let a = t.batch_norm_relu(xv, gv, bv, mode, 1e-5);
                    t.conv2d(a, wv, None, stride, 1)
                };
                let seed = rnd(t.shape(y), 16);
                let stats: Vec<_> = t
                    .bn_updates
                    .iter()
                    .map(|u| (u.batch_mean.clone(), u.batch_var_unbiased.clone()))
                    .collect();
                let out = t.value(y).clone();
                let grads = t.backward_with(y, seed);
                let mut all = vec![out];
                for v in [xv, mv, vv] {
                    all.extend(grads.leaf(v).cloned());
                }
                for id in [g, b, wid] {
                    all.push(grads.param(id).expect("parameter gradient").clone());
                }
                (all, stats)
            };
            let (fused, composed) = (run(true), run(false));
            assert_eq!(
                fused.1, composed.1,
                "batch statistics, {xs:?} train={train}"
            );
            assert_eq!(fused.0.len(), composed.0.len(), "gradients present, {xs:?}");
            for (k, (u, v)) in fused.0.iter().zip(&composed.0).enumerate() {
                assert!(
                    u.data() == v.data(),
                    "bn_relu_conv2d tensor {k} (0 = output) differs from the composition, {xs:?} train={train}"
                );
            }
        }
    }
}
