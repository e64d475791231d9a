//! Gradient checks of the recurrent family: LSTM and GRU cells over a 3-step
//! unroll (every weight, bias, input and initial state), and the bare gate ops.

use autodiff::gradcheck::{check, CheckOptions};
use autodiff::{ParamId, Params, Tape, Tensor, Var};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

const B: usize = 2;
const I: usize = 3;
const H: usize = 4;
const STEPS: usize = 3;

fn rnd(shape: &[usize], seed: u64) -> Tensor {
    Tensor::uniform(shape, -1.0, 1.0, &mut ChaCha8Rng::seed_from_u64(seed))
}

/// Cell weights in PyTorch layout for `gates` gate blocks.
fn cell_params(gates: usize) -> (Params, [ParamId; 4]) {
    let mut p = Params::new();
    let ids = [
        p.add("cell.w_ih", rnd(&[gates * H, I], 11)),
        p.add("cell.w_hh", rnd(&[gates * H, H], 12)),
        p.add("cell.b_ih", rnd(&[gates * H], 13)),
        p.add("cell.b_hh", rnd(&[gates * H], 14)),
    ];
    (p, ids)
}

/// Inputs of the unroll: x_1..x_3, h_0 (and c_0 for the LSTM).
fn unroll_inputs(with_c: bool) -> Vec<Tensor> {
    let mut v: Vec<Tensor> = (0..STEPS).map(|s| rnd(&[B, I], 20 + s as u64)).collect();
    v.push(rnd(&[B, H], 30));
    if with_c {
        v.push(rnd(&[B, H], 31));
    }
    v
}

fn lstm_unroll(t: &mut Tape, p: &Params, ids: [ParamId; 4], v: &[Var]) -> (Var, Var) {
    let [wi, wh, bi, bh] = ids.map(|id| t.param(p, id));
    let (mut h, mut c) = (v[STEPS], v[STEPS + 1]);
    for &x in &v[..STEPS] {
        (h, c) = t.lstm_cell(x, h, c, [wi, wh, bi, bh].into());
    }
    (h, c)
}

/// Unrolled gates in f32: the small recurrent gradients' numeric slopes
/// carry ~1 % rounding noise. Measured worst at the default step 1e-2:
/// 2.3e-2 (lstm_cell, gru_cell unroll); at 3e-2 (no kinks in the gates):
/// 1.0e-2 (gru_cell unroll), the rest ≤ 8.5e-3. Still 5× below a 5 % error.
fn rnn_opts() -> CheckOptions {
    CheckOptions {
        eps: 3e-2,
        tol: 3e-2,
        ..CheckOptions::default()
    }
}

#[test]
fn lstm_cell_three_step_unroll() {
    let (p, ids) = cell_params(4);
    let inputs = unroll_inputs(true);
    // Check both outputs: h_3 reaches c through tanh(c'), c_3 directly.
    let f = |t: &mut Tape, p: &Params, v: &[Var]| lstm_unroll(t, p, ids, v).0;
    check(&p, &inputs, f, &rnn_opts()).assert_ok("lstm_cell unroll h");
    let f = |t: &mut Tape, p: &Params, v: &[Var]| lstm_unroll(t, p, ids, v).1;
    check(&p, &inputs, f, &rnn_opts()).assert_ok("lstm_cell unroll c");
}

#[test]
fn gru_cell_three_step_unroll() {
    let (p, ids) = cell_params(3);
    let inputs = unroll_inputs(false);
    let f = |t: &mut Tape, p: &Params, v: &[Var]| {
        let [wi, wh, bi, bh] = ids.map(|id| t.param(p, id));
        let mut h = v[STEPS];
        for &x in &v[..STEPS] {
            h = t.gru_cell(x, h, [wi, wh, bi, bh].into());
        }
        h
    };
    check(&p, &inputs, f, &rnn_opts()).assert_ok("gru_cell unroll");
}

#[test]
fn lstm_gates_single_and_split_preactivations() {
    let pre = Tensor::uniform(&[B, 4 * H], -2.0, 2.0, &mut ChaCha8Rng::seed_from_u64(40));
    let c = rnd(&[B, H], 41);
    for out in [0, 1] {
        let f = move |t: &mut Tape, _: &Params, v: &[Var]| {
            let (h, c) = t.lstm_gates(v[0], v[1]);
            [h, c][out]
        };
        check(&Params::new(), &[pre.clone(), c.clone()], f, &rnn_opts())
            .assert_ok(&format!("lstm_gates {}", ["h", "c"][out]));
        let gh = rnd(&[B, 4 * H], 42);
        let f = move |t: &mut Tape, _: &Params, v: &[Var]| {
            let (h, c) = t.lstm_gates_split(v[0], v[1], v[2]);
            [h, c][out]
        };
        check(
            &Params::new(),
            &[pre.clone(), gh, c.clone()],
            f,
            &rnn_opts(),
        )
        .assert_ok(&format!("lstm_gates_split {}", ["h", "c"][out]));
    }
}

#[test]
fn gru_gates_all_inputs() {
    let gi = Tensor::uniform(&[B, 3 * H], -2.0, 2.0, &mut ChaCha8Rng::seed_from_u64(50));
    let gh = Tensor::uniform(&[B, 3 * H], -2.0, 2.0, &mut ChaCha8Rng::seed_from_u64(51));
    let h = rnd(&[B, H], 52);
    let f = |t: &mut Tape, _: &Params, v: &[Var]| t.gru_gates(v[0], v[1], v[2]);
    check(&Params::new(), &[gi, gh, h], f, &rnn_opts()).assert_ok("gru_gates");
}

/// `lstm_seq` over 3 steps with a reset of row 1 before step 2: every
/// weight, bias, input and initial state, through all hidden states and
/// (separately) the final cell state.
#[test]
fn lstm_seq_three_steps_with_a_reset() {
    let (p, ids) = cell_params(4);
    let inputs = vec![rnd(&[STEPS * B, I], 60), rnd(&[B, H], 61), rnd(&[B, H], 62)];
    let mut keep = vec![1.0f32; STEPS * B];
    keep[2 * B + 1] = 0.0;
    for out in [0, 2] {
        let keep = keep.clone();
        let f = move |t: &mut Tape, p: &Params, v: &[Var]| {
            let [wi, wh, bi, bh] = ids.map(|id| t.param(p, id));
            let gi = t.linear(v[0], wi, Some(bi));
            let (hs, h_t, c_t) = t.lstm_seq(gi, wh, Some(bh), v[1], v[2], Some(&keep));
            [hs, h_t, c_t][out]
        };
        check(&p, &inputs, f, &rnn_opts())
            .assert_ok(&format!("lstm_seq {}", ["hs", "h_T", "c_T"][out]));
    }
}

/// `gru_seq` over 3 steps: every weight, bias, input and the initial state.
#[test]
fn gru_seq_three_steps() {
    let (p, ids) = cell_params(3);
    let inputs = vec![rnd(&[STEPS * B, I], 70), rnd(&[B, H], 71)];
    let f = move |t: &mut Tape, p: &Params, v: &[Var]| {
        let [wi, wh, bi, bh] = ids.map(|id| t.param(p, id));
        let gi = t.linear(v[0], wi, Some(bi));
        t.gru_seq(gi, wh, Some(bh), v[1]).0
    };
    check(&p, &inputs, f, &rnn_opts()).assert_ok("gru_seq hs");
}

#[test]
#[should_panic(expected = "lstm_cell: shapes do not fit")]
fn lstm_cell_names_every_shape_on_mismatch() {
    let (p, ids) = cell_params(3); // GRU-sized weights for an LSTM
    let mut t = Tape::new();
    let x = t.input(Tensor::zeros(&[B, I]));
    let h = t.input(Tensor::zeros(&[B, H]));
    let c = t.input(Tensor::zeros(&[B, H]));
    let [wi, wh, bi, bh] = ids.map(|id| t.param(&p, id));
    t.lstm_cell(x, h, c, [wi, wh, bi, bh].into());
}
