//! Elementwise maps and zips vectorised with `wide::f32x8` on the inner loop (scalar tail), rayon above `par::ELEMENTWISE_MIN`.
//!
//! Pattern for a kernel here: destination first, `f32x8` over the
//! contiguous body, scalar tail, rayon over fixed chunks above
//! [`crate::par::ELEMENTWISE_MIN`] (no reduction, so any split is exact).

use rayon::prelude::*;
use wide::f32x8;

/// `dst[i] += src[i]`.
#[track_caller]
pub fn add_assign(dst: &mut [f32], src: &[f32]) {
    assert_eq!(
        dst.len(),
        src.len(),
        "add_assign: lengths {} and {} differ",
        dst.len(),
        src.len()
    );
    if dst.len() >= crate::par::ELEMENTWISE_MIN {
        dst.par_chunks_mut(crate::par::CHUNK)
            .zip(src.par_chunks(crate::par::CHUNK))
            .for_each(|(d, s)| add_assign_seq(d, s));
    } else {
        add_assign_seq(dst, src);
    }
}

fn add_assign_seq(dst: &mut [f32], src: &[f32]) {
    let mut d8 = dst.chunks_exact_mut(8);
    let mut s8 = src.chunks_exact(8);
    for (d, s) in (&mut d8).zip(&mut s8) {
        let v = f32x8::from(&d[..]) + f32x8::from(s);
        d.copy_from_slice(&v.to_array());
    }
    for (d, s) in d8.into_remainder().iter_mut().zip(s8.remainder()) {
        *d += s;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn add_assign_matches_scalar_loop() {
        for n in [0, 3, 8, 13, 70_000] {
            let mut a: Vec<f32> = (0..n).map(|i| i as f32).collect();
            let b: Vec<f32> = (0..n).map(|i| (i % 7) as f32 * 0.5).collect();
            let want: Vec<f32> = a.iter().zip(&b).map(|(x, y)| x + y).collect();
            add_assign(&mut a, &b);
            assert_eq!(a, want);
        }
    }
}
