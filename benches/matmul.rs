//! `matmul/2048`: fp32 2048³ through `tensor::matmul::gemm` (our AVX-512
//! kernel, faer where ours is off), the ceiling every GEMM-bound kernel is
//! measured against; `matmul_bf16/2048` the same product with bf16 operands
//! and f32 accumulation (`precision=bf16`, `common::bf16`).
//!
//! Run: `cargo bench --bench matmul`.

#[macro_use]
mod common;

use criterion::{criterion_group, BenchmarkId, Criterion, Throughput};
use rand::SeedableRng;
use std::time::Duration;
use tensor::matmul::{gemm, Acc};
use tensor::Tensor;

fn matmul(c: &mut Criterion) {
    matmul_group(c, "matmul");
    common::bf16(|| matmul_group(c, "matmul_bf16"));
}

fn matmul_group(c: &mut Criterion, name: &str) {
    let n = 2048;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let a = Tensor::normal(&[n, n], 0.0, 1.0, &mut rng);
    let b = Tensor::normal(&[n, n], 0.0, 1.0, &mut rng);
    let mut out = vec![0.0f32; n * n];
    let mut g = c.benchmark_group(name);
    g.sample_size(20).measurement_time(Duration::from_secs(5));
    g.throughput(Throughput::Elements(2 * (n * n * n) as u64));
    g.bench_function(BenchmarkId::from_parameter(n), |bench| {
        bench.iter(|| {
            gemm(
                &mut out,
                Acc::Replace,
                a.data(),
                false,
                b.data(),
                false,
                n,
                n,
                n,
                1.0,
                tensor::par::faer_par(n * n * n),
            )
        })
    });
    g.finish();
}

criterion_group!(benches, matmul);
bench_main!(benches);
