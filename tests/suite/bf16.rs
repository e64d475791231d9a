//! `precision=bf16` (bf16 operands, f32 accumulation) outside the GEMM's
//! own unit tests (`tensor/src/sgemm.rs`, `tensor/src/bf16.rs`): the
//! convolution products forward and backward against plain loops within the
//! bf16 bound, on every bf16 kernel this CPU runs (hardware and portable,
//! bit-identical to each other), and an R2D2 smoke run under
//! `--precision bf16`: recorded, deterministic, and close to f32.

use crate::common::{smoke_train, stderr, TmpDir};
use tensor::bf16::UNIT_ROUNDOFF as U;
use tensor::conv::{conv2d_backward, conv2d_forward, conv2d_naive, Conv2dGeom};
use tensor::matmul::Acc;
use tensor::policy::{Kernels, Precision};
use tensor::KernelPolicy;

fn rnd(len: usize, seed: u64) -> Vec<f32> {
    let mut s = seed.wrapping_mul(6364136223846793005).wrapping_add(1);
    (0..len)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect()
}

fn abs(v: &[f32]) -> Vec<f32> {
    v.iter().map(|x| x.abs()).collect()
}

/// Forward, input gradient and weight gradient of one convolution on
/// `kern`: `(y, dx, dw)`.
fn conv(
    kern: Kernels,
    xs: [usize; 4],
    ws: [usize; 4],
    stride: usize,
) -> (Conv2dGeom, Vec<f32>, Vec<f32>, Vec<f32>) {
    let g = Conv2dGeom::new(&xs, &ws, stride, 1).with_kernels(kern);
    let (x, w) = (rnd(xs.iter().product(), 3), rnd(ws.iter().product(), 4));
    let mut y = vec![f32::NAN; g.n * g.o * g.hw_out()];
    let mut scratch = vec![f32::NAN; g.scratch_len()];
    conv2d_forward(&mut y, &x, &w, None, &g, &mut scratch);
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
    (g, y, dx, dw)
}

/// The im2col convolution under each bf16 kernel: forward elementwise within
/// `|y − y_ref| ≤ c·u·Σ|x||w|`, `u = 2^-8`, with `c = 2.1` (the GEMM's
/// bound `2 + u + (k+1)(1+u)²·2^-16` at k = 144, plus the reference's own f32
/// sums), and the two gradients through the adjoint identity
/// (`⟨dx, v⟩ = ⟨dy, conv(v, w)⟩`) within the same bound on the sums of
/// absolute values. The Winograd path under bf16 rounds the *transformed*
/// operands, whose magnitudes the transforms mix, so no bound in `Σ|x||w|`
/// holds for it elementwise; it is checked against 16× the im2col bound, a
/// generous allowance (the largest observed ratio, printed, is under 1
/// here against 0.3 for im2col). Every kernel gives
/// the same bits as the first (hardware and portable agree); the direct
/// 3×3/2 forward under bf16 gives the bf16 im2col forward's bits.
#[test]
fn bf16_convolutions_match_plain_loops_within_the_bf16_bound() {
    let cpu = &KernelPolicy::current().cpu;
    let precs = Kernels::bf16_variants(cpu);
    eprintln!("bf16 convolutions: kernels {precs:?}");
    let base = Kernels::variants(cpu)[0];
    for (winograd, c) in [(false, 2.1), (true, 16.0 * 2.1)] {
        let (xs, ws) = ([16, 16, 6, 6], [16, 16, 3, 3]);
        let mut first: Option<(Vec<f32>, Vec<f32>, Vec<f32>)> = None;
        let mut worst = 0.0f64;
        for &p in &precs {
            let kern = Kernels {
                winograd,
                direct: false,
                ..base
            }
            .with_precision(p);
            let (g, y, dx, dw) = conv(kern, xs, ws, 1);
            assert_eq!(g.winograd(), winograd);
            let (x, w) = (rnd(xs.iter().product(), 3), rnd(ws.iter().product(), 4));
            let want = conv2d_naive(&x, &w, None, &g);
            let mag = conv2d_naive(&abs(&x), &abs(&w), None, &g);
            for i in 0..y.len() {
                let (err, m) = ((y[i] - want[i]).abs() as f64, mag[i] as f64);
                worst = worst.max(err / (U * m));
                assert!(
                    err <= c * U * m + 1e-6,
                    "{kern} y[{i}]: {} vs {} (Σ|x||w| = {m})",
                    y[i],
                    want[i]
                );
            }
            let dy = rnd(y.len(), 5);
            let dot = |a: &[f32], b: &[f32]| -> f64 {
                a.iter().zip(b).map(|(&p, &q)| p as f64 * q as f64).sum()
            };
            let (v, vw) = (rnd(x.len(), 6), rnd(w.len(), 7));
            for (name, lhs, rhs, mag) in [
                (
                    "dx",
                    dot(&dx, &v),
                    dot(&dy, &conv2d_naive(&v, &w, None, &g)),
                    dot(&abs(&dy), &conv2d_naive(&abs(&v), &abs(&w), None, &g)),
                ),
                (
                    "dw",
                    dot(&dw, &vw),
                    dot(&dy, &conv2d_naive(&x, &vw, None, &g)),
                    dot(&abs(&dy), &conv2d_naive(&abs(&x), &abs(&vw), None, &g)),
                ),
            ] {
                assert!(
                    (lhs - rhs).abs() <= c * U * mag,
                    "{kern} {name}: {lhs} vs {rhs} (bound {})",
                    c * U * mag
                );
            }
            match &first {
                None => first = Some((y, dx, dw)),
                Some(f) => assert!(
                    *f == (y, dx, dw),
                    "{kern}: results differ from {:?}",
                    precs[0]
                ),
            }
        }
        eprintln!(
            "  winograd={winograd}: largest |y − y_ref| / (u·Σ|x||w|) = {worst:.3} (bound {c})"
        );
        // bf16 changes the result: the rounding is really applied.
        let (_, y32, _, _) = conv(
            Kernels {
                winograd,
                direct: false,
                ..base
            },
            xs,
            ws,
            1,
        );
        assert_ne!(first.unwrap().0, y32, "bf16 and f32 agree to the bit");
    }
    if cpu.avx512f {
        // The direct 3×3/2 forward under bf16 multiplies bf16 pairs on the
        // AVX512-BF16 kernel and is off on the portable one; either way it
        // gives the bits of the bf16 im2col forward (hardware and portable
        // agree), which differ from the f32 ones.
        let kern = Kernels {
            direct: true,
            ..base
        };
        // 14×14 outputs: a grid the bf16 direct path takes.
        let (xs, ws) = ([3, 4, 28, 28], [8, 4, 3, 3]);
        let (g, y32, _, _) = conv(kern, xs, ws, 2);
        assert!(g.direct());
        let (_, want, _, _) = conv(
            Kernels {
                direct: false,
                winograd: false,
                ..base
            }
            .with_precision(precs[0]),
            xs,
            ws,
            2,
        );
        for &p in &precs {
            let (g16, y16, _, _) = conv(kern.with_precision(p), xs, ws, 2);
            assert_eq!(g16.direct_bf16(), p == Precision::Bf16, "{p:?}");
            assert_eq!(y16, want, "{p:?}: the direct bf16 forward is not im2col's");
        }
        assert_ne!(y32, want, "bf16 and f32 direct forwards agree to the bit");
    }
}

/// The `train/td_loss` values of a run's metrics.jsonl, in order.
fn td_losses(metrics: &str) -> Vec<f64> {
    metrics
        .lines()
        .filter_map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).expect("a JSON row");
            v.get("train/td_loss").and_then(|x| x.as_f64())
        })
        .collect()
}

/// `--precision bf16` on the R2D2 smoke run: the run records the bf16
/// kernel in kernels.json and config.toml (warning where it is the portable
/// one), two runs with one seed write identical metrics, and its first TD
/// losses differ from the f32 run's (the products really are bf16) by at
/// most 5 % relative: the smoke network is small, so after two updates the
/// trajectories have not yet diverged beyond the rounding.
#[test]
fn bf16_smoke_run_is_recorded_deterministic_and_close_to_fp32() {
    let cpu = &KernelPolicy::current().cpu;
    let want = Precision::bf16_for(cpu);
    let a = TmpDir::new("ether-bf16", "a");
    let o = smoke_train("r2d2", &a, &["--precision", "bf16"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let e = stderr(&o);
    assert!(e.contains(&format!("precision={}", want.name())), "{e}");
    assert_eq!(
        e.contains("portable bf16 kernel"),
        want == Precision::Bf16Portable,
        "{e}"
    );
    let rec: KernelPolicy =
        serde_json::from_str(&std::fs::read_to_string(a.join("kernels.json")).unwrap()).unwrap();
    assert_eq!(rec.kernels.precision, want);
    let cfg = std::fs::read_to_string(a.join("config.toml")).unwrap();
    assert!(cfg.contains("precision = \"bf16\""), "{cfg}");
    let m16 = std::fs::read_to_string(a.join("metrics.jsonl")).unwrap();

    let b = TmpDir::new("ether-bf16", "b");
    let o = smoke_train("r2d2", &b, &["--precision", "bf16"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(
        m16,
        std::fs::read_to_string(b.join("metrics.jsonl")).unwrap(),
        "bf16: same seed, different metrics"
    );

    let c = TmpDir::new("ether-bf16", "fp32");
    let o = smoke_train("r2d2", &c, &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    let m32 = std::fs::read_to_string(c.join("metrics.jsonl")).unwrap();
    let (l16, l32) = (td_losses(&m16), td_losses(&m32));
    assert!(!l16.is_empty() && l16.len() == l32.len(), "{l16:?} {l32:?}");
    assert_ne!(l16, l32, "bf16 and fp32 losses agree to the bit");
    let first = l16.len().min(2);
    for (i, (x, y)) in l16.iter().zip(&l32).take(first).enumerate() {
        eprintln!("td_loss[{i}]: bf16 {x} fp32 {y}");
        assert!(
            (x - y).abs() <= 0.05 * y.abs(),
            "td_loss[{i}]: bf16 {x} vs fp32 {y}"
        );
    }
}
