//! Every kernel variant this CPU can execute, each run through the entry
//! points that take the variant explicitly (`tensor::matmul::gemm_with`,
//! `Conv2dGeom::with_kernels`), in one process and on the process's
//! policy untouched, checked against plain loops, and named on stderr: run
//! with `--nocapture` (as `.ci/run` does) and the log says what this
//! machine covered. The test fails if a variant the CPU supports (by std's
//! own feature test) was skipped, or if a variant silently took another
//! path. The per-kernel tests in `tensor` loop over the same variants.

use tensor::conv::{conv2d_backward, conv2d_forward, conv2d_naive, Conv2dGeom};
use tensor::matmul::{gemm_with, matmul_naive, uses_sgemm_with, Acc};
use tensor::policy::{Gemm, Kernels};
use tensor::KernelPolicy;

fn rnd(len: usize, seed: u64) -> Vec<f32> {
    // A small LCG: the values only need to be varied and reproducible.
    let mut s = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    (0..len)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect()
}

/// What std's feature test says this CPU runs, independent of the policy code.
fn expected_gemms() -> Vec<Gemm> {
    let mut v = Vec::new();
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            v.push(Gemm::Avx512);
        }
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
        {
            v.push(Gemm::Avx2);
        }
    }
    v.push(Gemm::Faer);
    v
}

fn run_gemm(kind: Gemm) {
    let (m, k, n) = (130, 1000, 260);
    let a = rnd(m * k, 1);
    let b = rnd(k * n, 2);
    // A transposed A: the case every one of our kernels takes (AVX2 only takes those).
    let ours = kind != Gemm::Faer;
    assert_eq!(uses_sgemm_with(kind, m, k, n, true), ours, "{kind:?}");
    let mut got = vec![f32::NAN; m * n];
    let par = tensor::par::faer_par(m * k * n);
    gemm_with(
        kind,
        &mut got,
        Acc::Replace,
        &a,
        true,
        &b,
        false,
        m,
        k,
        n,
        1.0,
        par,
    );
    let want = matmul_naive(&a, true, &b, false, m, k, n);
    for (i, (g, w)) in got.iter().zip(&want).enumerate() {
        assert!((g - w).abs() < 1e-3, "{kind:?} [{i}]: {g} vs {w}");
    }
}

/// A Winograd-eligible 3×3/1 and a direct-eligible 3×3/2 convolution on
/// `kern`: each must take exactly the paths `kern` allows, and match the
/// plain loops forward and (through the adjoint identity) backward.
fn run_conv(kern: Kernels) {
    for (xs, ws, stride) in [
        ([16, 16, 6, 6], [16, 16, 3, 3], 1),
        ([5, 4, 10, 12], [8, 4, 3, 3], 2),
    ] {
        let g = Conv2dGeom::new(&xs, &ws, stride, 1).with_kernels(kern);
        if stride == 1 {
            assert_eq!(g.winograd(), kern.winograd, "{kern} on {xs:?}");
            assert!(!g.direct());
        } else {
            assert_eq!(g.direct(), kern.direct, "{kern} on {xs:?}");
            assert!(!g.winograd());
        }
        let x = rnd(xs.iter().product(), 3);
        let w = rnd(ws.iter().product(), 4);
        let mut y = vec![f32::NAN; g.n * g.o * g.hw_out()];
        let mut scratch = vec![f32::NAN; g.scratch_len()];
        conv2d_forward(&mut y, &x, &w, None, &g, &mut scratch);
        let want = conv2d_naive(&x, &w, None, &g);
        for (i, (a, e)) in y.iter().zip(&want).enumerate() {
            assert!((a - e).abs() < 1e-4, "{kern} {xs:?} y[{i}]: {a} vs {e}");
        }
        let dy = rnd(y.len(), 5);
        let (mut dx, mut dw) = (vec![0.0; x.len()], vec![0.0; w.len()]);
        let mut partials = vec![f32::NAN; g.partials_len()];
        conv2d_backward(
            Some((&mut dx, Acc::Add)),
            Some(&mut dw),
            &dy,
            &x,
            &w,
            &g,
            &mut scratch,
            &mut partials,
        );
        let dot = |a: &[f32], b: &[f32]| -> f64 {
            a.iter().zip(b).map(|(&p, &q)| p as f64 * q as f64).sum()
        };
        let (ddx, ddw) = (rnd(x.len(), 6), rnd(w.len(), 7));
        for (name, lhs, rhs) in [
            (
                "dx",
                dot(&dx, &ddx),
                dot(&dy, &conv2d_naive(&ddx, &w, None, &g)),
            ),
            (
                "dw",
                dot(&dw, &ddw),
                dot(&dy, &conv2d_naive(&x, &ddw, None, &g)),
            ),
        ] {
            assert!(
                (lhs - rhs).abs() < 1e-4 * (1.0 + rhs.abs()),
                "{kern} {xs:?} {name}: {lhs} vs {rhs}"
            );
        }
    }
}

#[test]
fn every_kernel_variant_the_cpu_runs_is_run_and_named() {
    let policy = KernelPolicy::current();
    let variants = Kernels::variants(&policy.cpu);
    let gemms = expected_gemms();
    let has_direct = gemms.contains(&Gemm::Avx512);
    let convs = if has_direct { 4 } else { 2 };
    assert_eq!(
        Kernels::gemm_variants(&policy.cpu),
        gemms,
        "GEMM kernels this CPU runs"
    );
    assert_eq!(variants.len(), gemms.len() * convs, "{variants:?}");
    eprintln!(
        "kernel variants on {} [{}]; the process runs {}",
        policy.cpu.model,
        policy.cpu.features(),
        policy
    );
    let mut ran = Vec::new();
    for &kind in &gemms {
        run_gemm(kind);
        eprintln!("  ran gemm={}", kind.name());
    }
    for &kern in &variants {
        run_conv(kern);
        eprintln!("  ran {kern}");
        ran.push(kern);
    }
    for &gemm in &gemms {
        for (winograd, direct) in [(false, false), (true, false), (false, true), (true, true)] {
            if direct && !has_direct {
                continue;
            }
            assert!(
                ran.iter()
                    .any(|k| k.gemm == gemm && k.winograd == winograd && k.direct == direct),
                "gemm={gemm:?} winograd={winograd} direct={direct} runs here but was skipped"
            );
        }
    }
    eprintln!(
        "kernel variants covered: {} GEMM kernels, {} GEMM × convolution variants",
        gemms.len(),
        ran.len()
    );
}
