//! Shared pieces of the criterion benches: seeded inputs, the flop counts of
//! the PyTorch peer (`../shared/peers/torch_peer.py`, so GFLOP/s compare
//! directly), and the modules built straight from tape ops.
#![allow(dead_code)]

use autodiff::ops::norm::BnMode;
use autodiff::{ParamId, Params, Tape, Tensor, Var};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

pub fn rng(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed)
}

pub fn uniform(shape: &[usize], seed: u64) -> Tensor {
    Tensor::uniform(shape, 0.0, 1.0, &mut rng(seed))
}

pub fn normal(shape: &[usize], seed: u64) -> Tensor {
    Tensor::normal(shape, 0.0, 1.0, &mut rng(seed))
}

/// 2 × multiply-adds of a convolution, in GFLOP.
pub fn conv_gflop(b: usize, cin: usize, cout: usize, k: usize, hout: usize) -> f64 {
    2.0 * (b * cout * hout * hout * cin * k * k) as f64 / 1e9
}

pub const ENC_CONVS: [(usize, usize, usize); 3] = [(12, 32, 28), (32, 32, 14), (32, 64, 7)];

pub fn encoder_gflop(b: usize, backward: bool) -> f64 {
    let fwd: Vec<f64> = ENC_CONVS
        .iter()
        .map(|&(ci, co, ho)| conv_gflop(b, ci, co, 3, ho))
        .collect();
    let s: f64 = fwd.iter().sum();
    if backward {
        3.0 * s - fwd[0]
    } else {
        s
    }
}

pub fn film_gflop(b: usize) -> f64 {
    let per_block = conv_gflop(b, 68, 64, 1, 7)
        + conv_gflop(b, 64, 64, 3, 7)
        + 2.0 * 2.0 * (b * 256 * 64) as f64 / 1e9;
    3.0 * 2.0 * per_block
}

pub fn lstm_gflop(b: usize, i: usize, h: usize, steps: usize, backward: bool) -> f64 {
    let f = 2.0 * (b * 4 * h * (i + h) * steps) as f64 / 1e9;
    if backward {
        3.0 * f
    } else {
        f
    }
}

pub fn gru_goal_gflop(b: usize, steps: usize) -> f64 {
    let f = 2.0 * (b * 3 * 1024 * (256 + 1024) * steps) as f64 / 1e9
        + 2.0 * (b * 1024 * 256) as f64 / 1e9;
    3.0 * f
}

/// A batch-norm's parameters and running buffers.
pub struct Bn {
    pub gamma: ParamId,
    pub beta: ParamId,
    pub mean: ParamId,
    pub var: ParamId,
}

impl Bn {
    pub fn new(p: &mut Params, name: &str, c: usize) -> Self {
        Self {
            gamma: p.add(&format!("{name}.gamma"), Tensor::ones(&[c])),
            beta: p.add(&format!("{name}.beta"), Tensor::zeros(&[c])),
            mean: p.add_buffer(&format!("{name}.running_mean"), Tensor::zeros(&[c])),
            var: p.add_buffer(&format!("{name}.running_var"), Tensor::ones(&[c])),
        }
    }

    pub fn train(&self) -> BnMode {
        BnMode::Train {
            running_mean: self.mean,
            running_var: self.var,
        }
    }

    pub fn relu(&self, t: &mut Tape, p: &Params, x: Var) -> Var {
        let (g, b) = (t.param(p, self.gamma), t.param(p, self.beta));
        t.batch_norm_relu(x, g, b, self.train(), 1e-5)
    }

    pub fn plain(&self, t: &mut Tape, p: &Params, x: Var) -> Var {
        let (g, b) = (t.param(p, self.gamma), t.param(p, self.beta));
        t.batch_norm(x, g, b, self.train(), 1e-5)
    }
}

/// The shared encoder of spec §4.1: 3 × {conv 3×3/2 pad 1 no bias → BN2d → ReLU}.
pub struct Encoder {
    pub convs: Vec<ParamId>,
    pub bns: Vec<Bn>,
}

impl Encoder {
    pub fn new(p: &mut Params) -> Self {
        let mut convs = vec![];
        let mut bns = vec![];
        for (i, &(ci, co, _)) in ENC_CONVS.iter().enumerate() {
            let std = (2.0 / (co * 9) as f32).sqrt();
            let w = Tensor::normal(&[co, ci, 3, 3], 0.0, std, &mut rng(100 + i as u64));
            convs.push(p.add(&format!("enc.conv{i}.w"), w));
            bns.push(Bn::new(p, &format!("enc.bn{i}"), co));
        }
        Self { convs, bns }
    }

    pub fn forward(&self, t: &mut Tape, p: &Params, x: Var) -> Var {
        let mut h = x;
        for (w, bn) in self.convs.iter().zip(&self.bns) {
            let wv = t.param(p, *w);
            let c = t.conv2d(h, wv, None, 2, 1);
            h = bn.relu(t, p, c);
        }
        h
    }
}

/// The 4 coordinate maps of the FiLM blocks (spec §4.2) as [1, 4, h, w].
pub fn coord_maps(h: usize, w: usize) -> Tensor {
    let mut out = vec![0.0f32; 4 * h * w];
    let norm = ((w as f32 / 2.0).powi(2) + (h as f32 / 2.0).powi(2)).sqrt();
    for i in 0..h {
        for j in 0..w {
            // Transposed grid with y negated, as the original code builds it.
            let x = (i as f32 + 0.5) / h as f32 * 2.0 - 1.0;
            let y = -((j as f32 + 0.5) / w as f32 * 2.0 - 1.0);
            let k = i * w + j;
            out[k] = x;
            out[h * w + k] = y;
            out[2 * h * w + k] = (x * x + y * y).sqrt() / norm;
            out[3 * h * w + k] = y.atan2(x) / std::f32::consts::PI;
        }
    }
    Tensor::from_vec(&[1, 4, h, w], out)
}

/// One FiLM block of spec §4.2.
pub struct FilmBlock {
    pub conv1: ParamId,
    pub bn1: Bn,
    pub conv2: ParamId,
    pub gw: ParamId,
    pub gb: ParamId,
    pub bw: ParamId,
    pub bb: ParamId,
    pub bn2: Bn,
}

impl FilmBlock {
    pub fn new(p: &mut Params, name: &str, seed: u64) -> Self {
        let c = 64;
        Self {
            conv1: p.add(
                &format!("{name}.conv1"),
                Tensor::normal(&[c, c + 4, 1, 1], 0.0, 0.1, &mut rng(seed)),
            ),
            bn1: Bn::new(p, &format!("{name}.bn1"), c),
            conv2: p.add(
                &format!("{name}.conv2"),
                Tensor::normal(&[c, c, 3, 3], 0.0, 0.05, &mut rng(seed + 1)),
            ),
            gw: p.add(
                &format!("{name}.gamma.w"),
                Tensor::normal(&[c, 256], 0.0, 0.05, &mut rng(seed + 2)),
            ),
            gb: p.add(&format!("{name}.gamma.b"), Tensor::ones(&[c])),
            bw: p.add(
                &format!("{name}.beta.w"),
                Tensor::normal(&[c, 256], 0.0, 0.05, &mut rng(seed + 3)),
            ),
            bb: p.add(&format!("{name}.beta.b"), Tensor::zeros(&[c])),
            bn2: Bn::new(p, &format!("{name}.bn2"), c),
        }
    }

    /// x [B,64,7,7], e [B,256], coords [B,4,7,7] (already broadcast).
    pub fn forward(&self, t: &mut Tape, p: &Params, x: Var, e: Var, coords: Var) -> Var {
        let z = t.concat(&[x, coords], 1);
        let w1 = t.param(p, self.conv1);
        let u = t.conv2d(z, w1, None, 1, 0);
        let u = self.bn1.relu(t, p, u);
        let w2 = t.param(p, self.conv2);
        let v = t.conv2d(u, w2, None, 1, 1);
        let (gw, gb, bw, bb) = (
            t.param(p, self.gw),
            t.param(p, self.gb),
            t.param(p, self.bw),
            t.param(p, self.bb),
        );
        let g = t.linear(e, gw, Some(gb));
        let b = t.linear(e, bw, Some(bb));
        let m = t.film(v, g, b);
        let o = self.bn2.relu(t, p, m);
        t.add(o, u)
    }
}
