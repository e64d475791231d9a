//! bfloat16 operands for the mixed-precision GEMM ([`crate::sgemm`] under
//! `precision=bf16`): rounding, widening, the k-pair layout `vdpbf16ps`
//! consumes, and the portable pair product that reproduces it bit for bit.
//!
//! A bf16 is the upper half of an f32: sign, the same 8 exponent bits, 7
//! stored mantissa bits (8 with the implicit one), so the unit roundoff is
//! `u = 2^-8`. Products of two bf16 have at most 16 significant bits and are
//! therefore exact in f32; the only roundings of a bf16 GEMM are the operand
//! roundings (here, at packing) and the f32 accumulations.
//!
//! The packed layout holds two consecutive elements of the inner dimension
//! in one 32-bit word: `k = 2q` in the low half, `k = 2q + 1` in the high
//! half (an odd inner dimension pads its last high half with +0). That is
//! the operand of `vdpbf16ps`, which per f32 lane computes (Intel SDM, and
//! checked on a Zen 5 by `hardware_pair_product_is_bit_identical_to_portable`)
//!
//! ```text
//! acc = acc + hi(a)·hi(b)      rounded to nearest even, FTZ
//! acc = acc + lo(a)·lo(b)      rounded to nearest even, FTZ
//! ```
//!
//! with denormal inputs read as zero. [`dot2`] does exactly that with two
//! f32 FMAs (an FMA of an exact product is one rounding of the sum), so the
//! portable kernel and the AVX512-BF16 kernel give identical results on
//! inputs that produce no denormals. [`round`] flushes values whose
//! exponent field is zero (f32 denormals) to a signed zero, which is what the
//! instruction would do with the bf16 denormal anyway.
//!
//! To add an operation: a function here with a unit test against an f64
//! reference, and, for anything the hardware kernel also computes, a test
//! that the two agree bit for bit.

/// Unit roundoff of bf16 (round to nearest): `2^-8`.
pub const UNIT_ROUNDOFF: f64 = 1.0 / 256.0;

/// `x` rounded to bf16, to nearest with ties to even. NaN stays NaN (made
/// quiet, sign and top payload bits kept), ±inf stays ±inf, values too large
/// round to ±inf as IEEE rounding does, and f32 denormals flush to ±0.
///
/// Written without branches (selects), so the packing loops vectorise.
#[inline(always)]
pub fn round(x: f32) -> u16 {
    let b = x.to_bits();
    let rounded = b.wrapping_add(0x7fff + ((b >> 16) & 1)) >> 16;
    let nan = b & 0x7fff_ffff > 0x7f80_0000;
    let r = if nan { (b >> 16) | 0x0040 } else { rounded };
    // Zero or denormal: a zero of the same sign.
    let zero = b & 0x7f80_0000 == 0;
    (if zero { (b >> 16) & 0x8000 } else { r }) as u16
}

/// The f32 a bf16 stands for (exact).
#[inline(always)]
pub fn to_f32(h: u16) -> f32 {
    f32::from_bits((h as u32) << 16)
}

/// `x` rounded to bf16 and back: the value the bf16 GEMM multiplies.
#[inline(always)]
pub fn quantise(x: f32) -> f32 {
    to_f32(round(x))
}

/// Two consecutive inner-dimension values rounded and packed: `lo` is
/// element `2q`, `hi` element `2q + 1`.
#[inline(always)]
pub fn pair(lo: f32, hi: f32) -> u32 {
    round(lo) as u32 | (round(hi) as u32) << 16
}

/// The f32 value of the low half of a packed pair.
#[inline(always)]
pub fn lo(p: u32) -> f32 {
    f32::from_bits(p << 16)
}

/// The f32 value of the high half of a packed pair.
#[inline(always)]
pub fn hi(p: u32) -> f32 {
    f32::from_bits(p & 0xffff_0000)
}

/// Flush a denormal f32 to a zero of the same sign.
#[inline(always)]
pub fn ftz(x: f32) -> f32 {
    let b = x.to_bits();
    if b & 0x7f80_0000 == 0 {
        f32::from_bits(b & 0x8000_0000)
    } else {
        x
    }
}

/// One `vdpbf16ps` lane: `acc + hi(a)·hi(b)`, rounded and flushed, then
/// `+ lo(a)·lo(b)`, rounded and flushed (module doc).
#[inline(always)]
pub fn dot2(acc: f32, a: u32, b: u32) -> f32 {
    let t = ftz(hi(a).mul_add(hi(b), acc));
    ftz(lo(a).mul_add(lo(b), t))
}

/// Whether this CPU executes AVX512-BF16 (`vdpbf16ps`, `vcvtne2ps2bf16`)
/// with 512-bit vectors (AVX-512F).
pub fn cpu_has_avx512bf16() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f")
            && std::arch::is_x86_feature_detected!("avx512bf16")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// Round to nearest even through f64: the two bf16 neighbours of `x`
    /// and the nearer one (the even one on a tie).
    fn round_ref(x: f32) -> f32 {
        let xd = x as f64;
        let e = xd.abs().log2().floor() as i32;
        let ulp = 2f64.powi(e - 7);
        let down = (xd / ulp).floor() * ulp;
        let up = down + ulp;
        let (dd, du) = (xd - down, up - xd);
        let pick = if dd < du {
            down
        } else if du < dd {
            up
        } else if ((down / ulp) as i64) % 2 == 0 {
            down
        } else {
            up
        };
        pick as f32
    }

    #[test]
    fn round_is_nearest_even_and_keeps_specials() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        for _ in 0..100_000 {
            // Normal f32 of every exponent but the top one (no overflow).
            let bits =
                rng.random_range(0x0080_0000u32..0x7f00_0000) | rng.random::<u32>() & (1 << 31);
            let x = f32::from_bits(bits);
            let got = quantise(x);
            assert_eq!(got, round_ref(x), "{x:e} ({bits:#x})");
            assert!(((got - x) as f64).abs() <= UNIT_ROUNDOFF * (x as f64).abs());
        }
        // Ties: exactly half an ulp goes to the even neighbour.
        assert_eq!(round(f32::from_bits(0x3f80_8000)), 0x3f80);
        assert_eq!(round(f32::from_bits(0x3f81_8000)), 0x3f82);
        assert_eq!(round(f32::from_bits(0x3f80_8001)), 0x3f81);
        assert_eq!(round(1.0), 0x3f80);
        assert_eq!(round(-2.5), 0xc020);
        assert_eq!(round(f32::INFINITY), 0x7f80);
        assert_eq!(round(f32::NEG_INFINITY), 0xff80);
        assert_eq!(round(f32::MAX), 0x7f80, "overflow rounds to inf");
        assert_eq!(round(0.0), 0);
        assert_eq!(round(-0.0), 0x8000);
        assert_eq!(round(f32::from_bits(1)), 0, "denormal flushes");
        assert_eq!(round(-f32::from_bits(0x007f_ffff)), 0x8000);
        for nan in [
            f32::NAN,
            -f32::NAN,
            f32::from_bits(0x7f80_0001),
            f32::from_bits(0xff80_0001),
        ] {
            let h = round(nan);
            assert!(to_f32(h).is_nan(), "{:#x} -> {h:#x}", nan.to_bits());
            assert_ne!(h & 0x0040, 0, "quiet NaN");
            assert_eq!(
                h & 0x8000,
                ((nan.to_bits() >> 16) & 0x8000) as u16,
                "sign kept"
            );
        }
        assert_eq!(to_f32(0x3f80), 1.0);
        let p = pair(1.0, -2.0);
        assert_eq!((lo(p), hi(p)), (1.0, -2.0));
    }

    #[test]
    fn dot2_adds_the_high_product_first() {
        // acc = 2^24 (f32 ulp 2 there), high product 1, low product 2.
        // High first: 2^24 + 1 is a tie, to even 2^24; + 2 = 2^24 + 2.
        // Low first would give 2^24 + 2, + 1 a tie, to even 2^24 + 4; one
        // rounding of the exact sum 2^24 + 3 also 2^24 + 4.
        let acc = 16_777_216.0f32;
        assert_eq!(dot2(acc, pair(2.0, 1.0), pair(1.0, 1.0)), 16_777_218.0);
        assert_eq!(dot2(1.5, pair(2.0, 3.0), pair(0.5, 0.25)), 1.5 + 0.75 + 1.0);
        // A denormal intermediate flushes to zero.
        let tiny = f32::from_bits(0x0100_0000); // 2^-125
        assert_eq!(dot2(0.0, pair(0.0, tiny), pair(0.0, 0.25)), 0.0);
        assert_eq!(ftz(-f32::from_bits(5)).to_bits(), 0x8000_0000);
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,avx512bf16")]
    unsafe fn hw_dot(acc: &[f32; 16], a: &[u32; 16], b: &[u32; 16]) -> [f32; 16] {
        use std::arch::x86_64::*;
        let va: __m512bh = std::mem::transmute(_mm512_loadu_si512(a.as_ptr().cast()));
        let vb: __m512bh = std::mem::transmute(_mm512_loadu_si512(b.as_ptr().cast()));
        let r = _mm512_dpbf16_ps(_mm512_loadu_ps(acc.as_ptr()), va, vb);
        let mut o = [0.0f32; 16];
        _mm512_storeu_ps(o.as_mut_ptr(), r);
        o
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f,avx512bf16")]
    unsafe fn hw_cvt(x: &[f32; 32]) -> [u16; 32] {
        use std::arch::x86_64::*;
        let v = _mm512_cvtne2ps_pbh(
            _mm512_loadu_ps(x.as_ptr().add(16)),
            _mm512_loadu_ps(x.as_ptr()),
        );
        std::mem::transmute(v)
    }

    /// Normal inputs over a wide range of magnitudes (no denormal results):
    /// `vdpbf16ps` and [`dot2`] bit-equal, `vcvtne2ps2bf16` and [`round`]
    /// equal. Skipped (and says so) on a CPU without AVX512-BF16.
    #[test]
    fn hardware_pair_product_is_bit_identical_to_portable() {
        if !cpu_has_avx512bf16() {
            eprintln!("hardware_pair_product_is_bit_identical_to_portable: no AVX512-BF16 on this CPU, skipped");
            return;
        }
        #[cfg(target_arch = "x86_64")]
        {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
            let val = |r: &mut rand_chacha::ChaCha8Rng| -> f32 {
                let m: f32 = r.random_range(-1.0..1.0);
                m * 2f32.powi(r.random_range(-20..20))
            };
            let mut diff = 0;
            for _ in 0..20_000 {
                let mut acc = [0.0f32; 16];
                let mut a = [0u32; 16];
                let mut b = [0u32; 16];
                let mut x = [0.0f32; 32];
                for i in 0..16 {
                    acc[i] = val(&mut rng);
                    a[i] = pair(val(&mut rng), val(&mut rng));
                    b[i] = pair(val(&mut rng), val(&mut rng));
                    x[i] = val(&mut rng);
                    x[i + 16] = val(&mut rng);
                }
                let got = unsafe { hw_dot(&acc, &a, &b) };
                for i in 0..16 {
                    let want = dot2(acc[i], a[i], b[i]);
                    if got[i].to_bits() != want.to_bits() {
                        diff += 1;
                    }
                }
                let cvt = unsafe { hw_cvt(&x) };
                for i in 0..32 {
                    assert_eq!(cvt[i], round(x[i]), "vcvtne2ps2bf16 of {:e}", x[i]);
                }
            }
            assert_eq!(diff, 0, "lanes where vdpbf16ps and dot2 differ");
        }
    }
}
