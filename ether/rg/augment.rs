//! Per-stimulus augmentation of the referential game (spec §3.4): Gaussian
//! blur with probability p; when applied, σ ~ U[lo, hi] is drawn for every
//! 3-channel frame of the stack and a separable k×k kernel (reflect padding,
//! torchvision's `GaussianBlur` conventions) blurs that frame along H and W.
//! Colour jitter and affine are off in the original's runs and not built.
//! To add an augmentation: a function over one `[C, S, S]` stimulus taking
//! an explicit RNG, and a call in [`augment`].

use crate::rg::config::RgConfig;
use rand::Rng;

/// Normalised 1-d Gaussian kernel of odd size `k` and std `sigma`.
pub fn gaussian_kernel(k: usize, sigma: f64) -> Vec<f32> {
    let r = (k / 2) as f64;
    let w: Vec<f64> = (0..k)
        .map(|i| {
            let x = (i as f64 - r) / sigma;
            (-0.5 * x * x).exp()
        })
        .collect();
    let s: f64 = w.iter().sum();
    w.iter().map(|v| (v / s) as f32).collect()
}

/// Reflect an index into [0, n) (`-1 → 1`, `n → n − 2`).
fn reflect(i: isize, n: usize) -> usize {
    let n = n as isize;
    let mut i = i;
    if i < 0 {
        i = -i;
    }
    if i >= n {
        i = 2 * (n - 1) - i;
    }
    i.clamp(0, n - 1) as usize
}

/// Blur one plane [S, S] in place with the separable kernel `w`. Rows are
/// copied into a reflect-padded buffer and columns accumulate whole rows, so
/// both passes are contiguous multiply-adds the compiler vectorises.
pub fn blur_plane(plane: &mut [f32], side: usize, w: &[f32]) {
    let r = w.len() / 2;
    let mut tmp = vec![0.0f32; plane.len()];
    let mut pad = vec![0.0f32; side + 2 * r];
    for y in 0..side {
        let row = &plane[y * side..(y + 1) * side];
        for (i, p) in pad.iter_mut().enumerate() {
            *p = row[reflect(i as isize - r as isize, side)];
        }
        let out = &mut tmp[y * side..(y + 1) * side];
        out.fill(0.0);
        for (k, &wk) in w.iter().enumerate() {
            for (o, &p) in out.iter_mut().zip(&pad[k..k + side]) {
                *o += wk * p;
            }
        }
    }
    for y in 0..side {
        let out = &mut plane[y * side..(y + 1) * side];
        out.fill(0.0);
        for (k, &wk) in w.iter().enumerate() {
            let src = reflect(y as isize + k as isize - r as isize, side);
            for (o, &t) in out.iter_mut().zip(&tmp[src * side..(src + 1) * side]) {
                *o += wk * t;
            }
        }
    }
}

/// Augment one stimulus [C, S, S] (C a multiple of 3) in place; returns
/// whether it was blurred. Draws one uniform, then one σ per frame if blurred.
pub fn augment<R: Rng + ?Sized>(
    stim: &mut [f32],
    side: usize,
    cfg: &RgConfig,
    rng: &mut R,
) -> bool {
    if cfg.blur_p <= 0.0 || rng.random::<f64>() >= cfg.blur_p {
        return false;
    }
    let frame = 3 * side * side;
    for f in stim.chunks_exact_mut(frame) {
        let sigma = rng.random_range(cfg.blur_sigma[0]..=cfg.blur_sigma[1]);
        let w = gaussian_kernel(cfg.blur_kernel, sigma);
        for plane in f.chunks_exact_mut(side * side) {
            blur_plane(plane, side, &w);
        }
    }
    true
}
