//! faer against our kernel (`tensor::sgemm`, AVX-512 or AVX2) on given GEMM shapes,
//! best of three timed loops each, with the largest relative difference.
//! Where our kernel is off (no AVX2 + FMA, or `ETHER_KERNELS=gemm=faer`) it
//! times faer alone; `ETHER_KERNELS=gemm=avx2` times the AVX2 kernel on an
//! AVX-512 CPU (`ETHER_KERNELS` takes the `--kernels` grammar of
//! `tensor::KernelPolicy::parse`).
//!
//! ```sh
//! cargo run --release -p tensor --example gemm_cmp -- '2048,2048,2048;1024,1024,64,n,t'
//! T=1 PACKED=1 cargo run --release -p tensor --example gemm_cmp -- '64,576,49'
//! ```
//! A shape is `m,k,n[,ta[,tb]]` with `t` for a transposed operand (`A`
//! stored `[k, m]`, `B` stored `[n, k]`). `T` sets the threads (default 2);
//! `PACKED=1` packs A once outside the loop (a weight reused across calls).

use std::time::Instant;
use tensor::sgemm::{sgemm, sgemm_packed, PackedA, Strided};

/// `(m, k, n, ta, tb)`.
type Shape = (usize, usize, usize, bool, bool);

fn parse(spec: &str) -> Result<Vec<Shape>, String> {
    spec.split(';')
        .map(|t| {
            let v: Vec<&str> = t.split(',').collect();
            if v.len() < 3 {
                return Err(format!("shape `{t}`: expected m,k,n[,ta[,tb]]"));
            }
            let num = |s: &str| {
                s.trim()
                    .parse::<usize>()
                    .map_err(|e| format!("shape `{t}`: `{s}`: {e}"))
            };
            Ok((
                num(v[0])?,
                num(v[1])?,
                num(v[2])?,
                v.get(3) == Some(&"t"),
                v.get(4) == Some(&"t"),
            ))
        })
        .collect()
}

fn main() -> Result<(), String> {
    let spec = std::env::args()
        .nth(1)
        .unwrap_or_else(|| "2048,2048,2048".into());
    let threads: usize = std::env::var("T")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(2);
    let packed = std::env::var_os("PACKED").is_some();
    let kernels = std::env::var("ETHER_KERNELS").unwrap_or_else(|_| "auto".into());
    let policy =
        tensor::KernelPolicy::parse(&kernels).map_err(|e| format!("ETHER_KERNELS: {e}"))?;
    tensor::KernelPolicy::set(policy.clone());
    eprintln!("kernels: {policy}");
    // Without our kernel (gemm=faer, or no AVX2 + FMA) only faer is timed.
    let ours = tensor::sgemm::available();
    for (m, k, n, ta, tb) in parse(&spec)? {
        let a: Vec<f32> = (0..m * k).map(|i| ((i * 7 % 13) as f32) * 0.1).collect();
        let b: Vec<f32> = (0..k * n).map(|i| ((i * 5 % 11) as f32) * 0.1).collect();
        let (mut c, mut c2) = (vec![0f32; m * n], vec![0f32; m * n]);
        let flops = 2.0 * (m * n * k) as f64;
        let reps = ((4e10 / flops) as usize).clamp(3, 2000);
        let par = if threads > 1 {
            faer::Par::rayon(threads)
        } else {
            faer::Par::Seq
        };
        let sa = Strided {
            ptr: a.as_ptr(),
            rs: if ta { 1 } else { k },
            cs: if ta { m } else { 1 },
        };
        let sb = Strided {
            ptr: b.as_ptr(),
            rs: if tb { 1 } else { n },
            cs: if tb { k } else { 1 },
        };
        let mut pa = PackedA::new();
        if ours {
            // SAFETY: `a` holds [m, k] under the strides of `sa`.
            unsafe { pa.pack(sa, m, k) };
        }
        let mut best = [f64::MAX; 2];
        for _ in 0..3 {
            let t = Instant::now();
            for _ in 0..reps {
                let av = if ta {
                    faer::mat::MatRef::from_column_major_slice(&a, m, k)
                } else {
                    faer::mat::MatRef::from_row_major_slice(&a, m, k)
                };
                let bv = if tb {
                    faer::mat::MatRef::from_column_major_slice(&b, k, n)
                } else {
                    faer::mat::MatRef::from_row_major_slice(&b, k, n)
                };
                let cv = faer::mat::MatMut::from_row_major_slice_mut(&mut c, m, n);
                faer::linalg::matmul::matmul(cv, faer::Accum::Replace, av, bv, 1.0, par);
            }
            best[0] = best[0].min(t.elapsed().as_secs_f64() / reps as f64);
            if !ours {
                continue;
            }
            let t = Instant::now();
            for _ in 0..reps {
                // SAFETY: operands bounded as above; `c2` is [m, n].
                unsafe {
                    if packed {
                        sgemm_packed(&pa, n, 1.0, sb, c2.as_mut_ptr(), n, false, threads)
                    } else {
                        sgemm(m, n, k, 1.0, sa, sb, c2.as_mut_ptr(), n, false, threads)
                    }
                }
            }
            best[1] = best[1].min(t.elapsed().as_secs_f64() / reps as f64);
        }
        if !ours {
            println!(
                "{m}x{k}x{n} ta={ta} tb={tb}: faer {:.3} ms {:.0} GFLOP/s (our kernel off: faer only)",
                best[0] * 1e3,
                flops / best[0] / 1e9
            );
            continue;
        }
        let err = c
            .iter()
            .zip(&c2)
            .map(|(x, y)| (x - y).abs() / (1.0 + x.abs()))
            .fold(0f32, f32::max);
        println!(
            "{m}x{k}x{n} ta={ta} tb={tb}: faer {:.3} ms {:.0} GFLOP/s | ours {:.3} ms {:.0} GFLOP/s | faer/ours {:.2} | max rel diff {err:.1e}",
            best[0] * 1e3,
            flops / best[0] / 1e9,
            best[1] * 1e3,
            flops / best[1] / 1e9,
            best[0] / best[1]
        );
    }
    Ok(())
}
