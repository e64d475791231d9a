//! Module-level gradient checks by a directional derivative (one random
//! direction over every input and parameter at once): an LSTM unrolled over
//! 5 steps, and the shared observation encoder of spec §4.1
//! (3 × conv 3×3/2 pad 1 no bias → BN2d → ReLU on [2, 12, 56, 56]).

use autodiff::gradcheck::{check_directional, CheckOptions};
use autodiff::{Params, Tape, Tensor, Var};
use nn::{
    BatchNorm, BatchNormConfig, Conv2d, Conv2dConfig, Init, Lstm, LstmState, Mode, RnnConfig,
};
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
        let opts = CheckOptions {
            seed,
            ..CheckOptions::default()
        };
        check_directional(&p, &inputs, f, &opts)
            .assert_ok(&format!("Lstm module 5 steps seed {seed}"));
    }
}

#[test]
fn shared_encoder_directional() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let mut p = Params::new();
    let chans = [12, 32, 32, 64];
    let layers: Vec<(Conv2d, BatchNorm)> = (0..3)
        .map(|i| {
            let cfg = Conv2dConfig::new(chans[i], chans[i + 1], 3)
                .stride(2)
                .padding(1)
                .no_bias()
                .with_init(Init::kaiming_relu());
            let conv = Conv2d::new(&cfg, &mut p, &format!("enc.conv{i}"), &mut rng);
            let bn = BatchNorm::new(
                &BatchNormConfig::new(chans[i + 1]),
                &mut p,
                &format!("enc.bn{i}"),
            );
            (conv, bn)
        })
        .collect();
    let f = |tape: &mut Tape, p: &Params, v: &[Var]| {
        let mut h = v[0];
        for (conv, bn) in &layers {
            let c = conv.forward(tape, p, h);
            h = bn.forward_relu(tape, p, c, Mode::Train);
        }
        h
    };
    let x = rnd(&[2, 12, 56, 56], 6);
    let mut tape = Tape::no_grad();
    let xv = tape.input(x.clone());
    let out = f(&mut tape, &p, &[xv]);
    assert_eq!(tape.shape(out), &[2, 64, 7, 7]);
    check_directional(&p, &[x], f, &CheckOptions::default())
        .assert_ok("Encoder module [2,12,56,56]");
}
