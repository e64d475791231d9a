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
