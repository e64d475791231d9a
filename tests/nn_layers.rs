//! Layers of the `nn` crate: output shapes, parameter names, a gradient
//! check through each layer on tiny sizes, and init statistics where cheap.

use autodiff::gradcheck::{check, CheckOptions};
use autodiff::{Params, Tape, Tensor, Var};
use nn::{Init, Linear, LinearConfig};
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

fn max_abs(t: &Tensor) -> f32 {
    t.data().iter().fold(0.0f32, |a, &x| a.max(x.abs()))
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
    let f = |t: &mut Tape, p: &Params, v: &[Var]| {
        let h = lin.forward(t, p, v[0]);
        nb.forward(t, p, v[0]);
        h
    };
    let mut tape = Tape::new();
    let x = tape.input(rnd(&[5, 3], 3));
    let y = f(&mut tape, &p, &[x]);
    assert_eq!(tape.shape(y), &[5, 4]);
    check(&p, &[rnd(&[5, 3], 3)], f, &CheckOptions::default()).assert_ok("Linear layer");
    let g = |t: &mut Tape, p: &Params, v: &[Var]| nb.forward(t, p, v[0]);
    check(&p, &[rnd(&[5, 3], 4)], g, &CheckOptions::default()).assert_ok("Linear layer no-bias");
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
