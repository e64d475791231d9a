//! R2D2 end-to-end benches at the paper's shapes (`configs/r2d2.toml`), with
//! the ids of `../shared/peers/torch_peer.py`:
//!
//! - `r2d2_update/64x20`: one full [`Learner::update`] on 64 sequences × 20
//!   steps (burn-in 10 without gradient for online and target, 35 distinct
//!   goals, 3-step double-Q loss, backward, clip 0.5, Adam, Polyak τ = 4e-4,
//!   BatchNorm in train mode). After the bench the medians of the update's
//!   phases ([`ether::r2d2::learner::UpdatePhases`]) are printed beside the
//!   peer's names (`torch_peer.py --only r2d2_update` prints its own).
//! - `acting/step/32`: one acting step of 32 actors ([`AgentNet::act`]: obs
//!   `[32,12,56,56]`, cached goal embeddings `[32,256]`, no gradient, BN in
//!   train mode with its running statistics folded, as the training loop does).
//!
//! The batch is built like the peer's: random frames, one goal per sequence
//! (the first 35 sequences hold the 35 goals, the rest draw among them), a new
//! goal after each episode end (p = 1/15 per step), stored states N(0, 0.1²).
//!
//! - `r2d2_update_bf16/64x20`, `acting_bf16/step/32`: the same under
//!   `precision=bf16` (`common::bf16`: bf16 operands, f32 accumulation).
//!
//! Run: `cargo bench --bench r2d2` (phases only: `cargo bench --bench r2d2 --
//! r2d2_update`). A/B on a busy host: `ETHER_BENCH_ITERS=N` skips criterion
//! and times N updates (20·N acting steps) of every id in one process, wall
//! and CPU time per call (`common::timed_iters`; `ETHER_BENCH_ONLY=S` keeps
//! the ids containing S).

#[macro_use]
mod common;

use common::rng;
use criterion::{criterion_group, BenchmarkId, Criterion};
use ether::config::Config;
use ether::r2d2::learner::{Learner, UpdatePhases};
use ether::r2d2::network::{ActInputs, AgentNet, GOAL_LEN, N_ACTIONS};
use ether::r2d2::replay::{Replay, SampledBatch, Sequence, Transition};
use nn::Mode;
use rand::Rng;
use std::collections::HashSet;
use std::time::Duration;

const IN_CHANNELS: usize = 12;
const GOALS: usize = 35;

fn paper_config() -> Config {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/configs/r2d2.toml");
    Config::load(Some(std::path::Path::new(path)), &[]).expect("configs/r2d2.toml loads")
}

/// `n` distinct goals: 3–6 word ids in 2..47, then EoS (0) padding.
fn distinct_goals<R: Rng>(n: usize, r: &mut R) -> Vec<[u8; GOAL_LEN]> {
    let mut seen = HashSet::new();
    let mut out = Vec::new();
    while out.len() < n {
        let mut g = [0u8; GOAL_LEN];
        for w in g.iter_mut().take(r.random_range(3..7)) {
            *w = r.random_range(2..47);
        }
        if seen.insert(g) {
            out.push(g);
        }
    }
    out
}

/// A replay holding exactly the `b` sequences of one batch, and that batch.
fn paper_batch(cfg: &Config, hidden: usize) -> (Replay, SampledBatch) {
    let (b, len) = (cfg.r2d2.batch_size, cfg.r2d2.unroll);
    let obs_len = IN_CHANNELS * cfg.env.obs_size * cfg.env.obs_size;
    let mut r = rng(20);
    let goals = distinct_goals(GOALS, &mut r);
    let mut seqs: Vec<Vec<Transition>> = vec![Vec::with_capacity(len); b];
    for (s, steps) in seqs.iter_mut().enumerate() {
        let mut goal = if s < GOALS {
            s
        } else {
            r.random_range(0..GOALS)
        };
        for _ in 0..len {
            let done = r.random::<f64>() < 1.0 / 15.0;
            steps.push(Transition {
                obs: (0..obs_len).map(|_| r.random::<u8>()).collect(),
                goal: goals[goal],
                prev_action: r.random_range(0..N_ACTIONS as u8),
                prev_reward: if r.random::<f64>() < 0.05 { 1.0 } else { 0.0 },
                action: r.random_range(0..N_ACTIONS as u8),
                reward: if r.random::<f64>() < 0.05 {
                    r.random()
                } else {
                    -1.0
                },
                done,
                state_h: (0..hidden).map(|_| r.random_range(-0.1..0.1)).collect(),
                state_c: (0..hidden).map(|_| r.random_range(-0.1..0.1)).collect(),
            });
            if done {
                goal = r.random_range(0..GOALS);
            }
        }
    }
    let mut replay = Replay::new(b, cfg.r2d2.is_exponent, cfg.r2d2.is_weights);
    let slots = seqs
        .into_iter()
        .map(|steps| replay.push(Sequence { steps }))
        .collect();
    let weights = (0..b)
        .map(|_| (b as f32 * r.random::<f32>().max(1e-3)).powf(-cfg.r2d2.is_exponent as f32))
        .collect();
    (replay, SampledBatch { slots, weights })
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    if v.is_empty() {
        f64::NAN
    } else {
        v[v.len() / 2]
    }
}

fn r2d2_update_in(c: &mut Criterion, group: &str) {
    let cfg = paper_config();
    let mut p = autodiff::Params::new();
    let net = AgentNet::new(
        &cfg.net,
        IN_CHANNELS,
        cfg.env.obs_size,
        &mut p,
        "r2d2",
        &mut rng(21),
    );
    let (mut replay, batch) = paper_batch(&cfg, cfg.net.lstm_hidden);
    let mut learner = Learner::new(net, p, &cfg.r2d2);
    let mut phases: Vec<UpdatePhases> = Vec::new();
    let id = format!("{group}/{}x{}", cfg.r2d2.batch_size, cfg.r2d2.unroll);
    if let Some(n) = common::iters_from_env() {
        common::timed_iters(&id, n, || {
            learner.update(&mut replay, &batch);
            phases.push(learner.phases);
        });
        print_phases(group, phases.get(1..).unwrap_or(&[]));
        return;
    }
    let mut g = c.benchmark_group(group);
    g.sample_size(10)
        .warm_up_time(Duration::from_secs(3))
        .measurement_time(Duration::from_secs(15));
    let param = format!("{}x{}", cfg.r2d2.batch_size, cfg.r2d2.unroll);
    g.bench_function(BenchmarkId::from_parameter(param), |bench| {
        bench.iter(|| {
            let s = learner.update(&mut replay, &batch);
            phases.push(learner.phases);
            s
        })
    });
    g.finish();
    print_phases(group, &phases);
}

/// The medians of the update's phases, beside the peer's names.
fn print_phases(group: &str, phases: &[UpdatePhases]) {
    if !phases.is_empty() {
        let names = UpdatePhases::default().named();
        let meds: Vec<String> = (0..names.len())
            .map(|i| {
                let v = median(phases.iter().map(|ph| ph.named()[i].1).collect());
                format!("{} {v:.1}", names[i].0)
            })
            .collect();
        let total = median(phases.iter().map(UpdatePhases::total).collect());
        eprintln!(
            "{group} phases (median ms over {} updates): {}; sum {total:.1}",
            phases.len(),
            meds.join(", ")
        );
    }
}

fn acting_in(c: &mut Criterion, group: &str) {
    let cfg = paper_config();
    let n = cfg.env.num_actors;
    let s = cfg.env.obs_size;
    let mut p = autodiff::Params::new();
    let net = AgentNet::new(&cfg.net, IN_CHANNELS, s, &mut p, "r2d2", &mut rng(30));
    let obs = std::sync::Arc::new(common::uniform(&net.obs_shape(n), 31));
    let e = common::normal(&[n, cfg.net.goal_out], 32);
    let mut r = rng(33);
    let prev_a: Vec<usize> = (0..n).map(|_| r.random_range(0..N_ACTIONS)).collect();
    let prev_r = vec![0.0f32; n];
    let h = autodiff::Tensor::zeros(&[n, cfg.net.lstm_hidden]);
    let cs = autodiff::Tensor::zeros(&[n, cfg.net.lstm_hidden]);
    let mut tape = autodiff::Tape::no_grad();
    let mut step = || {
        let inputs = ActInputs {
            obs: &obs,
            goal_enc: &e,
            prev_actions: &prev_a,
            prev_rewards: &prev_r,
        };
        let out = net.act(&mut tape, &p, inputs, (&h, &cs), Mode::Train);
        AgentNet::fold_bn(&mut p, &tape);
        tape.clear();
        out
    };
    if let Some(k) = common::iters_from_env() {
        common::timed_iters(&format!("{group}/step/{n}"), k * 20, || {
            step();
        });
        return;
    }
    let mut g = c.benchmark_group(group);
    g.sample_size(20).measurement_time(Duration::from_secs(5));
    g.bench_function(BenchmarkId::new("step", n), |bench| bench.iter(&mut step));
    g.finish();
}

fn r2d2_update(c: &mut Criterion) {
    r2d2_update_in(c, "r2d2_update");
    common::bf16(|| r2d2_update_in(c, "r2d2_update_bf16"));
}

fn acting(c: &mut Criterion) {
    acting_in(c, "acting");
    common::bf16(|| acting_in(c, "acting_bf16"));
}

criterion_group!(benches, r2d2_update, acting);
bench_main!(benches);
