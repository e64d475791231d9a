//! Shared pieces of the criterion benches: seeded inputs and the flop counts
//! of the PyTorch peer (`../shared/peers/torch_peer.py`, so GFLOP/s compare
//! directly). The modules timed are the real ones (`ether::nets::Encoder`,
//! `ether::r2d2::network`), not copies.
#![allow(dead_code)]

/// `criterion_main!` with the kernel policy of `ETHER_KERNELS` first
/// ([`set_kernels`]; by default its allocator setting keeps freed memory,
/// as the peer's `--malloc-fix`). A bench of another kernel variant is the
/// same bench under another `ETHER_KERNELS`, e.g.
/// `ETHER_KERNELS=gemm=avx2 cargo bench --bench matmul`.
/// Bench files declare `#[macro_use] mod common;` and call
/// `bench_main!(group, ...);`.
macro_rules! bench_main {
    ($($group:path),+ $(,)?) => {
        fn main() {
            common::set_kernels();
            $($group();)+
            criterion::Criterion::default()
                .configure_from_args()
                .final_summary();
        }
    };
}

use autodiff::Tensor;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

pub fn rng(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed)
}

pub fn uniform(shape: &[usize], seed: u64) -> Tensor {
    Tensor::uniform(shape, 0.0, 1.0, &mut rng(seed))
}

pub fn normal(shape: &[usize], seed: u64) -> Tensor {
    Tensor::normal(shape, 0.0, 1.0, &mut rng(seed))
}

/// 2 × multiply-adds of a convolution, in GFLOP.
pub fn conv_gflop(b: usize, cin: usize, cout: usize, k: usize, hout: usize) -> f64 {
    2.0 * (b * cout * hout * hout * cin * k * k) as f64 / 1e9
}

pub const ENC_CONVS: [(usize, usize, usize); 3] = [(12, 32, 28), (32, 32, 14), (32, 64, 7)];

pub fn encoder_gflop(b: usize, backward: bool) -> f64 {
    let fwd: Vec<f64> = ENC_CONVS
        .iter()
        .map(|&(ci, co, ho)| conv_gflop(b, ci, co, 3, ho))
        .collect();
    let s: f64 = fwd.iter().sum();
    if backward {
        3.0 * s - fwd[0]
    } else {
        s
    }
}

pub fn film_gflop(b: usize) -> f64 {
    let per_block = conv_gflop(b, 68, 64, 1, 7)
        + conv_gflop(b, 64, 64, 3, 7)
        + 2.0 * 2.0 * (b * 256 * 64) as f64 / 1e9;
    3.0 * 2.0 * per_block
}

pub fn lstm_gflop(b: usize, i: usize, h: usize, steps: usize, backward: bool) -> f64 {
    let f = 2.0 * (b * 4 * h * (i + h) * steps) as f64 / 1e9;
    if backward {
        3.0 * f
    } else {
        f
    }
}

pub fn gru_goal_gflop(b: usize, steps: usize) -> f64 {
    let f = 2.0 * (b * 3 * 1024 * (256 + 1024) * steps) as f64 / 1e9
        + 2.0 * (b * 1024 * 256) as f64 / 1e9;
    3.0 * f
}

/// The process's kernel policy from `ETHER_KERNELS`
/// ([`ether::kernels::set_from_env`]).
pub fn set_kernels() {
    ether::kernels::set_from_env();
}

/// Runs `f` (a bench of bf16 ids, `*_bf16`) under `precision=bf16` on this
/// CPU's bf16 kernel ([`tensor::policy::set_precision_override`]), unless
/// `ETHER_KERNELS` already chose a precision: then the `*_bf16` ids would
/// time the same thing as the plain ones and are skipped. Build the work
/// (networks, packed weights) inside `f`, so it is packed for bf16.
pub fn bf16<R>(f: impl FnOnce() -> R) -> Option<R> {
    use tensor::policy::{set_precision_override, Precision};
    let policy = tensor::KernelPolicy::current();
    if policy.kernels.precision.is_bf16() {
        eprintln!(
            "ETHER_KERNELS sets precision={}: the *_bf16 ids are skipped",
            policy.kernels.precision.name()
        );
        return None;
    }
    let p = Precision::bf16_for(&policy.cpu);
    if p == Precision::Bf16Portable {
        eprintln!("no AVX512-BF16 on this CPU: the *_bf16 ids time the portable bf16 kernel");
    }
    set_precision_override(Some(p));
    let r = f();
    set_precision_override(None);
    Some(r)
}

/// `ETHER_BENCH_ITERS=N`: the benches that honour it skip criterion and run
/// their work `N` times after one warm-up call ([`timed_iters`]), for A/B
/// runs on a busy host where the process's CPU time says more than wall
/// time.
pub fn iters_from_env() -> Option<usize> {
    let v = std::env::var("ETHER_BENCH_ITERS").ok()?;
    match v.parse::<usize>() {
        Ok(n) if n >= 1 => Some(n),
        _ => panic!("ETHER_BENCH_ITERS={v:?}: not a whole number >= 1"),
    }
}

/// This process's user + system CPU seconds (`/proc/self/stat`, clock
/// ticks of 1/100 s), or NaN where it cannot be read.
pub fn cpu_seconds() -> f64 {
    let Ok(s) = std::fs::read_to_string("/proc/self/stat") else {
        return f64::NAN;
    };
    // Fields after the command name (in parentheses, may hold spaces).
    let rest = s.rsplit_once(')').map_or("", |r| r.1);
    let f: Vec<&str> = rest.split_whitespace().collect();
    let tick = |i: usize| f.get(i).and_then(|v| v.parse::<f64>().ok());
    match (tick(11), tick(12)) {
        (Some(u), Some(st)) => (u + st) / 100.0,
        _ => f64::NAN,
    }
}

/// Runs `f` once (warm-up), then `n` times, and prints `id`: wall ms per
/// call (median and range) and CPU ms per call (all threads, total over the
/// `n` calls divided by `n`).
/// With `ETHER_BENCH_ONLY=S` set, only the ids containing `S` run.
pub fn timed_iters(id: &str, n: usize, mut f: impl FnMut()) {
    if let Ok(only) = std::env::var("ETHER_BENCH_ONLY") {
        if !id.contains(&only) {
            return;
        }
    }
    f();
    let mut walls = Vec::with_capacity(n);
    let cpu0 = cpu_seconds();
    for _ in 0..n {
        let t = std::time::Instant::now();
        f();
        walls.push(t.elapsed().as_secs_f64() * 1e3);
    }
    let cpu = (cpu_seconds() - cpu0) * 1e3 / n as f64;
    walls.sort_by(f64::total_cmp);
    eprintln!(
        "ITERS {id} [{}]: wall ms median {:.1} (min {:.1}, max {:.1}), cpu ms/iter {cpu:.1}, n {n}",
        tensor::KernelPolicy::current().kernels,
        walls[n / 2],
        walls[0],
        walls[n - 1]
    );
}
