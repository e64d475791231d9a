//! Every fused op of the loss / rnn / random families against the same
//! computation composed from primitive ops (linear, narrow, sigmoid, tanh,
//! mul, add, log_softmax, gather, softmax, ...): forward values and the
//! gradients of every input and parameter agree to 1e-5 relative
//! (`|a − b| / max(1, |a|, |b|)`, the gradient checker's measure).
//!
//! Gradients are taken of a fixed random projection `Σ w ⊙ y` of the outputs,
//! so every output element contributes.

use autodiff::gradcheck::{rel_err, worst_of};
use autodiff::ops::random::gumbel_noise;
use autodiff::{Gradients, ParamId, Params, Tape, Tensor, Var};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

const TOL: f64 = 1e-5;

fn rnd(shape: &[usize], lo: f32, hi: f32, seed: u64) -> Tensor {
    Tensor::uniform(shape, lo, hi, &mut ChaCha8Rng::seed_from_u64(seed))
}

/// Worst `|a − b| / max(1, |a|, |b|)` over two tensors of one shape; +∞
/// when any value of either is not finite (NaN or ∞ never agree).
fn rel(a: &Tensor, b: &Tensor) -> f64 {
    assert_eq!(a.shape(), b.shape());
    a.data()
        .iter()
        .zip(b.data())
        .map(|(&x, &y)| rel_err(x as f64, y as f64, 1.0))
        .fold(0.0, worst_of)
}

/// Assert agreement and return the error, printed for the report.
#[track_caller]
fn agree(what: &str, a: &Tensor, b: &Tensor, tol: f64) -> f64 {
    let e = rel(a, b);
    eprintln!("FUSED {what} {e:.3e}");
    assert!(
        e <= tol,
        "{what}: fused and composed differ by {e:.3e} (rel; ∞ = a value is not finite)"
    );
    e
}

/// `Σ_k sum(w_k ⊙ y_k)` with fixed projections, as a scalar on the tape.
fn project(t: &mut Tape, ys: &[Var], seed: u64) -> Var {
    let mut total: Option<Var> = None;
    for (k, &y) in ys.iter().enumerate() {
        let w = t.input(rnd(t.shape(y), -1.0, 1.0, seed + k as u64));
        let p = t.mul(y, w);
        let s = t.sum_all(p);
        total = Some(match total {
            Some(acc) => t.add(acc, s),
            None => s,
        });
    }
    total.expect("at least one output")
}

/// Run `f` on a fresh tape with every input and parameter tracked; returns
/// the output values and the gradients of `project(outputs)`.
fn run<F>(params: &Params, inputs: &[Tensor], f: F) -> (Vec<Tensor>, Vec<Tensor>, Gradients)
where
    F: Fn(&mut Tape, &Params, &[Var]) -> Vec<Var>,
{
    let mut t = Tape::new();
    let vars: Vec<Var> = inputs
        .iter()
        .map(|x| t.input_with_grad(x.clone()))
        .collect();
    let ys = f(&mut t, params, &vars);
    let values = ys.iter().map(|&y| t.value(y).clone()).collect();
    let loss = project(&mut t, &ys, 77);
    let g = t.backward(loss);
    let gi = vars
        .iter()
        .map(|v| {
            g.leaf(*v)
                .cloned()
                .unwrap_or_else(|| Tensor::zeros(t.shape(*v)))
        })
        .collect();
    (values, gi, g)
}

/// Compare fused against composed: outputs, input gradients, parameter gradients.
fn compare<F, G>(what: &str, params: &Params, inputs: &[Tensor], fused: F, composed: G)
where
    F: Fn(&mut Tape, &Params, &[Var]) -> Vec<Var>,
    G: Fn(&mut Tape, &Params, &[Var]) -> Vec<Var>,
{
    compare_tol(what, TOL, params, inputs, fused, composed)
}

/// [`compare`] to `tol`.
fn compare_tol<F, G>(
    what: &str,
    tol: f64,
    params: &Params,
    inputs: &[Tensor],
    fused: F,
    composed: G,
) where
    F: Fn(&mut Tape, &Params, &[Var]) -> Vec<Var>,
    G: Fn(&mut Tape, &Params, &[Var]) -> Vec<Var>,
{
    let (yf, gf, pf) = run(params, inputs, fused);
    let (yc, gc, pc) = run(params, inputs, composed);
    let mut worst = 0.0f64;
    for (k, (a, b)) in yf.iter().zip(&yc).enumerate() {
        worst = worst_of(worst, agree(&format!("{what} output {k}"), a, b, tol));
    }
    for (k, (a, b)) in gf.iter().zip(&gc).enumerate() {
        worst = worst_of(worst, agree(&format!("{what} d input {k}"), a, b, tol));
    }
    for id in params.trainable_ids() {
        let (a, b) = (pf.param(id), pc.param(id));
        let (a, b) = (a.expect("fused grad"), b.expect("composed grad"));
        worst = worst_of(
            worst,
            agree(&format!("{what} d {}", params.name(id)), a, b, tol),
        );
    }
    eprintln!("FUSED {what} worst {worst:.3e}");
}

const B: usize = 2;
const I: usize = 3;
const H: usize = 4;

fn cell_params(gates: usize) -> (Params, [ParamId; 4]) {
    let mut p = Params::new();
    let ids = [
        p.add("cell.w_ih", rnd(&[gates * H, I], -1.0, 1.0, 11)),
        p.add("cell.w_hh", rnd(&[gates * H, H], -1.0, 1.0, 12)),
        p.add("cell.b_ih", rnd(&[gates * H], -1.0, 1.0, 13)),
        p.add("cell.b_hh", rnd(&[gates * H], -1.0, 1.0, 14)),
    ];
    (p, ids)
}

/// x_1..x_3, h_0 (, c_0).
fn unroll_inputs(with_c: bool) -> Vec<Tensor> {
    let mut v: Vec<Tensor> = (0..3).map(|s| rnd(&[B, I], -1.0, 1.0, 20 + s)).collect();
    v.push(rnd(&[B, H], -1.0, 1.0, 30));
    if with_c {
        v.push(rnd(&[B, H], -1.0, 1.0, 31));
    }
    v
}

/// Gate block `k` (of width H) of a `[B, nH]` pre-activation.
fn block(t: &mut Tape, pre: Var, k: usize, blocks: usize) -> Var {
    let w = t.shape(pre)[1] / blocks;
    t.narrow(pre, 1, k * w, w)
}

fn lstm_composed(t: &mut Tape, w: [Var; 4], x: Var, h: Var, c: Var) -> (Var, Var) {
    let gi = t.linear(x, w[0], Some(w[2]));
    let gh = t.linear(h, w[1], Some(w[3]));
    let pre = t.add(gi, gh);
    let (i, f, g, o) = (
        block(t, pre, 0, 4),
        block(t, pre, 1, 4),
        block(t, pre, 2, 4),
        block(t, pre, 3, 4),
    );
    let (i, f, g, o) = (t.sigmoid(i), t.sigmoid(f), t.tanh(g), t.sigmoid(o));
    let fc = t.mul(f, c);
    let ig = t.mul(i, g);
    let c2 = t.add(fc, ig);
    let tc = t.tanh(c2);
    (t.mul(o, tc), c2)
}

fn gru_composed(t: &mut Tape, w: [Var; 4], x: Var, h: Var) -> Var {
    let gi = t.linear(x, w[0], Some(w[2]));
    let gh = t.linear(h, w[1], Some(w[3]));
    let (ir, iz, inn) = (block(t, gi, 0, 3), block(t, gi, 1, 3), block(t, gi, 2, 3));
    let (hr, hz, hn) = (block(t, gh, 0, 3), block(t, gh, 1, 3), block(t, gh, 2, 3));
    let r = t.add(ir, hr);
    let r = t.sigmoid(r);
    let z = t.add(iz, hz);
    let z = t.sigmoid(z);
    let rh = t.mul(r, hn); // reset gate after the recurrent matmul + bias
    let n = t.add(inn, rh);
    let n = t.tanh(n);
    // (1 − z) n + z h = n + z (h − n)
    let d = t.sub(h, n);
    let zd = t.mul(z, d);
    t.add(n, zd)
}

#[test]
fn lstm_cell_matches_composed() {
    let (p, ids) = cell_params(4);
    let unroll = |composed: bool| {
        move |t: &mut Tape, p: &Params, v: &[Var]| {
            let w = ids.map(|id| t.param(p, id));
            let (mut h, mut c) = (v[3], v[4]);
            let mut outs = vec![];
            for &x in &v[..3] {
                (h, c) = if composed {
                    lstm_composed(t, w, x, h, c)
                } else {
                    t.lstm_cell(x, h, c, w.into())
                };
                outs.push(h);
            }
            outs.push(c);
            outs
        }
    };
    compare(
        "lstm_cell",
        &p,
        &unroll_inputs(true),
        unroll(false),
        unroll(true),
    );
}

#[test]
fn lstm_gates_match_composed() {
    let pre = rnd(&[B, 4 * H], -2.0, 2.0, 40);
    let gh = rnd(&[B, 4 * H], -2.0, 2.0, 41);
    let c = rnd(&[B, H], -1.0, 1.0, 42);
    let composed = |t: &mut Tape, v: &[Var], pre: Var| {
        let (i, f, g, o) = (
            block(t, pre, 0, 4),
            block(t, pre, 1, 4),
            block(t, pre, 2, 4),
            block(t, pre, 3, 4),
        );
        let (i, f, g, o) = (t.sigmoid(i), t.sigmoid(f), t.tanh(g), t.sigmoid(o));
        let fc = t.mul(f, v[v.len() - 1]);
        let ig = t.mul(i, g);
        let c2 = t.add(fc, ig);
        let tc = t.tanh(c2);
        vec![t.mul(o, tc), c2]
    };
    compare(
        "lstm_gates",
        &Params::new(),
        &[pre.clone(), c.clone()],
        |t, _, v| {
            let (h, c) = t.lstm_gates(v[0], v[1]);
            vec![h, c]
        },
        |t, _, v| composed(t, v, v[0]),
    );
    compare(
        "lstm_gates_split",
        &Params::new(),
        &[pre, gh, c],
        |t, _, v| {
            let (h, c) = t.lstm_gates_split(v[0], v[1], v[2]);
            vec![h, c]
        },
        |t, _, v| {
            let pre = t.add(v[0], v[1]);
            composed(t, v, pre)
        },
    );
}

#[test]
fn gru_cell_matches_composed() {
    let (p, ids) = cell_params(3);
    let unroll = |composed: bool| {
        move |t: &mut Tape, p: &Params, v: &[Var]| {
            let w = ids.map(|id| t.param(p, id));
            let mut h = v[3];
            let mut outs = vec![];
            for &x in &v[..3] {
                h = if composed {
                    gru_composed(t, w, x, h)
                } else {
                    t.gru_cell(x, h, w.into())
                };
                outs.push(h);
            }
            outs
        }
    };
    compare(
        "gru_cell",
        &p,
        &unroll_inputs(false),
        unroll(false),
        unroll(true),
    );
}

#[test]
fn cross_entropy_matches_log_softmax_and_gather() {
    let z = rnd(&[5, 4], -3.0, 3.0, 50);
    let t = [3, 0, 1, 1, 2];
    let w = [0.5, 2.0, 1.0, 0.0, 1.5];
    for weights in [None, Some(&w[..])] {
        let composed = move |tp: &mut Tape, _: &Params, v: &[Var]| {
            let lp = tp.log_softmax(v[0], 1);
            let picked = tp.gather(lp, 1, &t); // [N, 1]
            let picked = match weights {
                Some(w) => {
                    let wv = tp.input(Tensor::from_vec(&[5, 1], w.to_vec()));
                    tp.mul(picked, wv)
                }
                None => picked,
            };
            let m = tp.mean_all(picked);
            vec![tp.neg(m)]
        };
        let name = if weights.is_some() {
            "cross_entropy weighted"
        } else {
            "cross_entropy"
        };
        compare(
            name,
            &Params::new(),
            std::slice::from_ref(&z),
            move |tp, _, v| vec![tp.cross_entropy(v[0], &t, weights)],
            composed,
        );
    }
}

/// Soft Gumbel sample from primitives: `softmax((logits + G) / tau)`.
fn gumbel_soft_composed(t: &mut Tape, logits: Var, noise: &Tensor, tau: Var) -> Var {
    let g = t.input(noise.clone());
    let y = t.add(logits, g);
    let z = t.broadcast_div(y, tau);
    t.softmax(z, 1)
}

#[test]
fn gumbel_st_matches_composed_soft_path() {
    let (n, c) = (4, 6);
    let logits = rnd(&[n, c], -2.0, 2.0, 60);
    let noise = gumbel_noise(&[n, c], &mut ChaCha8Rng::seed_from_u64(61));
    let tau = rnd(&[n, 1], 0.3, 1.5, 62);
    let inputs = [logits, tau];
    // Soft op: forward and backward against the composed soft sample.
    compare(
        "gumbel_softmax",
        &Params::new(),
        &inputs,
        |t, _, v| vec![t.gumbel_softmax(v[0], &noise, v[1])],
        |t, _, v| vec![gumbel_soft_composed(t, v[0], &noise, v[1])],
    );
    // Straight-through: forward is the one-hot of the composed soft sample's
    // argmax, backward is the composed soft sample's.
    let (yf, gf, _) = run(&Params::new(), &inputs, |t, _, v| {
        vec![t.gumbel_softmax_st(v[0], &noise, v[1])]
    });
    let (yc, gc, _) = run(&Params::new(), &inputs, |t, _, v| {
        let s = gumbel_soft_composed(t, v[0], &noise, v[1]);
        let hard = t.argmax_one_hot(s);
        vec![s, hard]
    });
    assert_eq!(yf[0], yc[1], "ST forward is not onehot(argmax(soft))");
    // The composed run projects [soft, hard] but `hard` carries no gradient, and
    // the ST run projects its one output with the weights the soft one got.
    agree("gumbel_softmax_st d logits", &gf[0], &gc[0], TOL);
    agree("gumbel_softmax_st d tau", &gf[1], &gc[1], TOL);
}

/// The whole-sequence LSTM (`lstm_seq`, BPTT inside one node) against the
/// composed per-step cell, over 4 steps of B = 3 with resets (keep = 0) at
/// two rows: every h_t, the final (h, c), and all gradients. H = 12 covers
/// one full SIMD vector and a tail.
#[test]
fn lstm_seq_matches_composed_steps_with_resets() {
    lstm_seq_case("lstm_seq", 3, 5, 12, 4, TOL);
}

/// At B = 8, H = 128 the step GEMMs are big enough to be cut into per-thread
/// pieces (with 2 rayon threads), so that path is checked end to end too.
#[test]
fn lstm_seq_matches_composed_at_a_split_size() {
    lstm_seq_case("lstm_seq split", 8, 16, 128, 4, TOL);
}

/// At B = 64, T = 8, H = 128 the recurrent weight gradient (4H·T·B·H = 2^25
/// multiply-adds) runs on our GEMM kernel where the CPU has AVX-512, which
/// reads dpre transposed in place. Its sums run over T·B = 512 rows (32× the
/// other cases), so float rounding alone reaches ~1e-5: the bound is 3e-5.
#[test]
fn lstm_seq_matches_composed_at_a_kernel_size() {
    const { assert!(tensor::matmul::SGEMM_MIN <= 4 * 128 * 8 * 64 * 128) };
    lstm_seq_case("lstm_seq kernel", 64, 16, 128, 8, 3e-5);
}

fn lstm_seq_case(what: &str, b: usize, i: usize, h: usize, steps: usize, tol: f64) {
    let mut p = Params::new();
    let ids = [
        p.add("seq.w_ih", rnd(&[4 * h, i], -0.6, 0.6, 61)),
        p.add("seq.w_hh", rnd(&[4 * h, h], -0.6, 0.6, 62)),
        p.add("seq.b_ih", rnd(&[4 * h], -0.6, 0.6, 63)),
        p.add("seq.b_hh", rnd(&[4 * h], -0.6, 0.6, 64)),
    ];
    let inputs = vec![
        rnd(&[steps * b, i], -1.0, 1.0, 65),
        rnd(&[b, h], -1.0, 1.0, 66),
        rnd(&[b, h], -1.0, 1.0, 67),
    ];
    let mut keep = vec![1.0f32; steps * b];
    keep[b + 1] = 0.0; // row 1 resets before step 1
    keep[(steps - 1) * b] = 0.0; // row 0 resets before the last step
    let keep2 = keep.clone();
    let fused = move |t: &mut Tape, p: &Params, v: &[Var]| {
        let [wi, wh, bi, bh] = ids.map(|id| t.param(p, id));
        let gi = t.linear(v[0], wi, Some(bi));
        let (hs, h_t, c_t) = t.lstm_seq(gi, wh, Some(bh), v[1], v[2], Some(&keep));
        vec![hs, h_t, c_t]
    };
    let composed = move |t: &mut Tape, p: &Params, v: &[Var]| {
        let w = ids.map(|id| t.param(p, id));
        let (mut hh, mut c) = (v[1], v[2]);
        let mut hs = vec![];
        for s in 0..steps {
            let mut k = t.alloc(&[b, 1]);
            k.data_mut().copy_from_slice(&keep2[s * b..(s + 1) * b]);
            let k = t.input(k);
            hh = t.broadcast_mul(hh, k);
            c = t.broadcast_mul(c, k);
            let x = t.narrow(v[0], 0, s * b, b);
            (hh, c) = lstm_composed(t, w, x, hh, c);
            hs.push(hh);
        }
        let all = t.concat(&hs, 0);
        vec![all, hh, c]
    };
    compare_tol(what, tol, &p, &inputs, fused, composed);
}

/// The whole-sequence GRU (`gru_seq`) against the composed per-step cell.
#[test]
fn gru_seq_matches_composed_steps() {
    let (b, i, h, steps) = (3, 5, 12, 4);
    let mut p = Params::new();
    let ids = [
        p.add("seq.w_ih", rnd(&[3 * h, i], -0.6, 0.6, 71)),
        p.add("seq.w_hh", rnd(&[3 * h, h], -0.6, 0.6, 72)),
        p.add("seq.b_ih", rnd(&[3 * h], -0.6, 0.6, 73)),
        p.add("seq.b_hh", rnd(&[3 * h], -0.6, 0.6, 74)),
    ];
    let inputs = vec![
        rnd(&[steps * b, i], -1.0, 1.0, 75),
        rnd(&[b, h], -1.0, 1.0, 76),
    ];
    let fused = move |t: &mut Tape, p: &Params, v: &[Var]| {
        let [wi, wh, bi, bh] = ids.map(|id| t.param(p, id));
        let gi = t.linear(v[0], wi, Some(bi));
        let (hs, h_t) = t.gru_seq(gi, wh, Some(bh), v[1]);
        vec![hs, h_t]
    };
    let composed = move |t: &mut Tape, p: &Params, v: &[Var]| {
        let w = ids.map(|id| t.param(p, id));
        let mut hh = v[1];
        let mut hs = vec![];
        for s in 0..steps {
            let x = t.narrow(v[0], 0, s * b, b);
            hh = gru_composed(t, w, x, hh);
            hs.push(hh);
        }
        let all = t.concat(&hs, 0);
        vec![all, hh]
    };
    compare("gru_seq", &p, &inputs, fused, composed);
}
