//! Partial AVX2 vectors: the first `n ≤ 8` lanes of a `__m256`, loaded from
//! or stored to memory without touching the bytes past them. Shared by the
//! 3×3/2 im2col / col2im ([`crate::conv`]) and the AVX2 SGEMM's column tails
//! ([`crate::sgemm`]).
//!
//! Loads of a tail are masked (`vmaskmovps` from memory is cheap). Stores
//! are not: a masked store to memory costs tens of cycles on AMD Zen 3, so
//! [`store_lanes`] writes a tail as up to three plain stores of 4, 2 and 1
//! lanes. A full vector is always one plain load or store.
//!
//! The functions enable AVX2 themselves (`#[target_feature]`), so they are
//! usable from code compiled for AVX2 and from run-time dispatched kernels
//! alike; they inline into either.

#![cfg(target_arch = "x86_64")]

use std::arch::x86_64::*;

/// An AVX2 lane mask whose lane k is on when k < n.
///
/// # Safety
/// AVX2 must be available.
#[target_feature(enable = "avx2")]
#[inline]
pub(crate) unsafe fn lane_mask(n: usize) -> __m256i {
    _mm256_cmpgt_epi32(
        _mm256_set1_epi32(n as i32),
        _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7),
    )
}

/// The first `n ≤ 8` lanes at `src`, the others 0: one plain load when
/// `n = 8`, a masked load otherwise (none of memory for `n = 0`).
///
/// # Safety
/// AVX2 must be available and `src..src + n` readable.
#[target_feature(enable = "avx2")]
#[inline]
pub(crate) unsafe fn load_lanes(src: *const f32, n: usize) -> __m256 {
    debug_assert!(n <= 8, "load_lanes: {n} lanes of 8");
    // SAFETY: the caller guarantees `src..src + n`; the masked load reads
    // lanes below `n` only.
    unsafe {
        if n == 8 {
            _mm256_loadu_ps(src)
        } else {
            _mm256_maskload_ps(src, lane_mask(n))
        }
    }
}

/// Stores the first `n ≤ 8` lanes of `v` at `dst` with plain stores: one of
/// 8 lanes, or 4-, 2- and 1-lane ones as `n`'s bits say (nothing for `n = 0`).
///
/// # Safety
/// AVX2 must be available and `dst..dst + n` writable.
#[target_feature(enable = "avx2")]
#[inline]
pub(crate) unsafe fn store_lanes(dst: *mut f32, v: __m256, n: usize) {
    debug_assert!(n <= 8, "store_lanes: {n} lanes of 8");
    // SAFETY: each store writes lanes below `n` only, inside `dst..dst + n`.
    unsafe {
        if n == 8 {
            _mm256_storeu_ps(dst, v);
            return;
        }
        let mut part = _mm256_castps256_ps128(v);
        let mut k = 0;
        if n & 4 != 0 {
            _mm_storeu_ps(dst, part);
            part = _mm256_extractf128_ps::<1>(v);
            k = 4;
        }
        if n & 2 != 0 {
            // Unaligned: `_mm_storel_epi64` writes through a byte copy.
            _mm_storel_epi64(dst.add(k).cast::<__m128i>(), _mm_castps_si128(part));
            part = _mm_movehl_ps(part, part);
            k += 2;
        }
        if n & 1 != 0 {
            _mm_store_ss(dst.add(k), part);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every `n` from 0 to 8 at every offset in a guarded buffer: the lanes
    /// below `n` move, the rest of the vector is 0 and no byte around the
    /// window changes.
    #[test]
    fn partial_loads_and_stores_touch_exactly_n_lanes() {
        if !is_x86_feature_detected!("avx2") {
            return;
        }
        let src: Vec<f32> = (0..32).map(|i| i as f32 + 0.5).collect();
        for n in 0..=8 {
            for off in 0..8 {
                let mut got = [0f32; 8];
                let mut dst = vec![-1f32; 32];
                // SAFETY: AVX2 checked above; `off + n ≤ 16 < 32`.
                unsafe {
                    let v = load_lanes(src.as_ptr().add(off), n);
                    _mm256_storeu_ps(got.as_mut_ptr(), v);
                    store_lanes(dst.as_mut_ptr().add(off), v, n);
                }
                for k in 0..8 {
                    let want = if k < n { src[off + k] } else { 0.0 };
                    assert_eq!(got[k], want, "load_lanes n={n} off={off} lane {k}");
                }
                for (i, &d) in dst.iter().enumerate() {
                    let want = if i >= off && i < off + n {
                        src[i]
                    } else {
                        -1.0
                    };
                    assert_eq!(d, want, "store_lanes n={n} off={off} at {i}");
                }
            }
        }
    }
}
