//! Per-stimulus augmentation of the referential game (spec §3.4), applied
//! in the original's order (random affine, then blur, then colour jitter),
//! every random draw from the explicit RNG passed in:
//!
//! - **Random affine** (`rg.affine`, off by default): one draw per stimulus
//!   for the whole frame stack (the original's `RandomAffine` sees all
//!   channels at once): angle ~ U[−d, d] degrees (positive turns the picture
//!   counter-clockwise as displayed), translations tx, ty ~ U[−t, t] pixels
//!   rounded to whole pixels, about the image centre; bilinear sampling, fill
//!   0. Like torchvision with `fill = 0`, a sampled value is also multiplied
//!   by the in-bounds weight of its four neighbours, so border pixels fade.
//! - **Gaussian blur** with probability p; when applied, σ ~ U[lo, hi] is
//!   drawn for every 3-channel frame of the stack and a separable k×k kernel
//!   (reflect padding, torchvision's `GaussianBlur` conventions) blurs that
//!   frame along H and W.
//! - **Colour jitter** (`rg.color_jitter`, off by default) with probability
//!   p per stimulus; when applied, every 3-channel frame draws its own order
//!   of the four adjustments and their factors (the original split the stack
//!   into frames): brightness, contrast, saturation ~ U[max(0, 1 − s), 1 + s],
//!   hue shift ~ U[−h, h]; a zero strength skips its adjustment and its draw.
//!   Brightness scales, contrast blends with the frame's mean grey level,
//!   saturation with the per-pixel grey level, hue rotates H in HSV; values
//!   are clamped to [0, 1] after each step (torchvision's `ColorJitter`).
//!
//! To add an augmentation: a function over one `[C, S, S]` stimulus taking
//! an explicit RNG, its config fields, and a call in [`augment`].

use crate::rg::config::RgConfig;
use rand::seq::SliceRandom;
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

/// Augment one stimulus [C, S, S] (C a multiple of 3) in place: affine,
/// blur, colour jitter, each as configured (see the module docs); returns
/// whether it was blurred. With the default config (affine and jitter off)
/// it draws one uniform, then one σ per frame if blurred.
pub fn augment<R: Rng + ?Sized>(
    stim: &mut [f32],
    side: usize,
    cfg: &RgConfig,
    rng: &mut R,
) -> bool {
    if cfg.affine {
        let a = Affine::draw(cfg.affine_degrees, cfg.affine_translate_px, rng);
        a.apply(stim, side);
    }
    let blurred = blur(stim, side, cfg, rng);
    if cfg.color_jitter && cfg.jitter_p > 0.0 && rng.random::<f64>() < cfg.jitter_p {
        for f in stim.chunks_exact_mut(3 * side * side) {
            Jitter::draw(cfg, rng).apply(f, side);
        }
    }
    blurred
}

/// The blur step of [`augment`]: w.p. `blur_p`, σ per 3-channel frame.
fn blur<R: Rng + ?Sized>(stim: &mut [f32], side: usize, cfg: &RgConfig, rng: &mut R) -> bool {
    if cfg.blur_p <= 0.0 || rng.random::<f64>() >= cfg.blur_p {
        return false;
    }
    for f in stim.chunks_exact_mut(3 * side * side) {
        let sigma = rng.random_range(cfg.blur_sigma[0]..=cfg.blur_sigma[1]);
        let w = gaussian_kernel(cfg.blur_kernel, sigma);
        for plane in f.chunks_exact_mut(side * side) {
            blur_plane(plane, side, &w);
        }
    }
    true
}

/// One random affine map: rotation about the image centre, then a whole-pixel shift.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Affine {
    /// Degrees, positive = counter-clockwise as displayed (y axis down).
    pub angle: f64,
    /// Shift right (+) / left (−), pixels.
    pub tx: f64,
    /// Shift down (+) / up (−), pixels.
    pub ty: f64,
}

impl Affine {
    /// Draw angle ~ U[−degrees, degrees], then tx, ty ~ U[−px, px] rounded
    /// (a zero range draws nothing and gives 0).
    pub fn draw<R: Rng + ?Sized>(degrees: f64, px: f64, rng: &mut R) -> Self {
        let mut u = |r: f64| {
            if r > 0.0 {
                rng.random_range(-r..=r)
            } else {
                0.0
            }
        };
        let angle = u(degrees);
        let tx = u(px).round();
        let ty = u(px).round();
        Self { angle, tx, ty }
    }

    /// Resample every plane of `stim` ([C, S, S]) through the map. Output
    /// pixel p (coordinates relative to the centre (S − 1)/2) reads the input
    /// at R(−angle)·(p − t) bilinearly; neighbours outside the image count 0
    /// and the result is scaled by the in-bounds weight (torchvision's fill 0).
    pub fn apply(&self, stim: &mut [f32], side: usize) {
        let (s, c) = self.angle.to_radians().sin_cos();
        let mid = (side as f64 - 1.0) / 2.0;
        let n = side as isize;
        // per output pixel: 4 source offsets and bilinear weights (shared by all planes)
        let mut taps: Vec<([usize; 4], [f32; 4], f32)> = Vec::with_capacity(side * side);
        for y in 0..side {
            for x in 0..side {
                let dx = x as f64 - mid - self.tx;
                let dy = y as f64 - mid - self.ty;
                let xi = c * dx - s * dy + mid;
                let yi = s * dx + c * dy + mid;
                let (x0, y0) = (xi.floor(), yi.floor());
                let (fx, fy) = (xi - x0, yi - y0);
                let (x0, y0) = (x0 as isize, y0 as isize);
                let mut idx = [0usize; 4];
                let mut w = [0.0f32; 4];
                let mut inb = 0.0f64;
                for (k, (oy, ox)) in [(0, 0), (0, 1), (1, 0), (1, 1)].into_iter().enumerate() {
                    let (xx, yy) = (x0 + ox, y0 + oy);
                    let wk =
                        if ox == 1 { fx } else { 1.0 - fx } * if oy == 1 { fy } else { 1.0 - fy };
                    if (0..n).contains(&xx) && (0..n).contains(&yy) {
                        idx[k] = yy as usize * side + xx as usize;
                        w[k] = wk as f32;
                        inb += wk;
                    }
                }
                taps.push((idx, w, inb as f32));
            }
        }
        let mut src = vec![0.0f32; side * side];
        for plane in stim.chunks_exact_mut(side * side) {
            src.copy_from_slice(plane);
            for (o, (idx, w, m)) in plane.iter_mut().zip(&taps) {
                let v: f32 = idx.iter().zip(w).map(|(&i, &wk)| wk * src[i]).sum();
                *o = v * m;
            }
        }
    }
}

/// ITU-R 601 grey level (torchvision's `rgb_to_grayscale` weights).
fn grey(r: f32, g: f32, b: f32) -> f32 {
    0.2989 * r + 0.587 * g + 0.114 * b
}

/// One frame's colour-jitter draw: the adjustments in the order applied.
#[derive(Clone, Debug, PartialEq)]
pub struct Jitter {
    pub steps: Vec<JitterStep>,
}

/// One colour adjustment with its factor.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum JitterStep {
    /// Multiply by the factor.
    Brightness(f32),
    /// Blend with the frame's mean grey level: f·x + (1 − f)·mean.
    Contrast(f32),
    /// Blend with the pixel's grey level: f·x + (1 − f)·grey.
    Saturation(f32),
    /// Add the shift (in turns, [−0.5, 0.5]) to the HSV hue, modulo 1.
    Hue(f32),
}

impl Jitter {
    /// Draw a random order of the four adjustments (one permutation), then
    /// the factors of those with a non-zero strength in the order
    /// brightness, contrast, saturation, hue.
    pub fn draw<R: Rng + ?Sized>(cfg: &RgConfig, rng: &mut R) -> Self {
        let mut order = [0usize, 1, 2, 3];
        order.shuffle(rng);
        let mut factor = |s: f64| {
            if s > 0.0 {
                Some(rng.random_range((1.0 - s).max(0.0)..=1.0 + s) as f32)
            } else {
                None
            }
        };
        let b = factor(cfg.jitter_brightness).map(JitterStep::Brightness);
        let c = factor(cfg.jitter_contrast).map(JitterStep::Contrast);
        let s = factor(cfg.jitter_saturation).map(JitterStep::Saturation);
        let h = (cfg.jitter_hue > 0.0)
            .then(|| JitterStep::Hue(rng.random_range(-cfg.jitter_hue..=cfg.jitter_hue) as f32));
        let all = [b, c, s, h];
        Self {
            steps: order.iter().filter_map(|&i| all[i]).collect(),
        }
    }

    /// Apply to one RGB frame [3, S, S] in place.
    pub fn apply(&self, frame: &mut [f32], side: usize) {
        for st in &self.steps {
            match *st {
                JitterStep::Brightness(f) => adjust_brightness(frame, f),
                JitterStep::Contrast(f) => adjust_contrast(frame, side, f),
                JitterStep::Saturation(f) => adjust_saturation(frame, side, f),
                JitterStep::Hue(h) => adjust_hue(frame, side, h),
            }
        }
    }
}

/// x ← clamp(f·x, 0, 1) over an RGB frame [3, S, S].
pub fn adjust_brightness(frame: &mut [f32], f: f32) {
    for v in frame.iter_mut() {
        *v = (f * *v).clamp(0.0, 1.0);
    }
}

/// x ← clamp(f·x + (1 − f)·m, 0, 1), m the mean grey level of the frame [3, S, S].
pub fn adjust_contrast(frame: &mut [f32], side: usize, f: f32) {
    let n = side * side;
    let (r, rest) = frame.split_at(n);
    let (g, b) = rest.split_at(n);
    let sum: f64 = (0..n).map(|i| f64::from(grey(r[i], g[i], b[i]))).sum();
    let m = (sum / n as f64) as f32;
    for v in frame.iter_mut() {
        *v = (f * *v + (1.0 - f) * m).clamp(0.0, 1.0);
    }
}

/// x ← clamp(f·x + (1 − f)·grey(pixel), 0, 1) over an RGB frame [3, S, S].
pub fn adjust_saturation(frame: &mut [f32], side: usize, f: f32) {
    let n = side * side;
    for i in 0..n {
        let gy = grey(frame[i], frame[n + i], frame[2 * n + i]);
        for ch in 0..3 {
            let v = &mut frame[ch * n + i];
            *v = (f * *v + (1.0 - f) * gy).clamp(0.0, 1.0);
        }
    }
}

/// Shift the hue of every pixel of an RGB frame [3, S, S] by `h` turns (HSV, modulo 1).
pub fn adjust_hue(frame: &mut [f32], side: usize, h: f32) {
    let n = side * side;
    for i in 0..n {
        let (hh, s, v) = rgb_to_hsv(frame[i], frame[n + i], frame[2 * n + i]);
        let (r, g, b) = hsv_to_rgb((hh + h).rem_euclid(1.0), s, v);
        frame[i] = r;
        frame[n + i] = g;
        frame[2 * n + i] = b;
    }
}

/// RGB in [0, 1] → (hue in turns [0, 1), saturation, value); grey pixels get hue 0.
pub fn rgb_to_hsv(r: f32, g: f32, b: f32) -> (f32, f32, f32) {
    let max = r.max(g).max(b);
    let min = r.min(g).min(b);
    let d = max - min;
    if d <= 0.0 {
        return (0.0, 0.0, max);
    }
    let s = d / max;
    let h = if max == r {
        (g - b) / d
    } else if max == g {
        2.0 + (b - r) / d
    } else {
        4.0 + (r - g) / d
    };
    ((h / 6.0).rem_euclid(1.0), s, max)
}

/// (hue in turns, saturation, value) → RGB, the inverse of [`rgb_to_hsv`].
pub fn hsv_to_rgb(h: f32, s: f32, v: f32) -> (f32, f32, f32) {
    let h6 = h * 6.0;
    let sector = h6.floor();
    let f = h6 - sector;
    let p = (v * (1.0 - s)).clamp(0.0, 1.0);
    let q = (v * (1.0 - s * f)).clamp(0.0, 1.0);
    let t = (v * (1.0 - s * (1.0 - f))).clamp(0.0, 1.0);
    match (sector as i32).rem_euclid(6) {
        0 => (v, t, p),
        1 => (q, v, p),
        2 => (p, v, t),
        3 => (p, q, v),
        4 => (t, p, v),
        _ => (v, p, q),
    }
}
