//! Recurrent benches: the 1024-unit LSTM core (sequence forward, forward +
//! backward, one acting step) and the GRU goal encoder, with the ids of
//! `../shared/peers/torch_peer.py`.
//!
//! The sequence forms do the input projection for all steps as one GEMM, then
//! the whole recurrence in one sequence node (`Tape::lstm_seq` /
//! `Tape::gru_seq`: one recurrent GEMM and one fused SIMD gate pass per step,
//! BPTT with ∂W_hh as one GEMM), the structure R2D2's unroll uses.
//!
//! Run: `cargo bench --bench rnn`.

#[macro_use]
mod common;

use autodiff::{ParamId, Params, Tape, Var};
use common::*;
use criterion::{criterion_group, BenchmarkId, Criterion, Throughput};
use std::time::Duration;

fn gflop(x: f64) -> Throughput {
    Throughput::Elements((x * 1e9) as u64)
}

struct LstmP {
    w_ih: ParamId,
    w_hh: ParamId,
    bias: ParamId,
}

fn lstm_params(p: &mut Params, i: usize, h: usize) -> LstmP {
    let k = 1.0 / (h as f32).sqrt();
    LstmP {
        w_ih: p.add(
            "w_ih",
            autodiff::Tensor::uniform(&[4 * h, i], -k, k, &mut rng(1)),
        ),
        w_hh: p.add(
            "w_hh",
            autodiff::Tensor::uniform(&[4 * h, h], -k, k, &mut rng(2)),
        ),
        bias: p.add("b", autodiff::Tensor::uniform(&[4 * h], -k, k, &mut rng(3))),
    }
}

/// Unroll from (h0, c0) over x [T·B, I] (time-major rows); returns all
/// hidden states [T·B, H].
fn unroll(t: &mut Tape, p: &Params, l: &LstmP, x: Var, h0: Var, c0: Var) -> Var {
    let (w_ih, w_hh, bias) = (t.param(p, l.w_ih), t.param(p, l.w_hh), t.param(p, l.bias));
    let gi = t.linear(x, w_ih, Some(bias));
    t.lstm_seq(gi, w_hh, None, h0, c0, None).0
}

fn lstm(c: &mut Criterion) {
    let (i, hd, b, steps) = (321, 1024, 64, 20);
    let mut p = Params::new();
    let l = lstm_params(&mut p, i, hd);
    let x = normal(&[steps * b, i], 4);
    let h0 = normal(&[b, hd], 5);
    let c0 = normal(&[b, hd], 6);
    let gy = normal(&[steps * b, hd], 7);
    let mut g = c.benchmark_group("lstm1024");
    g.sample_size(10).measurement_time(Duration::from_secs(5));
    g.throughput(gflop(lstm_gflop(b, i, hd, steps, false)));
    let mut tape = Tape::no_grad();
    g.bench_function(
        BenchmarkId::new("seq_fwd", format!("{b}x{steps}")),
        |bench| {
            bench.iter(|| {
                tape.clear();
                let (xv, hv, cv) = (
                    tape.input(x.clone()),
                    tape.input(h0.clone()),
                    tape.input(c0.clone()),
                );
                unroll(&mut tape, &p, &l, xv, hv, cv)
            })
        },
    );
    g.throughput(gflop(lstm_gflop(b, i, hd, steps, true)));
    let mut tape = Tape::new();
    g.bench_function(
        BenchmarkId::new("seq_fwd_bwd", format!("{b}x{steps}")),
        |bench| {
            bench.iter(|| {
                tape.clear();
                let xv = tape.input_with_grad(x.clone());
                let hv = tape.input_with_grad(h0.clone());
                let cv = tape.input_with_grad(c0.clone());
                let hs = unroll(&mut tape, &p, &l, xv, hv, cv);
                tape.backward_with(hs, gy.clone())
            })
        },
    );
    let bs = 32;
    let xs = normal(&[bs, i], 8);
    let hs0 = normal(&[bs, hd], 9);
    let cs0 = normal(&[bs, hd], 10);
    g.throughput(gflop(lstm_gflop(bs, i, hd, 1, false)));
    let mut tape = Tape::no_grad();
    g.bench_function(BenchmarkId::new("step", bs), |bench| {
        bench.iter(|| {
            tape.clear();
            let (xv, hv, cv) = (
                tape.input(xs.clone()),
                tape.input(hs0.clone()),
                tape.input(cs0.clone()),
            );
            unroll(&mut tape, &p, &l, xv, hv, cv)
        })
    });
    g.finish();
}

fn gru_goal(c: &mut Criterion) {
    let (b, steps, hd) = (64usize, 10usize, 1024usize);
    let mut p = Params::new();
    let mut table = normal(&[65, 256], 11);
    table.data_mut()[..256].fill(0.0);
    let emb = p.add("emb", table);
    let k = 1.0 / (hd as f32).sqrt();
    let w_ih = p.add(
        "w_ih",
        autodiff::Tensor::uniform(&[3 * hd, 256], -k, k, &mut rng(12)),
    );
    let w_hh = p.add(
        "w_hh",
        autodiff::Tensor::uniform(&[3 * hd, hd], -k, k, &mut rng(13)),
    );
    let b_ih = p.add(
        "b_ih",
        autodiff::Tensor::uniform(&[3 * hd], -k, k, &mut rng(14)),
    );
    let b_hh = p.add(
        "b_hh",
        autodiff::Tensor::uniform(&[3 * hd], -k, k, &mut rng(15)),
    );
    let ow = p.add(
        "out.w",
        autodiff::Tensor::uniform(&[256, hd], -k, k, &mut rng(16)),
    );
    let ob = p.add(
        "out.b",
        autodiff::Tensor::uniform(&[256], -k, k, &mut rng(17)),
    );
    // Goals: 3-6 word ids then EoS padding, time-major ids for the hoisted GEMM.
    let mut ids = vec![0usize; steps * b];
    for n in 0..b {
        let len = 3 + n % 4;
        for s in 0..len {
            ids[s * b + n] = 2 + (n * 7 + s * 13) % 45;
        }
    }
    let gy = normal(&[b, 256], 18);
    let mut g = c.benchmark_group("gru1024");
    g.sample_size(10).measurement_time(Duration::from_secs(5));
    g.throughput(gflop(gru_goal_gflop(b, steps)));
    let mut tape = Tape::new();
    g.bench_function(
        BenchmarkId::new("goal_fwd_bwd", format!("{b}x{steps}")),
        |bench| {
            bench.iter(|| {
                tape.clear();
                let table = tape.param(&p, emb);
                let x = tape.embedding(table, &ids, Some(0));
                let (wi, wh, bi, bh) = (
                    tape.param(&p, w_ih),
                    tape.param(&p, w_hh),
                    tape.param(&p, b_ih),
                    tape.param(&p, b_hh),
                );
                let gi = tape.linear(x, wi, Some(bi));
                let h0 = tape.input(autodiff::Tensor::zeros(&[b, hd]));
                let (_, h) = tape.gru_seq(gi, wh, Some(bh), h0);
                let (w, bb) = (tape.param(&p, ow), tape.param(&p, ob));
                let e = tape.linear(h, w, Some(bb));
                tape.backward_with(e, gy.clone())
            })
        },
    );
    g.finish();
}

criterion_group!(benches, lstm, gru_goal);
bench_main!(benches);
