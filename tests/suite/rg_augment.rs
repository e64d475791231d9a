//! The referential game's optional augmentations (spec §3.4) against known
//! answers: random affine and colour jitter are the identity at zero
//! strength, give hand-computed outputs on tiny images (whole-pixel shifts,
//! a quarter turn, brightness / contrast / saturation / hue by hand), keep
//! shapes and the [0, 1] range, and are deterministic for a fixed RNG.

use ether::rg::augment::{
    adjust_brightness, adjust_contrast, adjust_hue, adjust_saturation, augment, hsv_to_rgb,
    rgb_to_hsv, Affine, Jitter, JitterStep,
};
use ether::rg::RgConfig;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Everything off but the pieces a test turns on.
fn bare() -> RgConfig {
    RgConfig {
        blur_p: 0.0,
        ..RgConfig::default()
    }
}

fn ramp(n: usize, seed: u64) -> Vec<f32> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n).map(|_| rng.random::<f32>()).collect()
}

/// Largest |a − b|; +∞ where either is not finite.
fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len(), "max_diff: lengths differ");
    a.iter().zip(b).fold(0.0f32, |m, (x, y)| {
        if x.is_finite() && y.is_finite() {
            m.max((x - y).abs())
        } else {
            f32::INFINITY
        }
    })
}

#[test]
fn defaults_leave_affine_and_jitter_off() {
    let d = RgConfig::default();
    assert!(!d.affine && !d.color_jitter && !d.object_centric);
    assert_eq!(
        (d.jitter_p, d.jitter_brightness, d.jitter_contrast),
        (0.8, 0.8, 0.8)
    );
    assert_eq!((d.jitter_saturation, d.jitter_hue), (0.8, 0.1));
    assert_eq!((d.affine_degrees, d.affine_translate_px), (15.0, 10.0));
    // with the defaults, turning blur off makes augment the identity and draw nothing
    let x = ramp(12 * 8 * 8, 0);
    let mut y = x.clone();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let before = rng.clone().random::<u64>();
    assert!(!augment(&mut y, 8, &bare(), &mut rng));
    assert_eq!(x, y);
    assert_eq!(
        rng.random::<u64>(),
        before,
        "no draws when everything is off"
    );
}

#[test]
fn zero_strength_is_the_identity() {
    let cfg = RgConfig {
        affine: true,
        affine_degrees: 0.0,
        affine_translate_px: 0.0,
        color_jitter: true,
        jitter_p: 1.0,
        jitter_brightness: 0.0,
        jitter_contrast: 0.0,
        jitter_saturation: 0.0,
        jitter_hue: 0.0,
        ..bare()
    };
    let x = ramp(12 * 8 * 8, 1);
    let mut y = x.clone();
    augment(&mut y, 8, &cfg, &mut ChaCha8Rng::seed_from_u64(5));
    assert_eq!(x, y);
    // the factors that mean "no change" are the identity too
    let mut z = x[..3 * 64].to_vec();
    for st in [
        JitterStep::Brightness(1.0),
        JitterStep::Contrast(1.0),
        JitterStep::Saturation(1.0),
        JitterStep::Hue(0.0),
    ] {
        Jitter { steps: vec![st] }.apply(&mut z, 8);
    }
    assert!(max_diff(&z, &x[..3 * 64]) < 1e-6);
}

#[test]
fn whole_pixel_shift_moves_content_and_fills_zero() {
    let side = 4;
    let x: Vec<f32> = (0..2 * 16).map(|i| (i + 1) as f32 / 40.0).collect();
    let mut y = x.clone();
    Affine {
        angle: 0.0,
        tx: 1.0,
        ty: -1.0,
    }
    .apply(&mut y, side);
    for p in 0..2 {
        for r in 0..side {
            for c in 0..side {
                // content moves right by 1 and up by 1
                let want = if c == 0 || r == side - 1 {
                    0.0
                } else {
                    x[p * 16 + (r + 1) * side + c - 1]
                };
                assert_eq!(y[p * 16 + r * side + c], want, "plane {p} ({r}, {c})");
            }
        }
    }
}

#[test]
fn quarter_turn_is_counter_clockwise_and_exact() {
    let side = 4;
    let x: Vec<f32> = (0..16).map(|i| i as f32 / 16.0).collect();
    let mut y = x.clone();
    Affine {
        angle: 90.0,
        tx: 0.0,
        ty: 0.0,
    }
    .apply(&mut y, side);
    for r in 0..side {
        for c in 0..side {
            // out(row r, col c) = in(row c, col 3 − r): the right edge goes to the top
            let want = x[c * side + (side - 1 - r)];
            assert!(
                (y[r * side + c] - want).abs() < 1e-5,
                "({r}, {c}): {} vs {want}",
                y[r * side + c]
            );
        }
    }
    // a half-pixel sub-sample: shifting by 0.5 is not possible (whole pixels),
    // but a 45° turn of a constant image keeps the centre and fades the corners
    let mut ones = vec![1.0f32; 64];
    Affine {
        angle: 45.0,
        tx: 0.0,
        ty: 0.0,
    }
    .apply(&mut ones, 8);
    assert!((ones[3 * 8 + 3] - 1.0).abs() < 1e-6 && (ones[4 * 8 + 4] - 1.0).abs() < 1e-6);
    assert!(ones[0] < 1e-6, "corner maps outside: {}", ones[0]);
    assert!(ones.iter().all(|v| (0.0..=1.0 + 1e-6).contains(v)));
}

#[test]
fn affine_draw_ranges_and_rounding() {
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let mut seen_neg = false;
    for _ in 0..200 {
        let a = Affine::draw(15.0, 10.0, &mut rng);
        assert!(a.angle.abs() <= 15.0);
        assert!(a.tx.abs() <= 10.0 && a.ty.abs() <= 10.0);
        assert_eq!(a.tx, a.tx.round());
        assert_eq!(a.ty, a.ty.round());
        seen_neg |= a.angle < 0.0;
    }
    assert!(seen_neg);
    let z = Affine::draw(0.0, 0.0, &mut rng);
    assert_eq!((z.angle, z.tx, z.ty), (0.0, 0.0, 0.0));
}

/// One RGB frame of 2×2 pixels, planes R, G, B.
fn frame(px: [[f32; 3]; 4]) -> Vec<f32> {
    (0..3).flat_map(|c| px.iter().map(move |p| p[c])).collect()
}

#[test]
fn colour_adjustments_by_hand() {
    let px = [
        [0.2, 0.4, 0.6],
        [1.0, 0.0, 0.0],
        [0.5, 0.5, 0.5],
        [0.9, 0.8, 0.1],
    ];
    let grey = |p: [f32; 3]| 0.2989 * p[0] + 0.587 * p[1] + 0.114 * p[2];
    // brightness: scale and clamp
    let mut f = frame(px);
    adjust_brightness(&mut f, 1.5);
    let want: Vec<f32> = frame(px).iter().map(|v| (v * 1.5).min(1.0)).collect();
    assert!(max_diff(&f, &want) < 1e-6);
    // contrast 0: every value becomes the mean grey level of the frame
    let m = px.iter().map(|&p| grey(p)).sum::<f32>() / 4.0;
    let mut f = frame(px);
    adjust_contrast(&mut f, 2, 0.0);
    assert!(f.iter().all(|v| (v - m).abs() < 1e-6), "{f:?} vs {m}");
    // contrast 0.5: halfway to the mean
    let mut f = frame(px);
    adjust_contrast(&mut f, 2, 0.5);
    let want: Vec<f32> = frame(px).iter().map(|v| 0.5 * v + 0.5 * m).collect();
    assert!(max_diff(&f, &want) < 1e-6);
    // saturation 0: every channel of a pixel becomes its grey level
    let mut f = frame(px);
    adjust_saturation(&mut f, 2, 0.0);
    for (i, &p) in px.iter().enumerate() {
        for c in 0..3 {
            assert!((f[c * 4 + i] - grey(p)).abs() < 1e-6);
        }
    }
    // hue: a third of a turn takes red to green, two thirds to blue; grey stays
    let mut f = frame(px);
    adjust_hue(&mut f, 2, 1.0 / 3.0);
    assert!((f[1] - 0.0).abs() < 1e-6 && (f[4 + 1] - 1.0).abs() < 1e-6 && f[8 + 1].abs() < 1e-6);
    assert!((0..3).all(|c| (f[c * 4 + 2] - 0.5).abs() < 1e-6));
    let mut f = frame(px);
    adjust_hue(&mut f, 2, -1.0 / 3.0);
    assert!(f[1].abs() < 1e-6 && f[4 + 1].abs() < 1e-6 && (f[8 + 1] - 1.0).abs() < 1e-6);
    // HSV of a known colour and the round trip
    let (h, s, v) = rgb_to_hsv(0.2, 0.4, 0.6);
    assert!(
        (h - 7.0 / 12.0).abs() < 1e-6 && (s - 2.0 / 3.0).abs() < 1e-6 && (v - 0.6).abs() < 1e-6
    );
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    for _ in 0..500 {
        let (r, g, b) = (
            rng.random::<f32>(),
            rng.random::<f32>(),
            rng.random::<f32>(),
        );
        let (h, s, v) = rgb_to_hsv(r, g, b);
        let (r2, g2, b2) = hsv_to_rgb(h, s, v);
        assert!((r - r2).abs() < 1e-5 && (g - g2).abs() < 1e-5 && (b - b2).abs() < 1e-5);
    }
}

#[test]
fn jitter_draws_every_adjustment_once_within_range() {
    let cfg = RgConfig {
        color_jitter: true,
        ..bare()
    };
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let mut orders = std::collections::HashSet::new();
    for _ in 0..100 {
        let j = Jitter::draw(&cfg, &mut rng);
        assert_eq!(j.steps.len(), 4);
        let mut kinds = [0usize; 4];
        for st in &j.steps {
            match *st {
                JitterStep::Brightness(f) => {
                    kinds[0] += 1;
                    assert!((0.2..=1.8).contains(&f));
                }
                JitterStep::Contrast(f) => {
                    kinds[1] += 1;
                    assert!((0.2..=1.8).contains(&f));
                }
                JitterStep::Saturation(f) => {
                    kinds[2] += 1;
                    assert!((0.2..=1.8).contains(&f));
                }
                JitterStep::Hue(h) => {
                    kinds[3] += 1;
                    assert!(h.abs() <= 0.1);
                }
            }
        }
        assert_eq!(kinds, [1, 1, 1, 1]);
        orders.insert(format!(
            "{:?}",
            j.steps
                .iter()
                .map(std::mem::discriminant)
                .collect::<Vec<_>>()
        ));
    }
    assert!(
        orders.len() > 10,
        "the order is random: {} orders",
        orders.len()
    );
    // a zero strength skips that adjustment
    let only_b = RgConfig {
        jitter_contrast: 0.0,
        jitter_saturation: 0.0,
        jitter_hue: 0.0,
        ..cfg
    };
    let j = Jitter::draw(&only_b, &mut rng);
    assert!(matches!(j.steps[..], [JitterStep::Brightness(_)]));
}

#[test]
fn full_augmentation_keeps_shape_and_range_and_is_deterministic() {
    let cfg = RgConfig {
        blur_p: 1.0,
        affine: true,
        color_jitter: true,
        jitter_p: 1.0,
        ..RgConfig::default()
    };
    let side = 8;
    // four identical frames: the jitter draws its factors per frame
    let one = ramp(3 * side * side, 4);
    let x: Vec<f32> = one.iter().cycle().take(12 * side * side).copied().collect();
    let run = |seed: u64| {
        let mut y = x.clone();
        assert!(augment(
            &mut y,
            side,
            &cfg,
            &mut ChaCha8Rng::seed_from_u64(seed)
        ));
        y
    };
    let a = run(7);
    assert_eq!(a.len(), x.len());
    assert!(a.iter().all(|v| v.is_finite() && (0.0..=1.0).contains(v)));
    assert_eq!(a, run(7), "same seed, same stimulus");
    assert_ne!(a, run(8));
    assert_ne!(a, x);
    let n = 3 * side * side;
    assert_ne!(a[..n], a[n..2 * n], "frames jittered independently");
    // the jitter's probability: p = 0 never jitters, p = 1 always does
    let never = RgConfig {
        jitter_p: 0.0,
        affine: false,
        blur_p: 0.0,
        ..cfg.clone()
    };
    let mut y = x.clone();
    augment(&mut y, side, &never, &mut ChaCha8Rng::seed_from_u64(1));
    assert_eq!(y, x);
}

#[test]
fn bad_augmentation_settings_are_rejected() {
    for bad in [
        RgConfig {
            jitter_p: 1.5,
            ..RgConfig::default()
        },
        RgConfig {
            jitter_hue: 0.7,
            ..RgConfig::default()
        },
        RgConfig {
            jitter_contrast: -0.1,
            ..RgConfig::default()
        },
        RgConfig {
            affine_degrees: 200.0,
            ..RgConfig::default()
        },
        RgConfig {
            affine_translate_px: -1.0,
            ..RgConfig::default()
        },
    ] {
        let e = bad.validate().unwrap_err().to_string();
        assert!(e.contains("rg."), "{e}");
    }
    assert!(RgConfig::default().validate().is_ok());
}
