//! GEMM on row-major slices through faer, without copying into `faer::Mat`.
//!
//! `gemm` computes `C (+)= alpha · op(A) · op(B)` where `op` is an optional
//! transpose. A row-major `[r, c]` slice is a faer matrix with row stride `c`;
//! its transpose is the same memory read column-major, so every transpose
//! combination is a zero-copy view.

use crate::policy::{Gemm, Kernels, Precision};
use faer::mat::{MatMut, MatRef};
use faer::Accum;

/// Whether the destination is overwritten or accumulated into.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Acc {
    Replace,
    Add,
}

/// Row-major view of `a` as the logical `[rows, cols]` matrix `op(A)`.
/// `trans = false`: memory is `[rows, cols]`; `true`: memory is `[cols, rows]`.
fn view(a: &[f32], rows: usize, cols: usize, trans: bool) -> MatRef<'_, f32> {
    if trans {
        MatRef::from_column_major_slice(a, rows, cols)
    } else {
        MatRef::from_row_major_slice(a, rows, cols)
    }
}

/// Products with at least this many multiply-adds (m·n·k) go to our kernel
/// ([`crate::sgemm`]) where [`uses_sgemm`] says so; smaller ones to faer,
/// whose small-matrix kernels skip packing. Measured by `examples/gemm_cmp.rs`.
pub const SGEMM_MIN: usize = 1 << 25;
/// ... and at least this many columns: with fewer, packing A costs too much
/// of the product (A is packed whole for every call).
pub const SGEMM_MIN_N: usize = 96;

/// Whether [`gemm`] sends an `[m, k] · [k, n]` product (`ta`: A read
/// transposed) to our kernel, which packs a transposed operand at about the
/// speed of a plain one (so callers need not materialise a transpose for it,
/// as they do for faer).
///
/// With AVX-512 every product above the size thresholds goes to ours. With
/// AVX2 only those with a transposed A do: there faer runs at half speed
/// (`[4096, 1280]ᵀ·[1280, 1024]`: ours 177 GFLOP/s, faer 88 on a Zen 3 at
/// 2 threads), while on plain operands faer's AVX2 kernels are as fast as
/// ours or faster (0.91–1.00× at `[1280, 3136]·[3136, 256]`, `[640, 1024]·
/// [1024, 4096]ᵀ`). Products with an A packed once for many calls (LSTM/GRU
/// W_hh) use ours on either ISA, in `crate::rnn`.
///
/// Under `precision=bf16` every product goes to our bf16 kernel
/// ([`uses_sgemm_in`]).
pub fn uses_sgemm(m: usize, k: usize, n: usize, ta: bool) -> bool {
    uses_sgemm_in(Kernels::current(), m, k, n, ta)
}

/// [`uses_sgemm`] under the f32 GEMM choice `kind` instead of the process's.
pub fn uses_sgemm_with(kind: Gemm, m: usize, k: usize, n: usize, ta: bool) -> bool {
    let big = m * n * k >= SGEMM_MIN && n >= SGEMM_MIN_N;
    match kind {
        Gemm::Avx512 => big,
        Gemm::Avx2 => big && ta,
        Gemm::Faer => false,
    }
}

/// [`uses_sgemm`] under the kernel choices `k` (GEMM and precision). Under
/// bf16 every product goes to our bf16 kernel, whatever its size: the
/// precision of a product does not depend on its shape (as under PyTorch's
/// autocast), and faer has no bf16 products.
pub fn uses_sgemm_in(k: Kernels, m: usize, kk: usize, n: usize, ta: bool) -> bool {
    if k.precision.is_bf16() {
        true
    } else {
        uses_sgemm_with(k.gemm, m, kk, n, ta)
    }
}

/// `dst[m, n] (+)= alpha · op(a)[m, k] · op(b)[k, n]`, all row-major.
///
/// `ta`: `a` is stored as `[k, m]` (use its transpose); `tb`: `b` is stored
/// as `[n, k]`. `par` is faer's parallelism (see [`crate::par::faer_par`]).
///
/// # Panics
/// If a slice length does not match its matrix shape.
#[allow(clippy::too_many_arguments)]
#[track_caller]
pub fn gemm(
    dst: &mut [f32],
    acc: Acc,
    a: &[f32],
    ta: bool,
    b: &[f32],
    tb: bool,
    m: usize,
    k: usize,
    n: usize,
    alpha: f32,
    par: faer::Par,
) {
    gemm_in(
        Kernels::current(),
        dst,
        acc,
        a,
        ta,
        b,
        tb,
        m,
        k,
        n,
        alpha,
        par,
    )
}

/// [`gemm`] in f32 under the GEMM choice `kind` ([`uses_sgemm_with`])
/// instead of the process's policy.
///
/// # Panics
/// As [`gemm`], and if this CPU cannot execute `kind`.
#[allow(clippy::too_many_arguments)]
#[track_caller]
pub fn gemm_with(
    kind: Gemm,
    dst: &mut [f32],
    acc: Acc,
    a: &[f32],
    ta: bool,
    b: &[f32],
    tb: bool,
    m: usize,
    k: usize,
    n: usize,
    alpha: f32,
    par: faer::Par,
) {
    let kernels = Kernels {
        gemm: kind,
        winograd: false,
        direct: false,
        conv_cols: crate::conv::GROUP_COLS,
        precision: Precision::Fp32,
    };
    gemm_in(kernels, dst, acc, a, ta, b, tb, m, k, n, alpha, par)
}

/// [`gemm`] under the kernel choices `kernels` (its GEMM and precision,
/// [`uses_sgemm_in`]) instead of the process's policy.
///
/// # Panics
/// As [`gemm`], and if this CPU cannot execute the chosen kernel.
#[allow(clippy::too_many_arguments)]
#[track_caller]
pub fn gemm_in(
    kernels: Kernels,
    dst: &mut [f32],
    acc: Acc,
    a: &[f32],
    ta: bool,
    b: &[f32],
    tb: bool,
    m: usize,
    k: usize,
    n: usize,
    alpha: f32,
    par: faer::Par,
) {
    assert_eq!(
        dst.len(),
        m * n,
        "gemm: destination has {} elements, [{m}, {n}] expected",
        dst.len()
    );
    assert_eq!(
        a.len(),
        m * k,
        "gemm: lhs has {} elements, [{m}, {k}] expected",
        a.len()
    );
    assert_eq!(
        b.len(),
        k * n,
        "gemm: rhs has {} elements, [{k}, {n}] expected",
        b.len()
    );
    if m == 0 || n == 0 {
        return;
    }
    if uses_sgemm_in(kernels, m, k, n, ta) {
        let isa = kernels.isa().expect("uses_sgemm_in is false for f32 faer");
        let threads = crate::par::par_threads(par);
        let (ars, acs) = if ta { (1, m) } else { (k, 1) };
        let (brs, bcs) = if tb { (1, k) } else { (n, 1) };
        // SAFETY: the asserts above bound every element of both operands and
        // of `dst`, which is a distinct `&mut` slice.
        unsafe {
            crate::sgemm::sgemm_isa(
                isa,
                m,
                n,
                k,
                alpha,
                crate::sgemm::Strided {
                    ptr: a.as_ptr(),
                    rs: ars,
                    cs: acs,
                },
                crate::sgemm::Strided {
                    ptr: b.as_ptr(),
                    rs: brs,
                    cs: bcs,
                },
                dst.as_mut_ptr(),
                n,
                acc == Acc::Add,
                threads,
            );
        }
        return;
    }
    let mut c = MatMut::from_row_major_slice_mut(dst, m, n);
    if k == 0 {
        if acc == Acc::Replace {
            c.fill(0.0);
        }
        return;
    }
    let accum = match acc {
        Acc::Replace => Accum::Replace,
        Acc::Add => Accum::Add,
    };
    faer::linalg::matmul::matmul(c, accum, view(a, m, k, ta), view(b, k, n, tb), alpha, par);
}

/// `dst[c, r] = src[r, c]` for `src` `[rows, cols]` (row-major both), in
/// bands of 8 destination rows (parallel over bands above
/// [`crate::par::ELEMENTWISE_MIN`]), each filled left to right by 8 × 8
/// register transposes.
///
/// A band keeps only 8 destination lines in flight. The 32 × 32 tiles this
/// replaced wrote 32 rows `rows` apart at once, and when `4·rows` bytes is a
/// multiple of 4 KiB (the acting LSTM step's `[32, 4096]` gates, 1024 ×
/// 1024) those lines all fall in one L1 set and evict one another: 4096 × 32
/// took 840–1350 µs against 19 µs now, one thread (DEVELOPERS.md).
///
/// Why it exists: faer's GEMM runs `op(A)·B` with a transposed, long-k left
/// operand (a weight gradient `Gᵀ·X`) at about half its plain speed here,
/// and materialising `Gᵀ` first costs far less than the difference
/// (measured at 1280×4096: 153 ms → 7 + 85 ms, one thread).
///
/// # Panics
/// If the lengths differ from `rows · cols`.
#[track_caller]
pub fn transpose(dst: &mut [f32], src: &[f32], rows: usize, cols: usize) {
    assert!(
        dst.len() == rows * cols && src.len() == rows * cols,
        "transpose: [{rows}, {cols}] from {} into {} elements",
        src.len(),
        dst.len()
    );
    use rayon::prelude::*;
    use wide::f32x8;
    const W: usize = 8;
    if rows == 0 || cols == 0 {
        return;
    }
    // Destination rows c0.. (`d`, w ≤ 8 of them) from source columns c0...
    let band = |c0: usize, d: &mut [f32]| {
        let w = d.len() / rows;
        let mut r = 0;
        if w == W {
            while r + W <= rows {
                let v: [f32x8; W] = std::array::from_fn(|k| {
                    let o = (r + k) * cols + c0;
                    f32x8::from(<[f32; W]>::try_from(&src[o..o + W]).expect("8 values"))
                });
                for (c, t) in f32x8::transpose(v).iter().enumerate() {
                    d[c * rows + r..c * rows + r + W].copy_from_slice(&t.to_array());
                }
                r += W;
            }
        }
        for r in r..rows {
            let s = &src[r * cols + c0..r * cols + c0 + w];
            for (c, &v) in s.iter().enumerate() {
                d[c * rows + r] = v;
            }
        }
    };
    if rows * cols >= crate::par::ELEMENTWISE_MIN {
        dst.par_chunks_mut(W * rows)
            .enumerate()
            .for_each(|(i, d)| band(i * W, d));
    } else {
        for (i, d) in dst.chunks_mut(W * rows).enumerate() {
            band(i * W, d);
        }
    }
}

/// Plain `a[m,k] · b[k,n]` into a new vector, parallelism chosen by size.
pub fn matmul(a: &[f32], b: &[f32], m: usize, k: usize, n: usize) -> Vec<f32> {
    let mut out = vec![0.0; m * n];
    gemm(
        &mut out,
        Acc::Replace,
        a,
        false,
        b,
        false,
        m,
        k,
        n,
        1.0,
        crate::par::faer_par(m * k * n),
    );
    out
}

/// Reference triple loop (f64 accumulation), for tests.
pub fn matmul_naive(
    a: &[f32],
    ta: bool,
    b: &[f32],
    tb: bool,
    m: usize,
    k: usize,
    n: usize,
) -> Vec<f32> {
    let mut out = vec![0.0; m * n];
    for i in 0..m {
        for j in 0..n {
            let mut s = 0.0f64;
            for p in 0..k {
                let av = if ta { a[p * m + i] } else { a[i * k + p] };
                let bv = if tb { b[j * k + p] } else { b[p * n + j] };
                s += av as f64 * bv as f64;
            }
            out[i * n + j] = s as f32;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn every_transpose_combination_matches_naive() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let (m, k, n) = (5, 7, 3);
        let a: Vec<f32> = (0..m * k).map(|_| rng.random_range(-1.0..1.0)).collect();
        let b: Vec<f32> = (0..k * n).map(|_| rng.random_range(-1.0..1.0)).collect();
        for ta in [false, true] {
            for tb in [false, true] {
                let want = matmul_naive(&a, ta, &b, tb, m, k, n);
                let mut got = vec![1.0; m * n];
                gemm(
                    &mut got,
                    Acc::Replace,
                    &a,
                    ta,
                    &b,
                    tb,
                    m,
                    k,
                    n,
                    1.0,
                    faer::Par::Seq,
                );
                for (g, w) in got.iter().zip(&want) {
                    assert!((g - w).abs() < 1e-5, "ta={ta} tb={tb}: {g} vs {w}");
                }
                gemm(
                    &mut got,
                    Acc::Add,
                    &a,
                    ta,
                    &b,
                    tb,
                    m,
                    k,
                    n,
                    0.5,
                    faer::Par::Seq,
                );
                for (g, w) in got.iter().zip(&want) {
                    assert!((g - 1.5 * w).abs() < 1e-5);
                }
            }
        }
    }

    #[test]
    fn transpose_matches_index_swap() {
        // Whole 8 × 8 blocks, row and column tails, serial and parallel.
        for (r, c) in [
            (1, 1),
            (3, 5),
            (8, 8),
            (7, 9),
            (33, 70),
            (300, 257),
            (4096, 32),
            (64, 1031),
        ] {
            let src: Vec<f32> = (0..r * c).map(|i| i as f32).collect();
            let mut dst = vec![f32::NAN; r * c];
            transpose(&mut dst, &src, r, c);
            for i in 0..r {
                for j in 0..c {
                    assert_eq!(dst[j * r + i], src[i * c + j]);
                }
            }
        }
    }

    /// A product above the size thresholds on every GEMM kernel this CPU
    /// executes (named on stderr), each dispatching where it should: ours on
    /// AVX-512, ours on AVX2 only with a transposed A, faer otherwise.
    #[test]
    fn every_gemm_kernel_matches_naive_above_the_thresholds() {
        let kinds = crate::policy::Kernels::gemm_variants(&crate::KernelPolicy::current().cpu);
        eprintln!("every_gemm_kernel_matches_naive: GEMM kernels run on this CPU: {kinds:?}");
        assert_eq!(
            kinds.contains(&Gemm::Avx512),
            crate::policy::cpu_runs(Gemm::Avx512)
        );
        assert_eq!(
            kinds.contains(&Gemm::Avx2),
            crate::policy::cpu_runs(Gemm::Avx2)
        );
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
        let (m, k, n) = (130, 1000, 260);
        assert!(m * k * n >= SGEMM_MIN && n >= SGEMM_MIN_N);
        let a: Vec<f32> = (0..m * k).map(|_| rng.random_range(-1.0..1.0)).collect();
        let b: Vec<f32> = (0..k * n).map(|_| rng.random_range(-1.0..1.0)).collect();
        for ta in [false, true] {
            let want = matmul_naive(&a, ta, &b, false, m, k, n);
            for &kind in &kinds {
                let ours = match kind {
                    Gemm::Avx512 => true,
                    Gemm::Avx2 => ta,
                    Gemm::Faer => false,
                };
                assert_eq!(uses_sgemm_with(kind, m, k, n, ta), ours, "{kind:?} ta={ta}");
                let mut got = vec![f32::NAN; m * n];
                let par = faer::Par::rayon(2);
                gemm_with(
                    kind,
                    &mut got,
                    Acc::Replace,
                    &a,
                    ta,
                    &b,
                    false,
                    m,
                    k,
                    n,
                    1.0,
                    par,
                );
                for (g, w) in got.iter().zip(&want) {
                    assert!((g - w).abs() < 1e-3, "{kind:?} ta={ta}: {g} vs {w}");
                }
            }
        }
    }

    #[test]
    fn large_parallel_matmul_matches_naive() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
        let (m, k, n) = (67, 129, 65);
        let a: Vec<f32> = (0..m * k).map(|_| rng.random_range(-1.0..1.0)).collect();
        let b: Vec<f32> = (0..k * n).map(|_| rng.random_range(-1.0..1.0)).collect();
        let got = matmul(&a, &b, m, k, n);
        let want = matmul_naive(&a, false, &b, false, m, k, n);
        for (g, w) in got.iter().zip(&want) {
            assert!((g - w).abs() < 1e-4);
        }
    }
}
