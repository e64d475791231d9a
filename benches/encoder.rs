//! Conv-side benches: the shared encoder, its three convolutions alone, and
//! the two FiLM blocks — the ids of `../shared/peers/torch_peer.py`, so
//! `compare.py` can print ratios. BatchNorm runs in train mode throughout.
//!
//! Inputs are shared (`Arc`) and seeds copied into pooled buffers, so an
//! iteration, like the peer's, allocates no fresh pages for them.
//!
//! Run: `cargo bench --bench encoder` (2 threads by default; set
//! `RAYON_NUM_THREADS=1` for one).

#[macro_use]
mod common;

use autodiff::{Params, Tape};
use common::*;
use criterion::{criterion_group, BenchmarkId, Criterion, Throughput};
use ether::config::NetConfig;
use ether::nets::Encoder;
use ether::r2d2::network::{coord_maps, AgentNet};
use nn::Mode;
use std::sync::Arc;
use std::time::Duration;

fn gflop(x: f64) -> Throughput {
    Throughput::Elements((x * 1e9) as u64)
}

/// The seed gradient copied into a pooled buffer: like the peer, an
/// iteration reads its inputs in place and allocates no fresh pages.
fn pooled_copy(tape: &mut Tape, g: &autodiff::Tensor) -> autodiff::Tensor {
    let mut t = tape.alloc(g.shape());
    t.data_mut().copy_from_slice(g.data());
    t
}

fn encoder(c: &mut Criterion) {
    let mut p = Params::new();
    let enc = Encoder::new(12, [32, 32, 64], &mut p, "enc", &mut rng(100));
    let mut g = c.benchmark_group("encoder");
    g.sample_size(10).measurement_time(Duration::from_secs(5));
    for b in [32usize, 64] {
        let x = Arc::new(uniform(&[b, 12, 56, 56], 1));
        let mut tape = Tape::no_grad();
        g.throughput(gflop(encoder_gflop(b, false)));
        g.bench_function(BenchmarkId::new("fwd", b), |bench| {
            bench.iter(|| {
                tape.clear();
                let xv = tape.input(x.clone());
                enc.forward(&mut tape, &p, xv, Mode::Train)
            })
        });
    }
    for b in [64usize, 1280] {
        let x = Arc::new(uniform(&[b, 12, 56, 56], 2));
        let gy = normal(&[b, 64, 7, 7], 3);
        let mut tape = Tape::new();
        g.throughput(gflop(encoder_gflop(b, true)));
        g.bench_function(BenchmarkId::new("fwd_bwd", b), |bench| {
            bench.iter(|| {
                tape.clear();
                let xv = tape.input(x.clone());
                let y = enc.forward(&mut tape, &p, xv, Mode::Train);
                let seed = pooled_copy(&mut tape, &gy);
                tape.backward_with(y, seed)
            })
        });
    }
    g.finish();
}

fn convs(c: &mut Criterion) {
    let mut g = c.benchmark_group("conv");
    g.sample_size(10).measurement_time(Duration::from_secs(4));
    let b = 256;
    for (name, cin, cout, hw, input_grad) in [
        ("c1", 12, 32, 56, false),
        ("c2", 32, 32, 28, true),
        ("c3", 32, 64, 14, true),
    ] {
        let mut p = Params::new();
        let w = p.add("w", normal(&[cout, cin, 3, 3], 4));
        let x = Arc::new(normal(&[b, cin, hw, hw], 5));
        let gy = normal(&[b, cout, hw / 2, hw / 2], 6);
        let mult = if input_grad { 3.0 } else { 2.0 };
        g.throughput(gflop(mult * conv_gflop(b, cin, cout, 3, hw / 2)));
        let mut tape = Tape::new();
        g.bench_function(BenchmarkId::new(format!("{name}/fwd_bwd"), b), |bench| {
            bench.iter(|| {
                tape.clear();
                let xv = if input_grad {
                    tape.input_with_grad(x.clone())
                } else {
                    tape.input(x.clone())
                };
                let wv = tape.param(&p, w);
                let y = tape.conv2d(xv, wv, None, 2, 1);
                let seed = pooled_copy(&mut tape, &gy);
                tape.backward_with(y, seed)
            })
        });
    }
    g.finish();
}

fn film(c: &mut Criterion) {
    let b = 1280;
    // The agent's two FiLM blocks (spec §4.2), as the R2D2 network builds them.
    let mut p = Params::new();
    let net = AgentNet::new(&NetConfig::default(), 12, 56, &mut p, "r2d2", &mut rng(10));
    let x = Arc::new(normal(&[b, 64, 7, 7], 7));
    let e = Arc::new(normal(&[b, 256], 8));
    let gy = normal(&[b, 64, 7, 7], 9);
    let coords = Arc::new(
        coord_maps(7)
            .reshape(&[1, 4, 7, 7])
            .broadcast_to(&[b, 4, 7, 7]),
    );
    let mut g = c.benchmark_group("film");
    g.sample_size(10).measurement_time(Duration::from_secs(5));
    g.throughput(gflop(film_gflop(b)));
    let mut tape = Tape::new();
    g.bench_function(BenchmarkId::new("fwd_bwd", b), |bench| {
        bench.iter(|| {
            tape.clear();
            let xv = tape.input_with_grad(x.clone());
            let ev = tape.input_with_grad(e.clone());
            let cv = tape.input(coords.clone());
            let mut h = xv;
            for blk in &net.blocks {
                h = blk.forward(&mut tape, &p, h, ev, cv, Mode::Train);
            }
            let seed = pooled_copy(&mut tape, &gy);
            tape.backward_with(h, seed)
        })
    });
    g.finish();
}

criterion_group!(benches, encoder, convs, film);
bench_main!(benches);
