//! The machine's fp32 FMA peak, measured: every thread runs twelve
//! independent chains of 8-lane fused multiply-adds (enough to cover the FMA
//! latency on two pipes), with nothing loaded or stored in the loop; on a CPU
//! with AVX-512 the same loop runs again on 16-lane registers (the width our
//! AVX-512 SGEMM kernel uses), and that line is the peak there. The
//! figure is the ceiling any kernel here can reach, so "x % of peak" in the
//! README and the closing notes is against this number, on the same day.
//!
//! ```sh
//! cargo run --release -p tensor --example fma_peak        # 1 and 2 threads
//! cargo run --release -p tensor --example fma_peak -- 4   # 1..=4 threads
//! ```

use std::time::Instant;

/// Steps of the loop per thread (each step: 12 FMAs of 8 lanes).
const STEPS: u64 = 200_000_000;

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn chains() -> f32 {
    use std::arch::x86_64::*;
    let mut acc = [_mm256_setzero_ps(); 12];
    for (i, a) in acc.iter_mut().enumerate() {
        *a = _mm256_set1_ps(1.0 + i as f32 * 1e-7);
    }
    let (m, c) = (_mm256_set1_ps(0.999_999_9), _mm256_set1_ps(1e-8));
    for _ in 0..STEPS {
        for a in acc.iter_mut() {
            *a = _mm256_fmadd_ps(*a, m, c);
        }
    }
    let mut lanes = [0f32; 8];
    let mut s = 0.0;
    for a in &acc {
        _mm256_storeu_ps(lanes.as_mut_ptr(), *a);
        s += lanes[0];
    }
    s
}

/// The same twelve chains on 16-lane registers.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn chains512() -> f32 {
    use std::arch::x86_64::*;
    let mut acc = [_mm512_setzero_ps(); 12];
    for (i, a) in acc.iter_mut().enumerate() {
        *a = _mm512_set1_ps(1.0 + i as f32 * 1e-7);
    }
    let (m, c) = (_mm512_set1_ps(0.999_999_9), _mm512_set1_ps(1e-8));
    for _ in 0..STEPS {
        for a in acc.iter_mut() {
            *a = _mm512_fmadd_ps(*a, m, c);
        }
    }
    acc.iter().map(|a| _mm512_reduce_add_ps(*a) / 16.0).sum()
}

/// Runs `f` on `t` threads at once and prints the GFLOP/s.
#[cfg(target_arch = "x86_64")]
fn measure(t: usize, lanes: usize, f: fn() -> f32) {
    let flop_per_thread = STEPS as f64 * 12.0 * lanes as f64 * 2.0;
    let start = Instant::now();
    let sums: Vec<f32> = std::thread::scope(|s| {
        let hs: Vec<_> = (0..t).map(|_| s.spawn(f)).collect();
        hs.into_iter().map(|h| h.join().unwrap()).collect()
    });
    let secs = start.elapsed().as_secs_f64();
    // The sums keep the chains from being optimised away.
    let check: f32 = sums.iter().sum();
    println!(
        "{t} thread(s), {lanes} lanes: {:.1} GFLOP/s fp32 FMA ({:.1} per thread; checksum {check:.3})",
        t as f64 * flop_per_thread / secs / 1e9,
        flop_per_thread / secs / 1e9
    );
}

fn main() -> Result<(), String> {
    #[cfg(target_arch = "x86_64")]
    {
        if !(std::arch::is_x86_feature_detected!("avx2")
            && std::arch::is_x86_feature_detected!("fma"))
        {
            return Err("this CPU has no AVX2 + FMA: nothing to measure".into());
        }
        let max: usize = match std::env::args().nth(1) {
            None => 2,
            Some(s) => s
                .parse()
                .ok()
                .filter(|&t| t >= 1)
                .ok_or_else(|| format!("threads `{s}`: expected a whole number >= 1"))?,
        };
        let wide = std::arch::is_x86_feature_detected!("avx512f");
        for t in 1..=max {
            // SAFETY: AVX2 + FMA were detected above.
            measure(t, 8, || unsafe { chains() });
            if wide {
                // SAFETY: AVX-512F was detected above.
                measure(t, 16, || unsafe { chains512() });
            }
        }
        Ok(())
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        Err("fma_peak measures x86-64 AVX2 + FMA only".into())
    }
}
