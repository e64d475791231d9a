//! `matmul/2048`: fp32 2048³ through `tensor::matmul::gemm` (our AVX-512
//! kernel, faer where ours is off), the ceiling every GEMM-bound kernel is
//! measured against; `matmul_bf16/2048` the same product with bf16 operands
//! and f32 accumulation (`precision=bf16`, `common::bf16`).
//!
//! Run: `cargo bench --bench matmul`.
//!
//! `ETHER_BENCH_ITERS=N cargo bench --bench matmul` skips criterion and
//! times, one thread, the products of one R2D2 update that are small enough
//! to go to faer in fp32 (conv weight and input gradients, the Winograd-domain
//! products, FiLM's 1×1) under fp32 and bf16, alternated N times; it prints
//! the fastest µs per call of each (the least disturbed by other processes);
//! then the encoder's three 3×3/2 forwards (64 frames) under fp32 direct,
//! bf16 direct and bf16 im2col.

#[macro_use]
mod common;

use criterion::{criterion_group, BenchmarkId, Criterion, Throughput};
use rand::SeedableRng;
use std::time::Duration;
use tensor::matmul::{gemm, Acc};
use tensor::Tensor;

fn matmul(c: &mut Criterion) {
    if let Some(rounds) = common::iters_from_env() {
        small_products();
        encoder_forwards(rounds);
        film_forward(rounds);
        return;
    }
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

/// `(m, k, n, ta, tb, what)` of the R2D2 update's small products.
const SMALL: [(usize, usize, usize, bool, bool, &str); 9] = [
    (64, 64, 128, false, false, "winograd fwd M=U·V"),
    (64, 64, 128, true, false, "winograd dV=Uᵀ·dM"),
    (64, 128, 64, false, true, "winograd dU=dM·Vᵀ"),
    (32, 784, 108, false, true, "conv0 dW=dY·colᵀ"),
    (32, 392, 288, false, true, "conv1 dW"),
    (288, 32, 392, true, false, "conv1 dcol=Wᵀ·dY"),
    (64, 294, 288, false, true, "conv2 dW"),
    (288, 64, 294, true, false, "conv2 dcol"),
    (64, 68, 294, false, false, "film 1x1 fwd"),
];

fn small_products() {
    let Some(rounds) = common::iters_from_env() else {
        return;
    };
    use tensor::policy::{Kernels, Precision};
    let fp32 = Kernels::current();
    let bf16 = Kernels {
        precision: Precision::bf16_for(&tensor::KernelPolicy::current().cpu),
        ..fp32
    };
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
    eprintln!("small products, fastest µs per call over {rounds} rounds of 200 (fp32 [{fp32}], bf16 [{bf16}]):");
    for (m, k, n, ta, tb, what) in SMALL {
        let a = Tensor::normal(&[m, k], 0.0, 1.0, &mut rng);
        let b = Tensor::normal(&[k, n], 0.0, 1.0, &mut rng);
        let mut out = vec![0.0f32; m * n];
        let mut best = [f64::INFINITY; 2];
        for _ in 0..rounds {
            for (i, kern) in [fp32, bf16].into_iter().enumerate() {
                let t = std::time::Instant::now();
                for _ in 0..200 {
                    tensor::matmul::gemm_in(
                        kern,
                        &mut out,
                        Acc::Replace,
                        a.data(),
                        ta,
                        b.data(),
                        tb,
                        m,
                        k,
                        n,
                        1.0,
                        tensor::par::faer_par(0),
                    );
                }
                best[i] = best[i].min(t.elapsed().as_secs_f64() * 1e6 / 200.0);
            }
        }
        eprintln!(
            "  {what:22} [{m}, {k}]{}·[{k}, {n}]{}: fp32 {:7.1}  bf16 {:7.1}  fp32/bf16 {:.2}",
            if ta { "ᵀ" } else { "" },
            if tb { "ᵀ" } else { "" },
            best[0],
            best[1],
            best[0] / best[1]
        );
    }
}

/// The encoder's three 3×3/2 forwards on 64 frames, `[n, c, h, w]` and
/// `[o, c, 3, 3]`, under fp32 direct, bf16 direct and bf16 im2col,
/// alternated; fastest ms per call.
fn encoder_forwards(rounds: usize) {
    use tensor::policy::{Kernels, Precision};
    let base = Kernels::current();
    let bf16 = Precision::bf16_for(&tensor::KernelPolicy::current().cpu);
    let kerns = [
        ("fp32 direct", base),
        ("bf16 direct", base.with_precision(bf16)),
        (
            "bf16 im2col",
            Kernels {
                direct: false,
                ..base.with_precision(bf16)
            },
        ),
    ];
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    eprintln!("encoder forwards, fastest ms per call over {rounds} rounds of 5:");
    for (xs, ws) in [
        ([64, 12, 56, 56], [32, 12, 3, 3]),
        ([64, 32, 28, 28], [32, 32, 3, 3]),
        ([64, 32, 14, 14], [64, 32, 3, 3]),
    ] {
        let k: Vec<Kernels> = kerns.iter().map(|(_, k)| *k).collect();
        let best = fastest_forward_ms(rounds, (xs, ws, 2), &k, None, &mut rng);
        let cells: Vec<String> = kerns
            .iter()
            .zip(best)
            .map(|((name, _), b)| format!("{name} {b:6.2}"))
            .collect();
        eprintln!("  {xs:?} * {ws:?}: {}", cells.join("  "));
    }
}

/// FiLM's 3×3 convolution forward (Winograd) on 160 images `[160, 64, 7,
/// 7]` (eight chunks of 20) and on acting's 32 (four chunks of one 8-image
/// group), fp32 and bf16 alternated, one thread; fastest ms per call.
fn film_forward(rounds: usize) {
    use tensor::conv::Conv2dGeom;
    let base = tensor::policy::Kernels::current();
    let bf16 = tensor::policy::Precision::bf16_for(&tensor::KernelPolicy::current().cpu);
    let kerns = [base, base.with_precision(bf16)];
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .expect("one-thread pool");
    for n in [160, 32] {
        let (xs, ws) = ([n, 64, 7, 7], [64, 64, 3, 3]);
        assert!(
            Conv2dGeom::new(&xs, &ws, 1, 1)
                .with_kernels(base)
                .winograd(),
            "film_forward: not on the Winograd path"
        );
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
        let best = fastest_forward_ms(rounds, (xs, ws, 1), &kerns, Some(&pool), &mut rng);
        eprintln!(
            "film 3x3 forward {xs:?} (Winograd), one thread, fastest ms over {rounds} rounds of 5: fp32 {:6.2}  bf16 {:6.2}  fp32/bf16 {:.2}",
            best[0],
            best[1],
            best[0] / best[1]
        );
    }
}

/// The fastest ms per call of `conv2d_forward` (`[n, c, h, w]` input,
/// `[o, c, k, k]` weight, pad 1) under each of `kerns`, alternated over
/// `rounds` rounds of 5 calls, on `pool` if given; inputs drawn from `rng`.
fn fastest_forward_ms(
    rounds: usize,
    (xs, ws, stride): ([usize; 4], [usize; 4], usize),
    kerns: &[tensor::policy::Kernels],
    pool: Option<&rayon::ThreadPool>,
    rng: &mut rand_chacha::ChaCha8Rng,
) -> Vec<f64> {
    use tensor::conv::{conv2d_forward, Conv2dGeom};
    let x = Tensor::uniform(&xs, 0.0, 1.0, rng);
    let w = Tensor::normal(&ws, 0.0, 0.1, rng);
    let mut best = vec![f64::INFINITY; kerns.len()];
    for _ in 0..rounds {
        for (b, k) in best.iter_mut().zip(kerns) {
            let g = Conv2dGeom::new(&xs, &ws, stride, 1).with_kernels(*k);
            let mut out = vec![0.0f32; g.n * g.o * g.hw_out()];
            let mut scratch = vec![0.0f32; g.scratch_len()];
            let t = std::time::Instant::now();
            let mut work = || {
                for _ in 0..5 {
                    conv2d_forward(&mut out, x.data(), w.data(), None, &g, &mut scratch);
                }
            };
            match pool {
                Some(p) => p.install(work),
                None => work(),
            }
            *b = b.min(t.elapsed().as_secs_f64() * 1e3 / 5.0);
        }
    }
    best
}

criterion_group!(benches, matmul);
bench_main!(benches);
