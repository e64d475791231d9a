//! Adam, gradient clipping, target updates and BN running-stat folding
//! against independent f64 references and hand-computed values.

use autodiff::tape::BnUpdate;
use autodiff::{Gradients, ParamId, Params, Tensor};
use nn::{clip_grad_norm, fold_bn_updates, hard_update, soft_update, Adam, AdamConfig, Buffers};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn grads(entries: &[(ParamId, Tensor)]) -> Gradients {
    let mut g = Gradients::default();
    for (id, t) in entries {
        g.params.insert(*id, t.clone());
    }
    g
}

/// Adam in f64, written from the spec's formula (§4.5), one parameter.
struct RefAdam {
    m: Vec<f64>,
    v: Vec<f64>,
    t: i32,
}

impl RefAdam {
    fn step(&mut self, theta: &mut [f64], g: &[f32], c: &AdamConfig) {
        self.t += 1;
        let (b1, b2) = (c.beta1, c.beta2);
        for i in 0..theta.len() {
            let gi = g[i] as f64;
            self.m[i] = b1 * self.m[i] + (1.0 - b1) * gi;
            self.v[i] = b2 * self.v[i] + (1.0 - b2) * gi * gi;
            let mh = self.m[i] / (1.0 - b1.powi(self.t));
            let vh = self.v[i] / (1.0 - b2.powi(self.t));
            theta[i] -= c.lr as f64 * mh / (vh.sqrt() + c.eps as f64);
        }
    }
}

#[test]
fn adam_matches_f64_reference_over_many_steps() {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    for eps in [1e-8f32, 1e-12, 1e-16] {
        let cfg = AdamConfig {
            lr: 1e-2,
            beta1: 0.9,
            beta2: 0.999,
            eps,
        };
        let mut p = Params::new();
        let w0 = Tensor::uniform(&[7], -1.0, 1.0, &mut rng);
        let w = p.add("w", w0.clone());
        let mut theta: Vec<f64> = w0.data().iter().map(|&x| x as f64).collect();
        let mut r = RefAdam {
            m: vec![0.0; 7],
            v: vec![0.0; 7],
            t: 0,
        };
        let mut opt = Adam::new(cfg);
        let mut worst = 0f64;
        for step in 0..50 {
            // Gradients over 8 orders of magnitude, some sign changes.
            let scale = 10f32.powi(-(step % 9));
            let g = Tensor::uniform(&[7], -scale, scale, &mut rng);
            opt.step(&mut p, &grads(&[(w, g.clone())]));
            r.step(&mut theta, g.data(), &cfg);
            for (a, b) in p.get(w).data().iter().zip(&theta) {
                assert!(a.is_finite() && b.is_finite(), "step {step}: {a} vs {b}");
                worst = worst.max((*a as f64 - b).abs());
            }
        }
        eprintln!("adam eps={eps:e}: worst |f32 − f64 reference| over 50 steps {worst:.2e}");
        assert!(worst < 1e-5, "eps {eps}: deviates by {worst}");
        assert_eq!(opt.state(w).unwrap().step, 50);
    }
}

#[test]
fn adam_eps_is_added_after_the_square_root() {
    // g = 1e-8 at t = 1: √v̂ = 1e-8, so with eps = 1e-8 added after the root
    // the step is lr · 1e-8 / 2e-8 = lr / 2. Inside the root (√(v̂ + eps) ≈
    // 1e-4) it would be ~1e-4 · lr.
    let mut p = Params::new();
    let w = p.add("w", Tensor::zeros(&[1]));
    let mut opt = Adam::new(AdamConfig::new(1.0).with_eps(1e-8));
    opt.step(&mut p, &grads(&[(w, Tensor::full(&[1], 1e-8))]));
    let d = p.get(w).data()[0];
    assert!((d + 0.5).abs() < 1e-5, "moved by {d}, expected -0.5");
}

#[test]
fn adam_with_eps_1e16_survives_vanishing_gradients() {
    // After a large gradient, a long run of exactly-zero gradients decays v
    // towards 0; with eps 1e-16 the update m̂/(√v̂ + eps) must stay finite.
    let mut p = Params::new();
    let w = p.add("w", Tensor::zeros(&[2]));
    let mut opt = Adam::new(AdamConfig::new(1e-3).with_eps(1e-16));
    opt.step(
        &mut p,
        &grads(&[(w, Tensor::from_vec(&[2], vec![3.0, 0.0]))]),
    );
    for _ in 0..20_000 {
        opt.step(&mut p, &grads(&[(w, Tensor::zeros(&[2]))]));
    }
    let d = p.get(w).data();
    assert!(d.iter().all(|x| x.is_finite()), "{d:?}");
    assert_eq!(
        d[1], 0.0,
        "a coordinate that never saw a gradient must not move"
    );
}

#[test]
fn adam_skips_buffers_and_parameters_without_gradient() {
    let mut p = Params::new();
    let a = p.add("a", Tensor::ones(&[2]));
    let b = p.add("b", Tensor::ones(&[2]));
    let buf = p.add_buffer("bn.running_mean", Tensor::ones(&[2]));
    let mut opt = Adam::new(AdamConfig::new(0.1));
    opt.step(&mut p, &grads(&[(a, Tensor::ones(&[2]))]));
    opt.step(
        &mut p,
        &grads(&[(a, Tensor::ones(&[2])), (b, Tensor::ones(&[2]))]),
    );
    assert_eq!(p.get(buf).data(), &[1.0, 1.0]);
    assert!(opt.state(buf).is_none());
    assert_eq!(opt.state(a).unwrap().step, 2);
    // b's first step: bias correction with its own t = 1, so it moves by lr.
    assert_eq!(opt.state(b).unwrap().step, 1);
    assert!((p.get(b).data()[0] - 0.9).abs() < 1e-6);
}

#[test]
#[should_panic(expected = "gradient given for buffer")]
fn adam_rejects_a_gradient_for_a_buffer() {
    let mut p = Params::new();
    let buf = p.add_buffer("bn.running_var", Tensor::ones(&[2]));
    Adam::new(AdamConfig::new(0.1)).step(&mut p, &grads(&[(buf, Tensor::ones(&[2]))]));
}

#[test]
fn adam_minimises_a_quadratic() {
    let mut p = Params::new();
    let w = p.add("w", Tensor::from_vec(&[3], vec![5.0, -3.0, 0.5]));
    let mut opt = Adam::new(AdamConfig::new(0.05).with_eps(1e-12));
    for _ in 0..2000 {
        let g = Tensor::from_vec(&[3], p.get(w).data().iter().map(|x| 2.0 * x).collect());
        opt.step(&mut p, &grads(&[(w, g)]));
    }
    assert!(
        p.get(w).data().iter().all(|x| x.abs() < 1e-2),
        "{:?}",
        p.get(w).data()
    );
}

#[test]
fn clip_returns_the_pre_clip_norm_and_scales_above_the_bound() {
    let mut p = Params::new();
    let a = p.add("a", Tensor::zeros(&[2]));
    let b = p.add("b", Tensor::zeros(&[1]));
    let mut g = grads(&[
        (a, Tensor::from_vec(&[2], vec![3.0, 0.0])),
        (b, Tensor::from_vec(&[1], vec![4.0])),
    ]);
    let n = clip_grad_norm(&mut g, 0.5);
    assert!((n - 5.0).abs() < 1e-6, "{n}");
    let after = nn::grad_norm(&g);
    assert!((after - 0.5).abs() < 1e-6, "norm after clipping {after}");
    // PyTorch's coefficient: max / (norm + 1e-6).
    let coef = 0.5f64 / (5.0 + 1e-6);
    assert!((g.params[&a].data()[0] as f64 - 3.0 * coef).abs() < 1e-7);

    // Below the bound: untouched.
    let mut g2 = grads(&[(a, Tensor::from_vec(&[2], vec![0.3, 0.4]))]);
    let n2 = clip_grad_norm(&mut g2, 10.0);
    assert!((n2 - 0.5).abs() < 1e-6);
    assert_eq!(g2.params[&a].data(), &[0.3, 0.4]);
}

#[test]
fn clip_norm_accumulates_in_f64() {
    // One gradient of 1, then 250 000 of 2e-4: each square (4e-8) is below
    // half an f32 ulp of 1, so a sequential f32 sum stays at exactly 1 and
    // reports norm 1; in f64 the squares add 0.01.
    let mut p = Params::new();
    let big = p.add("big", Tensor::zeros(&[1]));
    let small = p.add("small", Tensor::zeros(&[250_000]));
    let mut g = grads(&[
        (big, Tensor::from_vec(&[1], vec![1.0])),
        (small, Tensor::full(&[250_000], 2e-4)),
    ]);
    let n = clip_grad_norm(&mut g, 100.0);
    assert!((n as f64 - 1.01f64.sqrt()).abs() < 1e-6, "{n}");
}

#[test]
fn polyak_update_keeps_target_bn_buffers_and_converges() {
    let build = |w: f32, rv: f32| {
        let mut p = Params::new();
        p.add("net.l0.weight", Tensor::full(&[2, 2], w));
        p.add_buffer("net.bn.running_var", Tensor::full(&[2], rv));
        p.add("net.l1.weight", Tensor::full(&[2], w));
        p
    };
    let src = build(1.0, 7.0);
    let mut tgt = build(0.0, 1.0);
    let tau = 4e-4;
    for _ in 0..10 {
        soft_update(&mut tgt, &src, tau, Buffers::Keep);
    }
    // θ̄ after k updates towards a fixed θ = 1: 1 − (1 − τ)^k.
    let want = 1.0 - (1.0f64 - tau as f64).powi(10);
    let got = tgt.get(tgt.id("net.l1.weight").unwrap()).data()[0] as f64;
    assert!((got - want).abs() < 1e-6, "{got} vs {want}");
    let rv = tgt.id("net.bn.running_var").unwrap();
    assert_eq!(tgt.get(rv).data(), &[1.0, 1.0]);
    hard_update(&mut tgt, &src, Buffers::Keep);
    assert_eq!(tgt.get(tgt.id("net.l0.weight").unwrap()).data(), &[1.0; 4]);
    assert_eq!(tgt.get(rv).data(), &[1.0, 1.0]);
}

#[test]
fn bn_fold_uses_momentum_and_unbiased_variance() {
    let mut p = Params::new();
    let rm = p.add_buffer("bn.running_mean", Tensor::zeros(&[1]));
    let rv = p.add_buffer("bn.running_var", Tensor::ones(&[1]));
    // Batch {1, 3}: mean 2, unbiased var 2.
    let u = BnUpdate {
        running_mean: rm,
        running_var: rv,
        batch_mean: vec![2.0],
        batch_var_unbiased: vec![2.0],
    };
    fold_bn_updates(&mut p, &[u], nn::BN_MOMENTUM);
    assert!((p.get(rm).data()[0] - 0.2).abs() < 1e-7);
    assert!((p.get(rv).data()[0] - 1.1).abs() < 1e-7);
}
