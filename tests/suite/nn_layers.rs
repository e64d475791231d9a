//! Layers of the `nn` crate: output shapes, parameter names, a gradient
//! check through each layer on tiny sizes, and init statistics where cheap.

use autodiff::gradcheck::{check, CheckOptions};
use autodiff::ParamKind;
use autodiff::{Params, Tape, Tensor, Var};
use nn::{
    BatchNorm, BatchNormConfig, Conv2d, Conv2dConfig, Dropout, DropoutConfig, Dueling,
    DuelingConfig, Embedding, EmbeddingConfig, Film, FilmConfig, Gru, Init, Linear, LinearConfig,
    Lstm, LstmState, Mlp, MlpConfig, Mode, RnnConfig,
};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn rng(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed)
}

fn rnd(shape: &[usize], seed: u64) -> Tensor {
    Tensor::uniform(shape, -1.0, 1.0, &mut rng(seed))
}

fn mean_std(t: &Tensor) -> (f64, f64) {
    let n = t.numel() as f64;
    let m = t.data().iter().map(|&x| x as f64).sum::<f64>() / n;
    let v = t
        .data()
        .iter()
        .map(|&x| (x as f64 - m).powi(2))
        .sum::<f64>()
        / n;
    (m, v.sqrt())
}

/// Largest |x|; +∞ if any value is not finite (f32::max would drop a NaN).
fn max_abs(t: &Tensor) -> f32 {
    t.data().iter().fold(0.0f32, |a, &x| {
        if x.is_finite() {
            a.max(x.abs())
        } else {
            f32::INFINITY
        }
    })
}

#[test]
fn linear_names_shapes_and_gradcheck() {
    let mut p = Params::new();
    let lin = Linear::new(&LinearConfig::new(3, 4), &mut p, "net.fc", &mut rng(1));
    assert_eq!(p.name(lin.weight), "net.fc.weight");
    assert_eq!(p.get(lin.weight).shape(), &[4, 3]);
    assert_eq!(p.name(lin.bias.unwrap()), "net.fc.bias");
    let nb = Linear::new(
        &LinearConfig::new(3, 2).no_bias(),
        &mut p,
        "net.nb",
        &mut rng(2),
    );
    assert!(nb.bias.is_none());
    // Both layers' outputs, side by side: every trainable parameter must
    // reach the checked output.
    let f = |t: &mut Tape, p: &Params, v: &[Var]| {
        let h = lin.forward(t, p, v[0]);
        let g = nb.forward(t, p, v[0]);
        t.concat(&[h, g], 1)
    };
    let mut tape = Tape::new();
    let x = tape.input(rnd(&[5, 3], 3));
    let y = f(&mut tape, &p, &[x]);
    assert_eq!(tape.shape(y), &[5, 6]);
    // Linear in input and weights: a step of 0.1 has no truncation error.
    check(&p, &[rnd(&[5, 3], 3)], f, &opts_eps(0.1)).assert_ok("Linear layer + no-bias layer");
}

#[test]
fn linear_default_init_is_pytorch_uniform() {
    let mut p = Params::new();
    let lin = Linear::new(&LinearConfig::new(400, 300), &mut p, "l", &mut rng(5));
    let b = 1.0 / 400f32.sqrt();
    let w = p.get(lin.weight);
    assert!(max_abs(w) <= b);
    // U(−b, b) has std b/√3.
    let (m, s) = mean_std(w);
    assert!(m.abs() < 1e-3, "mean {m}");
    assert!((s / (b as f64 / 3f64.sqrt()) - 1.0).abs() < 0.02, "std {s}");
    let bias = p.get(lin.bias.unwrap());
    assert!(max_abs(bias) <= b && max_abs(bias) > 0.5 * b);
}

#[test]
fn linear_kaiming_fan_out_init() {
    let mut p = Params::new();
    let cfg = LinearConfig::new(300, 500).with_init(Init::kaiming_relu());
    let lin = Linear::new(&cfg, &mut p, "l", &mut rng(6));
    let (m, s) = mean_std(p.get(lin.weight));
    let want = (2.0f64 / 500.0).sqrt();
    assert!(m.abs() < 2e-3, "mean {m}");
    assert!((s / want - 1.0).abs() < 0.01, "std {s} vs {want}");
    let bias = p.get(lin.bias.unwrap());
    assert!(max_abs(bias) <= 0.08 && max_abs(bias) > 0.06);
    // Configs round-trip through serde with the init tagged by kind.
    let json = serde_json::to_string(&cfg).unwrap();
    assert!(json.contains("kaiming_normal_fan_out"), "{json}");
    let back: LinearConfig = serde_json::from_str(&json).unwrap();
    assert_eq!(back, cfg);
    let short: LinearConfig =
        serde_json::from_str(r#"{"in_features": 2, "out_features": 3}"#).unwrap();
    assert_eq!(short, LinearConfig::new(2, 3));
}

fn opts() -> CheckOptions {
    CheckOptions::default()
}

/// The default check at another tolerance (each use says why).
fn opts_tol(tol: f64) -> CheckOptions {
    CheckOptions {
        tol,
        ..CheckOptions::default()
    }
}

/// BN ahead of a ReLU: step 1e-3 (see `mlp_names_shapes_modes_and_gradcheck`).
fn mlp_opts() -> CheckOptions {
    CheckOptions {
        eps: 1e-3,
        tol: 4e-2,
        ..CheckOptions::default()
    }
}

/// The default check with another step (each use says why).
fn opts_eps(eps: f32) -> CheckOptions {
    CheckOptions {
        eps,
        ..CheckOptions::default()
    }
}

#[test]
fn conv2d_shapes_init_and_gradcheck() {
    let mut p = Params::new();
    let cfg = Conv2dConfig::new(3, 4, 3).stride(2).padding(1);
    let conv = Conv2d::new(&cfg, &mut p, "enc.conv0", &mut rng(1));
    assert_eq!(p.name(conv.weight), "enc.conv0.weight");
    assert_eq!(p.get(conv.weight).shape(), &[4, 3, 3, 3]);
    assert!(max_abs(p.get(conv.weight)) <= 1.0 / 27f32.sqrt());
    let x = rnd(&[2, 3, 7, 7], 2);
    let mut tape = Tape::new();
    let xv = tape.input(x.clone());
    let y = conv.forward(&mut tape, &p, xv);
    assert_eq!(tape.shape(y), &[2, 4, cfg.out_size(7), cfg.out_size(7)]);
    assert_eq!(cfg.out_size(7), 4);
    let f = |t: &mut Tape, p: &Params, v: &[Var]| conv.forward(t, p, v[0]);
    // Linear in input and weights: a step of 0.1 has no truncation error
    // and 10× less rounding noise (3.3e-3 at 1e-2, 2.8e-4 at 0.1).
    check(&p, &[x], f, &opts_eps(0.1)).assert_ok("Conv2d layer 3x3/2 pad 1 + bias");

    // Kaiming fan-out: std √2/√(O·k²).
    let mut q = Params::new();
    let big = Conv2dConfig::new(16, 64, 3)
        .no_bias()
        .with_init(Init::kaiming_relu());
    let c = Conv2d::new(&big, &mut q, "c", &mut rng(3));
    assert!(c.bias.is_none());
    let (m, s) = mean_std(q.get(c.weight));
    let want = (2.0f64 / (64.0 * 9.0)).sqrt();
    assert!(
        m.abs() < 3e-3 && (s / want - 1.0).abs() < 0.03,
        "mean {m} std {s} vs {want}"
    );
}

#[test]
fn batch_norm_init_modes_and_running_stats() {
    let mut p = Params::new();
    let bn = BatchNorm::new(&BatchNormConfig::new(3), &mut p, "enc.bn0");
    assert_eq!(p.get(bn.weight).data(), &[1.0; 3]);
    assert_eq!(p.get(bn.bias).data(), &[0.0; 3]);
    assert_eq!(p.kind(bn.running_mean), ParamKind::Buffer);
    assert_eq!(p.kind(bn.running_var), ParamKind::Buffer);
    assert_eq!(p.name(bn.running_var), "enc.bn0.running_var");
    assert_eq!(p.get(bn.running_var).data(), &[1.0; 3]);

    // 2-d, train mode: per-channel output mean 0, biased variance ≈ 1.
    let x = Tensor::normal(&[4, 3, 2, 2], 2.0, 3.0, &mut rng(4));
    let mut tape = Tape::new();
    let xv = tape.input(x.clone());
    let y = bn.forward(&mut tape, &p, xv, Mode::Train);
    let yv = tape.value(y).clone();
    for c in 0..3 {
        let vals: Vec<f64> = (0..4)
            .flat_map(|n| (0..4).map(move |k| (n, k)))
            .map(|(n, k)| yv.data()[(n * 3 + c) * 4 + k] as f64)
            .collect();
        let m = vals.iter().sum::<f64>() / 16.0;
        let v = vals.iter().map(|a| (a - m).powi(2)).sum::<f64>() / 16.0;
        assert!(
            m.abs() < 1e-5 && (v - 1.0).abs() < 1e-3,
            "channel {c}: mean {m} var {v}"
        );
    }
    // Folding: running ← 0.9·running + 0.1·batch (unbiased variance).
    assert_eq!(tape.bn_updates.len(), 1);
    let u = tape.bn_updates[0].clone();
    bn.fold(&mut p, &tape);
    for c in 0..3 {
        let rm = p.get(bn.running_mean).data()[c];
        let rv = p.get(bn.running_var).data()[c];
        assert!((rm - 0.1 * u.batch_mean[c]).abs() < 1e-6);
        assert!((rv - (0.9 + 0.1 * u.batch_var_unbiased[c])).abs() < 1e-6);
    }

    // Eval mode uses the running buffers: y = (x − μ)/√(σ² + eps).
    let mut tape = Tape::new();
    let xv = tape.input(x.clone());
    let y = bn.forward(&mut tape, &p, xv, Mode::Eval);
    assert!(tape.bn_updates.is_empty());
    let (rm, rv) = (p.get(bn.running_mean).data(), p.get(bn.running_var).data());
    for (i, (&a, &b)) in x.data().iter().zip(tape.value(y).data()).enumerate() {
        let c = (i / 4) % 3;
        let want = (a - rm[c]) / (rv[c] + 1e-5).sqrt();
        assert!((b - want).abs() < 1e-5, "{i}: {b} vs {want}");
    }
}

#[test]
fn batch_norm_gradcheck_1d_and_2d_train_and_eval() {
    let mut p = Params::new();
    let bn = BatchNorm::new(&BatchNormConfig::new(3), &mut p, "bn");
    // Non-trivial γ, β and running stats.
    p.set(bn.weight, Tensor::from_vec(&[3], vec![0.5, 1.5, -1.0]));
    p.set(bn.bias, Tensor::from_vec(&[3], vec![0.1, -0.2, 0.3]));
    p.set(
        bn.running_mean,
        Tensor::from_vec(&[3], vec![0.2, -0.1, 0.0]),
    );
    p.set(bn.running_var, Tensor::from_vec(&[3], vec![0.5, 2.0, 1.0]));
    let bn = &bn;
    for (shape, label) in [(&[5usize, 3][..], "1d"), (&[2, 3, 2, 3][..], "2d")] {
        for mode in [Mode::Train, Mode::Eval] {
            let f = move |t: &mut Tape, p: &Params, v: &[Var]| bn.forward(t, p, v[0], mode);
            // Train mode normalises by the batch's own statistics (a
            // 1/σ³ term in the backward): measured 3.5e-3 at eps 1e-2,
            // 3.1e-4 at 3e-2 (no kink in plain BN).
            let o = match mode {
                Mode::Train => opts_eps(3e-2),
                Mode::Eval => opts(),
            };
            check(&p, &[rnd(shape, 5)], f, &o)
                .assert_ok(&format!("BatchNorm layer {label} {mode:?}"));
        }
    }
}

#[test]
fn embedding_init_padding_and_gradcheck() {
    let mut p = Params::new();
    let cfg = EmbeddingConfig::new(200, 64).padding_idx(0);
    let emb = Embedding::new(&cfg, &mut p, "goal.embed", &mut rng(6));
    let w = p.get(emb.weight).clone();
    assert_eq!(w.shape(), &[200, 64]);
    assert!(
        w.data()[..64].iter().all(|&x| x == 0.0),
        "padding row not zero"
    );
    let rest = Tensor::from_vec(&[199, 64], w.data()[64..].to_vec());
    let (m, s) = mean_std(&rest);
    assert!(
        m.abs() < 0.03 && (s - 1.0).abs() < 0.03,
        "N(0,1) init: mean {m} std {s}"
    );

    let ids = [3usize, 0, 3, 7, 0];
    let mut tape = Tape::new();
    let out = emb.forward(&mut tape, &p, &ids);
    assert_eq!(tape.shape(out), &[5, 64]);
    assert_eq!(&tape.value(out).data()[64..128], &[0.0; 64]);
    let loss = tape.sum_all(out);
    let g = tape.backward(loss);
    let gw = g.param(emb.weight).expect("table gradient");
    assert!(
        gw.data()[..64].iter().all(|&x| x == 0.0),
        "padding row got a gradient"
    );
    assert!(
        gw.data()[3 * 64..4 * 64].iter().all(|&x| x == 2.0),
        "row 3 used twice"
    );

    let mut small = Params::new();
    let e = Embedding::new(
        &EmbeddingConfig::new(5, 3).padding_idx(1),
        &mut small,
        "e",
        &mut rng(7),
    );
    let f = move |t: &mut Tape, p: &Params, _: &[Var]| e.forward(t, p, &[4, 1, 0, 4, 2]);
    check(&small, &[], f, &opts()).assert_ok("Embedding layer");
}

#[test]
fn lstm_unroll_matches_stepping_and_gradchecks() {
    let mut p = Params::new();
    let (b, t, i, h) = (2, 3, 4, 5);
    let lstm = Lstm::new(&RnnConfig::new(i, h), &mut p, "r2d2.core.lstm", &mut rng(8));
    assert_eq!(p.name(lstm.weights.w_ih), "r2d2.core.lstm.w_ih");
    assert_eq!(p.get(lstm.weights.w_ih).shape(), &[4 * h, i]);
    assert_eq!(p.get(lstm.weights.w_hh).shape(), &[4 * h, h]);
    assert_eq!(p.get(lstm.weights.b_hh).shape(), &[4 * h]);
    let bound = 1.0 / (h as f32).sqrt();
    for id in p.ids() {
        assert!(
            max_abs(p.get(id)) <= bound,
            "{} exceeds U(±1/√H)",
            p.name(id)
        );
    }
    let x = rnd(&[b, t, i], 9);
    let (h0, c0) = (rnd(&[b, h], 10), rnd(&[b, h], 11));

    let mut tape = Tape::new();
    let xv = tape.input(x.clone());
    let st = LstmState {
        h: tape.input(h0.clone()),
        c: tape.input(c0.clone()),
    };
    let (all, last) = lstm.forward(&mut tape, &p, xv, Some(st));
    assert_eq!(tape.shape(all), &[b, t, h]);
    let all_v = tape.value(all).clone();
    let last_h = tape.value(last.h).clone();
    // Step by step with the cell.
    let mut s = st;
    for k in 0..t {
        let xt = Tensor::from_vec(
            &[b, i],
            (0..b)
                .flat_map(|n| x.data()[(n * t + k) * i..(n * t + k + 1) * i].to_vec())
                .collect(),
        );
        let xt = tape.input(xt);
        s = lstm.step(&mut tape, &p, xt, s);
        for n in 0..b {
            let a = &all_v.data()[(n * t + k) * h..(n * t + k + 1) * h];
            let c = &tape.value(s.h).data()[n * h..(n + 1) * h];
            for (u, v) in a.iter().zip(c) {
                assert!((u - v).abs() < 1e-5, "step {k}: unroll {u} vs cell {v}");
            }
        }
    }
    assert!(tape.value(s.h).max_abs_diff(&last_h) < 1e-5);
    let zs = lstm.zero_state(&mut tape, 3);
    assert_eq!(tape.value(zs.c).data(), &[0.0; 15]);

    // Every weight, bias, the input and the initial state over a 3-step unroll.
    let f = |t: &mut Tape, p: &Params, v: &[Var]| {
        let st = LstmState { h: v[1], c: v[2] };
        let (all, last) = lstm.forward(t, p, v[0], Some(st));
        let flat = t.reshape(all, &[b * 3 * h]);
        let c = t.reshape(last.c, &[b * h]);
        t.concat(&[flat, c], 0)
    };
    // Three steps of f32 gates: the numeric slope of the small recurrent
    // gradients carries ~1 % rounding noise (measured 8.9e-3, the same at
    // eps 3e-2).
    check(&p, &[x, h0, c0], f, &opts_tol(2e-2)).assert_ok("Lstm layer 3-step unroll");
}

#[test]
fn gru_unroll_matches_stepping_and_gradchecks() {
    let mut p = Params::new();
    let (b, t, i, h) = (2, 3, 4, 5);
    let gru = Gru::new(&RnnConfig::new(i, h), &mut p, "goal.gru", &mut rng(12));
    assert_eq!(p.get(gru.weights.w_ih).shape(), &[3 * h, i]);
    assert_eq!(p.get(gru.weights.w_hh).shape(), &[3 * h, h]);
    let x = rnd(&[b, t, i], 13);
    let h0 = rnd(&[b, h], 14);
    let mut tape = Tape::new();
    let xv = tape.input(x.clone());
    let hv = tape.input(h0.clone());
    let (all, last) = gru.forward(&mut tape, &p, xv, Some(hv));
    assert_eq!(tape.shape(all), &[b, t, h]);
    let all_v = tape.value(all).clone();
    let mut s = hv;
    for k in 0..t {
        let xt = Tensor::from_vec(
            &[b, i],
            (0..b)
                .flat_map(|n| x.data()[(n * t + k) * i..(n * t + k + 1) * i].to_vec())
                .collect(),
        );
        let xt = tape.input(xt);
        s = gru.step(&mut tape, &p, xt, s);
        for n in 0..b {
            let a = &all_v.data()[(n * t + k) * h..(n * t + k + 1) * h];
            let c = &tape.value(s).data()[n * h..(n + 1) * h];
            for (u, v) in a.iter().zip(c) {
                assert!((u - v).abs() < 1e-5, "step {k}: unroll {u} vs cell {v}");
            }
        }
    }
    assert!(tape.value(s).max_abs_diff(tape.value(last)) < 1e-5);
    let f = |t: &mut Tape, p: &Params, v: &[Var]| gru.forward(t, p, v[0], Some(v[1])).0;
    // As the LSTM: measured 9.9e-3 (2.3e-3 at eps 3e-2).
    check(&p, &[x, h0], f, &opts_tol(2e-2)).assert_ok("Gru layer 3-step unroll");
}

#[test]
fn film_modulates_per_channel_and_gradchecks() {
    let mut p = Params::new();
    let film = Film::new(&FilmConfig::new(4, 3), &mut p, "film0", &mut rng(15));
    assert!(p.id("film0.gamma.weight").is_some() && p.id("film0.beta.bias").is_some());
    let x = rnd(&[2, 3, 2, 2], 16);
    let e = rnd(&[2, 4], 17);
    let mut tape = Tape::new();
    let (xv, ev) = (tape.input(x.clone()), tape.input(e.clone()));
    let y = film.forward(&mut tape, &p, xv, ev);
    let g = film.gamma.forward(&mut tape, &p, ev);
    let bt = film.beta.forward(&mut tape, &p, ev);
    let (gv, bv) = (tape.value(g).clone(), tape.value(bt).clone());
    for (idx, (&a, &out)) in x.data().iter().zip(tape.value(y).data()).enumerate() {
        let nc = idx / 4;
        let want = gv.data()[nc] * a + bv.data()[nc];
        assert!((out - want).abs() < 1e-6);
    }
    let f = |t: &mut Tape, p: &Params, v: &[Var]| film.forward(t, p, v[0], v[1]);
    check(&p, &[x, e], f, &opts()).assert_ok("Film layer");
}

#[test]
fn dueling_head_combines_value_and_centred_advantage() {
    let mut p = Params::new();
    let head = Dueling::new(&DuelingConfig::new(6, 7), &mut p, "r2d2.head", &mut rng(18));
    assert_eq!(p.get(head.value.weight).shape(), &[1, 6]);
    assert_eq!(p.get(head.advantage.weight).shape(), &[7, 6]);
    let x = rnd(&[3, 6], 19);
    let mut tape = Tape::new();
    let xv = tape.input(x.clone());
    let q = head.forward(&mut tape, &p, xv);
    assert_eq!(tape.shape(q), &[3, 7]);
    let v = head.value.forward(&mut tape, &p, xv);
    let a = head.advantage.forward(&mut tape, &p, xv);
    let (qv, vv, av) = (tape.value(q), tape.value(v), tape.value(a));
    for n in 0..3 {
        let row = &av.data()[n * 7..(n + 1) * 7];
        let mean = row.iter().sum::<f32>() / 7.0;
        for (k, &a) in row.iter().enumerate() {
            let want = vv.data()[n] + a - mean;
            assert!((qv.data()[n * 7 + k] - want).abs() < 1e-5);
        }
    }
    let f = |t: &mut Tape, p: &Params, v: &[Var]| head.forward(t, p, v[0]);
    check(&p, &[x], f, &opts()).assert_ok("Dueling head");
}

#[test]
fn dropout_is_inverted_in_train_and_identity_in_eval() {
    let d = Dropout::new(&DropoutConfig { p: 0.25 });
    let mut tape = Tape::new();
    let x = tape.input(Tensor::ones(&[100, 100]));
    let mut r = rng(20);
    assert_eq!(d.forward(&mut tape, x, Mode::Eval, &mut r), x);
    let y = d.forward(&mut tape, x, Mode::Train, &mut r);
    let yv = tape.value(y);
    let zeros = yv.data().iter().filter(|&&v| v == 0.0).count();
    assert!(yv
        .data()
        .iter()
        .all(|&v| v == 0.0 || (v - 1.0 / 0.75).abs() < 1e-6));
    let frac = zeros as f64 / 1e4;
    assert!((frac - 0.25).abs() < 0.02, "dropped fraction {frac}");
}

#[test]
fn mlp_names_shapes_modes_and_gradcheck() {
    let mut p = Params::new();
    let cfg = MlpConfig::new(6, &[5, 4])
        .with_batch_norm()
        .with_init(Init::kaiming_relu());
    let mlp = Mlp::new(&cfg, &mut p, "r2d2.mlp", &mut rng(21));
    for name in [
        "r2d2.mlp.0.linear.weight",
        "r2d2.mlp.0.bn.weight",
        "r2d2.mlp.0.bn.running_mean",
        "r2d2.mlp.1.linear.weight",
        "r2d2.mlp.1.bn.running_var",
    ] {
        assert!(p.id(name).is_some(), "{name} missing");
    }
    assert!(
        p.id("r2d2.mlp.0.linear.bias").is_none(),
        "spec MLPs have no bias"
    );
    assert_eq!(cfg.out_features(), 4);
    let x = rnd(&[5, 6], 22);
    let mlp = &mlp;
    for mode in [Mode::Train, Mode::Eval] {
        let mut tape = Tape::new();
        let xv = tape.input(x.clone());
        let y = mlp.forward(&mut tape, &p, xv, mode, &mut rng(0));
        assert_eq!(tape.shape(y), &[5, 4]);
        assert!(
            tape.value(y).data().iter().all(|&v| v >= 0.0),
            "ReLU output"
        );
        assert_eq!(
            tape.bn_updates.len(),
            if mode == Mode::Train { 2 } else { 0 }
        );
        let f =
            move |t: &mut Tape, p: &Params, v: &[Var]| mlp.forward(t, p, v[0], mode, &mut rng(0));
        // BN ahead of a ReLU: step 1e-3, as a wider one crosses kinks
        // (1.3 at 1e-2 in eval mode); measured 5.2e-3 in train mode, 1.8e-2
        // in eval mode (bn.bias of the first block).
        check(&p, std::slice::from_ref(&x), f, &mlp_opts()).assert_ok(&format!("Mlp BN {mode:?}"));
    }
    // With dropout: the closure reseeds its RNG, so the mask is fixed.
    let mut q = Params::new();
    let cfg = MlpConfig::new(6, &[5]).with_batch_norm().with_dropout(0.25);
    let mlp = Mlp::new(&cfg, &mut q, "spk.mlp", &mut rng(23));
    let f = |t: &mut Tape, p: &Params, v: &[Var]| mlp.forward(t, p, v[0], Mode::Train, &mut rng(1));
    // As above (3.8e-1 at the default step 1e-2).
    check(&q, &[x], f, &mlp_opts()).assert_ok("Mlp BN dropout Train");
}

#[test]
fn layer_configs_deserialise_with_defaults() {
    let c: Conv2dConfig =
        serde_json::from_str(r#"{"in_channels": 12, "out_channels": 32, "kernel_size": 3, "stride": 2, "padding": 1, "bias": false}"#).unwrap();
    assert_eq!(
        c,
        Conv2dConfig::new(12, 32, 3).stride(2).padding(1).no_bias()
    );
    let b: BatchNormConfig = serde_json::from_str(r#"{"num_features": 64}"#).unwrap();
    assert_eq!(b, BatchNormConfig::new(64));
    let m: MlpConfig = serde_json::from_str(
        r#"{"in_features": 3136, "hidden": [256, 128, 64], "batch_norm": true, "init": {"kind": "kaiming_normal_fan_out", "gain": 1.4142135, "bias_bound": 0.08}}"#,
    )
    .unwrap();
    assert_eq!(
        m,
        MlpConfig::new(3136, &[256, 128, 64])
            .with_batch_norm()
            .with_init(Init::kaiming_relu())
    );
    assert!(serde_json::from_str::<BatchNormConfig>(r#"{"num_features": 4, "typo": 1}"#).is_err());
}
