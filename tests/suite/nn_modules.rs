//! Module-level gradient checks by a directional derivative (one random
//! direction over every input and parameter at once) through the `nn`
//! recurrent layers: an LSTM unrolled over 5 steps, and the goal encoder's
//! GRU over 10 positions (spec §4.2). The shared conv encoder's module check
//! is in `gradcheck_modules.rs`.

use autodiff::gradcheck::{check_directional, CheckOptions};
use autodiff::{Params, Tape, Tensor, Var};
use nn::{Embedding, EmbeddingConfig, Gru, Lstm, LstmState, RnnConfig};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

fn rnd(shape: &[usize], seed: u64) -> Tensor {
    Tensor::uniform(shape, -1.0, 1.0, &mut ChaCha8Rng::seed_from_u64(seed))
}

#[test]
fn lstm_over_5_steps_directional() {
    let mut p = Params::new();
    let lstm = Lstm::new(
        &RnnConfig::new(6, 8),
        &mut p,
        "core.lstm",
        &mut ChaCha8Rng::seed_from_u64(1),
    );
    let (b, t, h) = (3, 5, 8);
    let inputs = [rnd(&[b, t, 6], 2), rnd(&[b, h], 3), rnd(&[b, h], 4)];
    let f = |tape: &mut Tape, p: &Params, v: &[Var]| {
        let (all, last) = lstm.forward(tape, p, v[0], Some(LstmState { h: v[1], c: v[2] }));
        let a = tape.reshape(all, &[b * t * h]);
        let c = tape.reshape(last.c, &[b * h]);
        tape.concat(&[a, c], 0)
    };
    for seed in [1u64, 2, 3] {
        // Five f32 steps: the direction on the initial c (input 2) reaches
        // the output damped by the forget gates; measured 2.3e-3.
        let opts = CheckOptions {
            seed,
            tol: 5e-3,
            ..CheckOptions::default()
        };
        check_directional(&p, &inputs, f, &opts)
            .assert_ok(&format!("Lstm module 5 steps seed {seed}"));
    }
}

#[test]
fn goal_gru_over_10_positions_directional() {
    // embed (row 0 fixed at zero) → GRU over all 10 positions → last output.
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let mut p = Params::new();
    let emb = Embedding::new(
        &EmbeddingConfig::new(9, 4).padding_idx(0),
        &mut p,
        "goal.embed",
        &mut rng,
    );
    let gru = Gru::new(&RnnConfig::new(4, 6), &mut p, "goal.gru", &mut rng);
    let ids: Vec<usize> = (0..20).map(|k| (k * 5 + 3) % 9).collect();
    let f = |tape: &mut Tape, p: &Params, _: &[Var]| {
        let e = emb.forward(tape, p, &ids);
        let x = tape.reshape(e, &[2, 10, 4]);
        gru.forward(tape, p, x, None).1
    };
    check_directional(&p, &[], f, &CheckOptions::default()).assert_ok("Gru module 10 steps");
}
