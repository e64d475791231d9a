//! Referential-game benches with the ids of `../shared/peers/torch_peer.py`:
//! `speaker/fwd_bwd/32` (32 targets → STGS one-hots, loss ⟨onehots, G1⟩ +
//! ⟨logits, G2⟩), `listener/fwd_bwd/32x32` (32 games × 32 stimuli, impatient
//! hinge, gradients to parameters and message) and `rg_update/32x32` (speaker,
//! listener, hinge, 1e-5 lazy and co-occurrence, backward, Adam), all at
//! paper sizes in train mode; `rg_update_batch/32x32` is that update with
//! `rg.candidates = "batch"` (the listener encodes the batch's 32 copies and
//! scores every message against all 32: `Listener::forward_shared`).
//!
//! Run: `cargo bench --bench rg` (2 threads by default). `ETHER_BENCH_ITERS=N`
//! times N calls of each `rg_update*` id instead (`common::timed_iters`).

#[macro_use]
mod common;

use autodiff::{Tape, Tensor};
use criterion::{criterion_group, Criterion};
use ether::env::tokenizer::{GOAL_LEN, VOCAB};
use ether::rg::speaker::one_hot_ids;
use ether::rg::{losses, CoMode, MessageMode, RgConfig, RgModel, Speaker};
use nn::Mode;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::time::Duration;

const GAMES: usize = 32;
const K1: usize = 32;

fn rng(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed)
}

fn obs(n: usize, seed: u64) -> Tensor {
    Tensor::uniform(&[n, 12, 56, 56], 0.0, 1.0, &mut rng(seed))
}

fn model(co: CoMode) -> RgModel {
    let cfg = RgConfig {
        cooccurrence: co,
        ..RgConfig::default()
    };
    RgModel::new(&cfg, 12, 56, [32, 32, 64], &mut rng(0))
}

fn benches(c: &mut Criterion) {
    let m = model(CoMode::Off);
    let x = obs(GAMES, 1);
    let g1 = Tensor::normal(&[GAMES, GOAL_LEN, VOCAB], 0.0, 1.0, &mut rng(2));
    let g2 = Tensor::normal(&[GAMES, VOCAB], 0.0, 1.0, &mut rng(3));
    let mut r = rng(4);
    c.bench_function("speaker/fwd_bwd/32", |b| {
        b.iter(|| {
            let mut t = Tape::new();
            let noise = Speaker::draw_noise(GAMES, &mut r);
            let xv = t.input(x.clone());
            let out = m.speaker.forward(
                &mut t,
                &m.params,
                &m.encoder,
                xv,
                Mode::Train,
                MessageMode::Stgs(&noise),
                None,
                &mut r,
            );
            let w1 = t.input(g1.clone());
            let a = t.mul(out.message, w1);
            let mut loss = t.sum_all(a);
            for z in &out.logits {
                let w2 = t.input(g2.clone());
                let p = t.mul(*z, w2);
                let s = t.sum_all(p);
                loss = t.add(loss, s);
            }
            t.backward(loss)
        })
    });

    let stimuli = obs(GAMES * K1, 5);
    let ids: Vec<[u32; GOAL_LEN]> = (0..GAMES)
        .map(|_| std::array::from_fn(|_| r.random_range(0..VOCAB as u32)))
        .collect();
    let msg = one_hot_ids(&ids);
    let target: Vec<usize> = (0..GAMES).map(|_| r.random_range(0..K1)).collect();
    c.bench_function("listener/fwd_bwd/32x32", |b| {
        b.iter(|| {
            let mut t = Tape::new();
            let mv = t.input_with_grad(msg.clone());
            let sv = t.input(stimuli.clone());
            let s = m.listener.forward(&mut t, &m.params, mv, sv, Mode::Train);
            let l = losses::impatient_hinge(&mut t, s, &target);
            t.backward(l)
        })
    });

    let goals: Vec<[u32; GOAL_LEN]> = (0..GAMES)
        .map(|_| std::array::from_fn(|_| r.random_range(0..VOCAB as u32)))
        .collect();
    let copies = obs(GAMES, 6);
    let own: Vec<usize> = (0..GAMES).collect();
    for (id, shared) in [("rg_update/32x32", false), ("rg_update_batch/32x32", true)] {
        rg_update(
            c, id, shared, &x, &stimuli, &target, &copies, &own, &goals, &mut r,
        );
    }
    common::bf16(|| {
        rg_update(
            c,
            "rg_update_bf16/32x32",
            false,
            &x,
            &stimuli,
            &target,
            &copies,
            &own,
            &goals,
            &mut r,
        )
    });
}

/// One RG update (speaker, listener, losses, backward, Adam) per iteration
/// on a fresh model (packed for the precision in force).
#[allow(clippy::too_many_arguments)]
fn rg_update(
    c: &mut Criterion,
    id: &str,
    shared: bool,
    x: &Tensor,
    stimuli: &Tensor,
    target: &[usize],
    copies: &Tensor,
    own: &[usize],
    goals: &[[u32; GOAL_LEN]],
    r: &mut ChaCha8Rng,
) {
    let mut mu = model(CoMode::Dual);
    let mut step = || {
        let mut t = Tape::new();
        let noise = Speaker::draw_noise(GAMES, &mut *r);
        let xv = t.input(x.clone());
        let out = mu.speaker.forward(
            &mut t,
            &mu.params,
            &mu.encoder,
            xv,
            Mode::Train,
            MessageMode::Stgs(&noise),
            None,
            &mut *r,
        );
        let (s, label) = if shared {
            let sv = t.input(copies.clone());
            let s =
                mu.listener
                    .forward_shared(&mut t, &mu.params, None, out.message, sv, Mode::Train);
            (s, own)
        } else {
            let sv = t.input(stimuli.clone());
            let s = mu
                .listener
                .forward(&mut t, &mu.params, out.message, sv, Mode::Train);
            (s, target)
        };
        let h = losses::impatient_hinge(&mut t, s, label);
        let lazy = losses::lazy_loss(&mut t, &out.probs);
        let lazy = t.scale(lazy, 1e-5);
        let (tg, mk) = losses::cooccurrence_targets(goals, CoMode::Dual, 0.2, &mut *r);
        let co = losses::cooccurrence_loss(&mut t, out.cos.expect("prior on"), tg, mk, 100.0);
        let a = t.add(h, lazy);
        let loss = t.add(a, co);
        let grads = t.backward(loss);
        mu.adam.step(&mut mu.params, &grads);
    };
    if let Some(n) = common::iters_from_env() {
        common::timed_iters(id, n, step);
        return;
    }
    c.bench_function(id, |b| b.iter(&mut step));
}

criterion_group! {
    name = rg_benches;
    config = Criterion::default().sample_size(10).measurement_time(Duration::from_secs(10));
    targets = benches
}
bench_main!(rg_benches);
