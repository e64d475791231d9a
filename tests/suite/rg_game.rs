//! The referential game's pieces against known answers: distractor
//! sampling and splits, the blur, the lazy / supervised / co-occurrence
//! losses, message length and decisions, and the §8 alignment metrics on
//! hand-made utterances and views; plus one tiny train + validation pass.

use autodiff::gradcheck::{check, CheckOptions};
use autodiff::{Params, Tape, Tensor, Var};
use ether::env::tokenizer::{Tokenizer, EOS, GOAL_LEN, VOCAB};
use ether::env::view::VIEW_BYTES;
use ether::rg::augment::{augment, blur_plane, gaussian_kernel};
use ether::rg::losses::{
    collision_loss, cooccurrence_loss, cooccurrence_targets, impatient_hinge, information_loss,
    lazy_loss, supervised_accuracy, supervised_loss,
};
use ether::rg::metrics::{
    class_ceiling, decisions, length_histogram, lookalike_ceiling, message_length,
    position_entropy, Alignment,
};
use ether::rg::{CoMode, PassStats, RgConfig, RgModel, Split, Stimuli};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::collections::HashSet;

/// `n` synthetic stimuli of `obs_len` values (also used by `rg_candidates`).
pub(crate) fn buffer(n: usize, obs_len: usize) -> Stimuli {
    let mut s = Stimuli::new(obs_len, n, 0.75);
    for i in 0..n {
        let obs: Vec<f32> = (0..obs_len)
            .map(|j| ((i * 7 + j) % 256) as f32 / 255.0)
            .collect();
        s.push(&obs, [2 + (i % 40) as u32; GOAL_LEN], [0; VIEW_BYTES]);
    }
    s
}

#[test]
fn distractors_are_distinct_never_the_target_and_respect_the_split() {
    let s = buffer(40, 3);
    assert_eq!(s.targets(Split::Train), 0..30);
    assert_eq!(s.targets(Split::Validation), 30..40);
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut seen = HashSet::new();
    for rep in 0..200 {
        let t = rep % 30;
        let d = s.distractors(Split::Train, t, 29, &mut rng);
        assert_eq!(d.len(), 29);
        assert!(!d.contains(&t));
        assert!(d.iter().all(|&i| i < 30), "train draws only train slots");
        assert_eq!(d.iter().collect::<HashSet<_>>().len(), 29);
        let v = 30 + rep % 10;
        let dv = s.distractors(Split::Validation, v, 7, &mut rng);
        assert!(!dv.contains(&v) && dv.iter().all(|&i| i < 40));
        seen.extend(dv);
    }
    assert!(
        seen.iter().any(|&i| i < 30) && seen.iter().any(|&i| i >= 30),
        "val ∪ train"
    );
    // round trip through the byte store
    let mut out = vec![0.0; 3];
    s.write_obs(5, &mut out);
    assert_eq!(out, vec![35.0 / 255.0, 36.0 / 255.0, 37.0 / 255.0]);
}

#[test]
fn blur_kernel_is_normalised_and_keeps_constants() {
    let w = gaussian_kernel(5, 1.0);
    assert!((w.iter().sum::<f32>() - 1.0).abs() < 1e-6);
    assert!(w[2] > w[1] && w[1] > w[0] && (w[0] - w[4]).abs() < 1e-7);
    let mut plane = vec![0.3f32; 64];
    blur_plane(&mut plane, 8, &w);
    assert!(plane.iter().all(|v| (v - 0.3).abs() < 1e-6));
    // an impulse spreads and keeps its mass away from the borders
    let mut imp = vec![0.0f32; 81];
    imp[4 * 9 + 4] = 1.0;
    blur_plane(&mut imp, 9, &w);
    assert!((imp.iter().sum::<f32>() - 1.0).abs() < 1e-5);
    assert!((imp[4 * 9 + 4] - w[2] * w[2]).abs() < 1e-6);
    let cfg = RgConfig {
        blur_p: 1.0,
        ..RgConfig::default()
    };
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let orig: Vec<f32> = (0..6 * 64).map(|i| (i % 5) as f32 / 4.0).collect();
    let mut a = orig.clone();
    assert!(augment(&mut a, 8, &cfg, &mut rng));
    assert_ne!(a, orig);
    let mut b = orig.clone();
    assert!(augment(&mut b, 8, &cfg, &mut ChaCha8Rng::seed_from_u64(1)));
    assert_eq!(a, b, "same seed, same blur");
    let off = RgConfig { blur_p: 0.0, ..cfg };
    let mut c = orig.clone();
    assert!(!augment(&mut c, 8, &off, &mut rng));
    assert_eq!(c, orig);
}

#[test]
fn lazy_loss_matches_the_hand_sum() {
    let b = 2;
    let mut t = Tape::new();
    let mut probs = Vec::new();
    let mut want = 0.0f64;
    for l in 0..GOAL_LEN {
        let mut p = Tensor::full(&[b, VOCAB], 0.5 / (VOCAB - 1) as f32);
        for i in 0..b {
            let pe = 0.1 + 0.05 * (l + i) as f32;
            p.data_mut()[i * VOCAB + EOS as usize] = pe;
            want += 64.0 * l as f64 * -((pe + 1e-8) as f64).ln() / GOAL_LEN as f64 / b as f64;
        }
        probs.push(t.input(p));
    }
    let got = lazy_loss(&mut t, &probs);
    let g = t.value(got).item() as f64;
    assert!((g - want).abs() < 1e-4 * want, "{g} vs {want}");
}

/// `−(1/L) Σ_l [H(mean_b p) − mean_b H(p)]` in f64, rows of `VOCAB`.
fn information_by_hand(positions: &[Vec<f32>]) -> f64 {
    let h = |q: &[f64]| -q.iter().map(|&x| x * (x + 1e-8).ln()).sum::<f64>();
    let mut total = 0.0;
    for p in positions {
        let rows: Vec<Vec<f64>> = p
            .chunks_exact(VOCAB)
            .map(|r| r.iter().map(|&x| x as f64).collect())
            .collect();
        let b = rows.len() as f64;
        let marginal: Vec<f64> = (0..VOCAB)
            .map(|w| rows.iter().map(|r| r[w]).sum::<f64>() / b)
            .collect();
        let per_sample = rows.iter().map(|r| h(r)).sum::<f64>() / b;
        total += h(&marginal) - per_sample;
    }
    -total / positions.len() as f64
}

#[test]
fn information_loss_values_at_the_extremes_and_by_hand() {
    let value = |positions: &[Vec<f32>]| {
        let mut t = Tape::new();
        let vars: Vec<Var> = positions
            .iter()
            .map(|p| t.input(Tensor::from_vec(&[p.len() / VOCAB, VOCAB], p.clone())))
            .collect();
        let l = information_loss(&mut t, &vars);
        t.value(l).item() as f64
    };
    let b = 4;
    // every stimulus gets the same distribution: no information, loss 0
    let same: Vec<f32> = (0..b * VOCAB).map(|k| ((k % VOCAB) + 1) as f32).collect();
    let norm = (1..=VOCAB).sum::<usize>() as f32;
    let same: Vec<f32> = same.iter().map(|x| x / norm).collect();
    assert!(value(&[same.clone(), same.clone()]).abs() < 1e-6);
    // distinct one-hot rows: H(marginal) = ln B, per-sample H = 0
    let mut onehot = vec![0.0f32; b * VOCAB];
    for i in 0..b {
        onehot[i * VOCAB + 3 * i + 1] = 1.0;
    }
    let got = value(&[onehot.clone(), same.clone()]);
    let want = -(b as f64).ln() / 2.0;
    assert!((got - want).abs() < 1e-5, "{got} vs {want}");
    // arbitrary rows against the f64 hand sum
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let rows: Vec<Vec<f32>> = (0..GOAL_LEN)
        .map(|_| {
            let raw = Tensor::uniform(&[b, VOCAB], 0.01, 1.0, &mut rng);
            raw.data()
                .chunks_exact(VOCAB)
                .flat_map(|r| {
                    let s: f32 = r.iter().sum();
                    r.iter().map(move |x| x / s).collect::<Vec<_>>()
                })
                .collect()
        })
        .collect();
    let (got, want) = (value(&rows), information_by_hand(&rows));
    assert!(got <= 0.0 && (got - want).abs() < 1e-5, "{got} vs {want}");
}

/// Logits [3, 64] in U[−2, 2] for `positions` positions, seeds `seed`, `seed + 1`, ….
fn decoder_logits(positions: u64, seed: u64) -> Vec<Tensor> {
    (0..positions)
        .map(|s| {
            Tensor::uniform(
                &[3, VOCAB],
                -2.0,
                2.0,
                &mut ChaCha8Rng::seed_from_u64(seed + s),
            )
        })
        .collect()
}

#[test]
fn information_loss_gradient_through_the_softmax() {
    // Distributions from logits, as the decoder makes them (interior, so the
    // log's 1e-8 never matters); two positions, batch 3, all 64 words.
    let z = decoder_logits(2, 20);
    let f = |t: &mut Tape, _: &Params, v: &[Var]| {
        let probs: Vec<Var> = v.iter().map(|&z| t.softmax(z, 1)).collect();
        information_loss(t, &probs)
    };
    // A scalar of ~1.4 nats whose f32 rounding (~1e-7) over the stencil's
    // step gives numeric slopes an absolute noise of ~1e-5, above most of
    // the gradients (≤ 6e-4): an explicit absolute floor of 1e-4, so errors
    // above 5e-6 fail (measured worst difference 2.2e-6).
    let opts = CheckOptions {
        abs_floor: 1e-4,
        tol: 5e-2,
        ..CheckOptions::default()
    };
    check(&Params::new(), &z, f, &opts).assert_ok("information_loss");
}

/// Rows of one-hot (or given) distributions, one [B, 64] per position.
fn positions(rows: &[Vec<Vec<(u32, f32)>>]) -> Vec<Tensor> {
    let b = rows.len();
    let l = rows[0].len();
    (0..l)
        .map(|pos| {
            let mut v = vec![0.0f32; b * VOCAB];
            for (r, row) in rows.iter().enumerate() {
                for &(w, p) in &row[pos] {
                    v[r * VOCAB + w as usize] = p;
                }
            }
            Tensor::from_vec(&[b, VOCAB], v)
        })
        .collect()
}

fn collision_of(p: &[Tensor]) -> f32 {
    let mut t = Tape::no_grad();
    let v: Vec<Var> = p.iter().map(|x| t.input(x.clone())).collect();
    let c = collision_loss(&mut t, &v);
    t.value(c).item()
}

#[test]
fn collision_loss_by_hand() {
    let (a, b, c) = (5u32, 6u32, 7u32);
    let one = |w: u32| vec![(w, 1.0f32)];
    // [a EoS], [a b], [EoS c]: no two agree through their first EoS
    let p = positions(&[
        vec![one(a), one(EOS)],
        vec![one(a), one(b)],
        vec![one(EOS), one(c)],
    ]);
    assert_eq!(collision_of(&p), 0.0);
    // [a EoS] twice: one pair of three collides, both orders of it: 2 / 6
    let p = positions(&[
        vec![one(a), one(EOS)],
        vec![one(a), one(b)],
        vec![one(a), one(EOS)],
    ]);
    assert!((collision_of(&p) - 2.0 / 6.0).abs() < 1e-6);
    // words after the first EoS are not read: [EoS b] and [EoS c] are one message
    let p = positions(&[vec![one(EOS), one(b)], vec![one(EOS), one(c)]]);
    assert!((collision_of(&p) - 1.0).abs() < 1e-6);
    // full length, all equal
    let p = positions(&[vec![one(a), one(b)], vec![one(a), one(b)]]);
    assert!((collision_of(&p) - 1.0).abs() < 1e-6);
    // soft, one position: ½ a + ½ EoS for both → ⟨p0, p1⟩ = ½
    let half = vec![(a, 0.5), (EOS, 0.5)];
    let p = positions(&[vec![half.clone()], vec![half.clone()]]);
    assert!((collision_of(&p) - 0.5).abs() < 1e-6);
    // soft, two positions: both stop at 1 w.p. ¼; both say a w.p. ¼, and then
    // position 2 agrees w.p. ⟨q0, q1⟩ = ½ → ¼ + ¼·½
    let q = vec![(b, 0.5), (c, 0.5)];
    let p = positions(&[vec![half.clone(), q.clone()], vec![half, q]]);
    assert!((collision_of(&p) - (0.25 + 0.125)).abs() < 1e-6);
}

#[test]
fn collision_loss_gradient_through_the_softmax() {
    let z = decoder_logits(3, 40);
    let f = |t: &mut Tape, _: &Params, v: &[Var]| {
        // sharpen, so that collisions are not all ≈ 1/64^L
        let probs: Vec<Var> = v
            .iter()
            .map(|&z| {
                let s = t.scale(z, 3.0);
                t.softmax(s, 1)
            })
            .collect();
        collision_loss(t, &probs)
    };
    // Products of L = 3 probabilities: gradients down to 1e-11 next to
    // 1e-8, each numeric slope good to ~1 % in f32 (measured 1.8e-2).
    let opts = CheckOptions {
        tol: 5e-2,
        ..CheckOptions::default()
    };
    check(&Params::new(), &z, f, &opts).assert_ok("collision_loss");
}

#[test]
fn supervised_loss_and_accuracy_by_hand() {
    let mut t = Tape::new();
    let mut logits = Vec::new();
    let goals: Vec<u32> = (0..2 * GOAL_LEN)
        .map(|k| if k % GOAL_LEN < 3 { 5 } else { 0 })
        .collect();
    for l in 0..GOAL_LEN {
        let mut z = Tensor::zeros(&[2, VOCAB]);
        z.data_mut()[5] = l as f32 * 0.1; // row 0 favours 5 a little
        logits.push(t.input(z));
    }
    let sup = supervised_loss(&mut t, &logits, &goals);
    let got = t.value(sup).item() as f64;
    let ln = |x: f64| x.ln();
    let mut want = 0.0;
    for l in 0..GOAL_LEN {
        let a = l as f64 * 0.1;
        let lse0 = ln(63.0 + a.exp());
        let lse1 = ln(64.0);
        let (t0, t1) = if l < 3 {
            (lse0 - a, lse1)
        } else {
            (lse0, lse1)
        };
        want += (t0 + t1) / 2.0 / GOAL_LEN as f64;
    }
    assert!((got - want).abs() < 1e-5, "{got} vs {want}");
    let ids = vec![
        [5, 5, 7, 0, 0, 0, 0, 0, 0, 0],
        [5, 0, 5, 0, 0, 0, 0, 0, 0, 0],
    ];
    assert_eq!(supervised_accuracy(&ids, &goals), 4.0 / 6.0);
}

#[test]
fn cooccurrence_masks_zero_entropy_tokens() {
    // token 0 (EoS) and 9 in every goal: masked; 7 in one goal; 8 in none
    let goals = vec![
        [9, 7, 0, 0, 0, 0, 0, 0, 0, 0],
        [9, 3, 0, 0, 0, 0, 0, 0, 0, 0],
    ];
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let (t, m) = cooccurrence_targets(&goals, CoMode::Dual, 0.2, &mut rng);
    let at = |x: &Tensor, b: usize, w: usize| x.data()[b * VOCAB + w];
    for w in [0, 9, 8] {
        assert_eq!(at(&m, 0, w) + at(&m, 1, w), 0.0, "token {w} masked");
    }
    assert_eq!((at(&m, 0, 7), at(&m, 1, 7)), (1.0, 1.0));
    assert!(at(&t, 0, 7) >= 0.8 && at(&t, 0, 7) <= 1.0);
    assert!(
        (at(&t, 1, 7) + at(&t, 0, 7)).abs() < 1e-7,
        "−(1−ε) for the absent goal"
    );
    let (_, mp) = cooccurrence_targets(&goals, CoMode::PositivesOnly, 0.2, &mut rng);
    assert_eq!((at(&mp, 0, 7), at(&mp, 1, 7)), (1.0, 0.0));
    // loss = λ mean_b (1/64) Σ_w M (c − t)² at c = 0
    let mut tape = Tape::new();
    let c = tape.input(Tensor::zeros(&[2, VOCAB]));
    let want: f64 = t
        .data()
        .iter()
        .zip(m.data())
        .map(|(&tv, &mv)| (mv * tv * tv) as f64)
        .sum::<f64>()
        * 100.0
        / (2.0 * 64.0);
    let l = cooccurrence_loss(&mut tape, c, t, m, 100.0);
    assert!((tape.value(l).item() as f64 - want).abs() < 1e-4);
}

#[test]
fn length_decision_histogram_entropy() {
    let a = [4, 5, 0, 0, 0, 0, 0, 0, 0, 0];
    let b = [4, 6, 7, 8, 9, 10, 11, 12, 13, 14];
    let c = [0; GOAL_LEN];
    assert_eq!(message_length(&a), 3);
    assert_eq!(message_length(&b), 10);
    assert_eq!(message_length(&c), 1);
    let h = length_histogram(&[a, b, c]);
    assert_eq!((h[0], h[2], h[9]), (1, 1, 1));
    let e = position_entropy(&[a, b]);
    assert_eq!(e[0], 0.0);
    assert!((e[1] - 2f64.ln()).abs() < 1e-12);
    // scores [2 games, 10, 3]: decision read at position len − 1
    let mut s = vec![0.0f32; 2 * GOAL_LEN * 3];
    s[2 * 3 + 1] = 1.0; // game 0, position 2 → index 1
    s[(GOAL_LEN + 9) * 3 + 2] = 1.0; // game 1, position 9 → index 2
    assert_eq!(decisions(&s, 3, &[a, b]), vec![1, 2]);
}

fn view_with(objs: &[(u8, u8)]) -> [u8; VIEW_BYTES] {
    let mut v = [0u8; VIEW_BYTES];
    for c in v.chunks_exact_mut(3) {
        c[0] = 1; // empty
    }
    v[0] = 2; // a wall is not an entity
    for (i, &(kind, colour)) in objs.iter().enumerate() {
        v[(i + 5) * 3] = kind;
        v[(i + 5) * 3 + 1] = colour;
    }
    v
}

#[test]
fn alignment_on_hand_made_utterances() {
    let tok = Tokenizer::new(false);
    let ids = |s: &str| tok.encode(s).unwrap();
    // red (0) ball (6) and blue (2) key (5) visible
    let view = view_with(&[(6, 0), (5, 2)]);
    let mut a = Alignment::default();
    a.add(&tok, &ids("red ball"), &view); // any colour/shape/object, not all
    a.add(&tok, &ids("red key blue ball"), &view); // all colours, all shapes, both objects
    a.add(&tok, &ids("green box"), &view); // nothing
    a.add(&tok, &ids("red ball"), &view_with(&[])); // no entity: not counted
    assert_eq!(a.samples, 3);
    assert_eq!(a.any_colour, 2);
    assert_eq!(a.all_colour, 1);
    assert_eq!(a.any_shape, 2);
    assert_eq!(a.all_shape, 1);
    // "red key blue ball" has both words of (red, ball) and (blue, key)
    assert_eq!(a.any_object, 2);
    assert_eq!(a.all_object, 1);
    let p = a.percent();
    assert_eq!(p[0], ("any_colour", 200.0 / 3.0));
    assert_eq!(p[5], ("all_object", 100.0 / 3.0));
}

/// Tiny game sizes (12 × 16 × 16 stimuli, K = 3 / 2, batch 4) with `extra`'s
/// other fields; the model from seed 4, 16 stimuli, the tokenizer.
fn tiny_game(extra: RgConfig) -> (RgModel, Stimuli, Tokenizer, ChaCha8Rng) {
    tiny_game_with(extra, 16)
}

/// [`tiny_game`] with `n` stimuli (also used by `rg_candidates`).
pub(crate) fn tiny_game_with(
    extra: RgConfig,
    n: usize,
) -> (RgModel, Stimuli, Tokenizer, ChaCha8Rng) {
    let cfg = RgConfig {
        speaker_mlp: vec![8, 6],
        token_embed: 5,
        speaker_hidden: 8,
        listener_channels: [2, 3, 3],
        listener_converter: [5, 4, 6],
        listener_embed: 4,
        k_train: 3,
        k_val: 2,
        batch_size: 4,
        ..extra
    };
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let m = RgModel::new(&cfg, 12, 16, [2, 2, 3], &mut rng);
    (m, buffer(n, 12 * 16 * 16), Tokenizer::new(false), rng)
}

#[test]
fn tiny_game_trains_and_validates() {
    let (mut m, data, tok, mut rng) = tiny_game(RgConfig {
        cooccurrence: CoMode::Dual,
        supervised: true,
        descriptive: true,
        ..RgConfig::default()
    });
    let before = m
        .params
        .get(m.params.id("listener.lstm.w_ih").unwrap())
        .clone();
    let mut calls = Vec::new();
    let tr = m.pass_with(
        &data,
        &tok,
        Split::Train,
        &mut rng,
        &mut |done, total, s| calls.push((done, total, s.games)),
    );
    // 12 train targets in batches of 4: one call per batch, in order.
    assert_eq!(calls, [(1, 3, 4), (2, 3, 8), (3, 3, 12)]);
    assert_eq!(tr.games, 12);
    assert!((1..=12).contains(&tr.messages.len()));
    assert!(tr.loss.is_finite() && tr.co > 0.0 && tr.sup > 0.0);
    assert_ne!(
        &before,
        m.params.get(m.params.id("listener.lstm.w_ih").unwrap())
    );
    // τ_l = 1/(softplus(·) + 0.2) ∈ (0, 5]; max_w p_l(w) ∈ [1/64, 1]; batch means, summed over 3 batches
    for l in 0..10 {
        let (t, p) = (tr.tau[l] / 3.0, tr.max_prob[l] / 3.0);
        assert!(t > 0.0 && t <= 5.0, "position {l}: τ {t}");
        assert!(
            (1.0 / 64.0 - 1e-6..=1.0).contains(&p),
            "position {l}: max p {p}"
        );
    }
    assert!((tr.mean_temperature() - tr.tau.iter().sum::<f64>() / 30.0).abs() < 1e-12);
    let first = tr.distinct_first_tokens();
    assert!((1..=tr.messages.len()).contains(&first));
    let rows = tr.rows("rg");
    for key in [
        "rg/temperature",
        "rg/max_prob",
        "rg/distinct_first_tokens",
        "rg/temperature_9",
    ] {
        assert!(rows.iter().any(|(k, _)| k == key), "{key} missing");
    }
    assert_eq!(tr.messages.values().sum::<usize>(), 12);
    assert_eq!(tr.k, 3);
    let ceiling = rows
        .iter()
        .find(|(k, _)| k == "rg/message_ceiling")
        .unwrap()
        .1;
    assert_eq!(ceiling, tr.message_ceiling());
    // at worst every candidate shares the target's message: 1 / (K + 1)
    assert!((0.25 - 1e-12..=1.0 + 1e-12).contains(&ceiling), "{ceiling}");
    let va = m.pass(&data, &tok, Split::Validation, &mut rng);
    assert_eq!(va.games, 4);
    assert!((0.0..=1.0).contains(&va.accuracy()));
}

#[test]
fn lookalike_ceiling_by_hand() {
    // nothing alike: always right; everything alike: a guess among k + 1
    assert!((lookalike_ceiling(0, 10, 3) - 1.0).abs() < 1e-12);
    assert!((lookalike_ceiling(10, 10, 3) - 0.25).abs() < 1e-12);
    // 1 look-alike among 2 others, 1 distractor: drawn w.p. ½ → ½·1 + ½·½
    assert!((lookalike_ceiling(1, 2, 1) - 0.75).abs() < 1e-12);
    // 2 of 4 alike, 2 distractors: P(X = 0, 1, 2) = 1/6, 4/6, 1/6
    let want = 1.0 / 6.0 + 4.0 / 6.0 / 2.0 + 1.0 / 6.0 / 3.0;
    assert!((lookalike_ceiling(2, 4, 2) - want).abs() < 1e-12);
    // 3 of 4 alike, 2 distractors: X ≥ 1; P(X = 1, 2) = 3/6, 3/6
    let want = 0.5 / 2.0 + 0.5 / 3.0;
    assert!((lookalike_ceiling(3, 4, 2) - want).abs() < 1e-12);
    // classes {a, a, b}, 1 distractor: each a is fooled w.p. ½, b never
    let want = (2.0 * 0.75 + 1.0) / 3.0;
    assert!((class_ceiling([2, 1], 1) - want).abs() < 1e-12);
    // all distinct, and fewer stimuli than K + 1 (k capped at n − 1)
    assert!((class_ceiling([1, 1, 1], 31) - 1.0).abs() < 1e-12);
    assert!((class_ceiling([3], 31) - 1.0 / 3.0).abs() < 1e-12);
}

#[test]
fn duplicates_count_identical_frames_in_the_pool() {
    // 8 slots, train = 0..6, validation targets 6..8, validation pool = all
    let mut s = Stimuli::new(2, 8, 0.75);
    for i in 0..8 {
        // slots 0, 1, 6 hold one frame; the rest are distinct
        let v = if [0, 1, 6].contains(&i) {
            0.0
        } else {
            i as f32 / 10.0
        };
        s.push(&[v, v], [2; GOAL_LEN], [0; VIEW_BYTES]);
    }
    let (tr_distinct, tr_ceiling) = s.duplicates(Split::Train, 1);
    let (va_distinct, va_ceiling) = s.duplicates(Split::Validation, 1);
    assert_eq!(tr_distinct, 5);
    assert_eq!(va_distinct, 6);
    // train, k = 1, 5 others: slots 0 and 1 have 1 twin each (fooled w.p. 1/5 · ½)
    let want = (2.0 * (1.0 - 0.1) + 4.0) / 6.0;
    assert!((tr_ceiling - want).abs() < 1e-12);
    // validation, k = 1, 7 others: slot 6 has 2 twins, slot 7 none
    let want = ((1.0 - 2.0 / 7.0 * 0.5) + 1.0) / 2.0;
    assert!((va_ceiling - want).abs() < 1e-12);
}

/// A validation pass, then a training pass of the tiny game under `cfg`:
/// both passes' stats, the training pass's stats after its first batch
/// (before any update could make two configurations diverge) and the
/// speaker GRU's input weights after them.
fn validate_then_train(cfg: RgConfig) -> (PassStats, PassStats, PassStats, Tensor) {
    let (mut m, data, tok, mut rng) = tiny_game(cfg);
    let va = m.pass(&data, &tok, Split::Validation, &mut rng);
    let mut first = None;
    let tr = m.pass_with(&data, &tok, Split::Train, &mut rng, &mut |done, _, s| {
        if done == 1 {
            first = Some(s.clone());
        }
    });
    let w_ih = m
        .params
        .get(m.params.id("speaker.gru.w_ih").unwrap())
        .clone();
    (va, tr, first.expect("a training batch"), w_ih)
}

/// The first training batch's loss with the term minus without it, and
/// the value the term must have; asserts they agree to f32 rounding.
#[track_caller]
fn assert_added_term(what: &str, with: &PassStats, without: &PassStats, want: f64) {
    assert_eq!(with.hinge, without.hinge, "{what}: the first batch differs");
    let added = with.loss - without.loss;
    assert!(
        (added - want).abs() <= 1e-5 * (1.0 + without.loss.abs()),
        "{what}: the first batch's loss grew by {added:e}, want {want:e}"
    );
}

#[test]
fn info_weight_enters_the_training_loss_only() {
    // Same seed, same data: rg.info_weight changes the loss and the update
    // of a training pass; the information estimate is logged either way and
    // lies in [0, ln batch].
    let (va0, tr0, b0, w0) = validate_then_train(RgConfig::default());
    let (va1, tr1, b1, w1) = validate_then_train(RgConfig {
        info_weight: 2.0,
        ..RgConfig::default()
    });
    assert_eq!(
        va0.loss, va1.loss,
        "validation loss must not carry the bonus"
    );
    assert_eq!(va0.info, va1.info);
    // The bonus is 2 · L_info = −2 · I: it lowers the loss by twice the
    // information estimate (which must be positive for the sign to show).
    assert!(b0.info > 1e-3, "first batch information {}", b0.info);
    assert_added_term("info_weight 2", &b1, &b0, -2.0 * b0.info);
    assert_ne!(tr0.loss, tr1.loss);
    assert_ne!(w0, w1);
    for s in [&va0, &tr0, &tr1] {
        let i = s.mean_information();
        assert!((0.0..=(4f64).ln() + 1e-6).contains(&i), "information {i}");
    }
    assert!(tr0.rows("rg").iter().any(|(k, _)| k == "rg/information"));
}

#[test]
fn collision_weight_enters_the_training_loss_only() {
    // As rg.info_weight: the penalty changes the training loss and update,
    // never validation; the collision probability is logged either way.
    let (va0, tr0, b0, w0) = validate_then_train(RgConfig::default());
    let (va1, tr1, b1, w1) = validate_then_train(RgConfig {
        collision_weight: 5.0,
        ..RgConfig::default()
    });
    assert_eq!(va0.loss, va1.loss);
    assert_eq!(va0.collision, va1.collision);
    // The penalty is +5 · P(collision) on the first batch's loss.
    assert!(b0.collision > 0.0, "first batch collision {}", b0.collision);
    assert_added_term("collision_weight 5", &b1, &b0, 5.0 * b0.collision);
    assert_ne!(tr0.loss, tr1.loss);
    assert_ne!(w0, w1);
    let rows = tr0.rows("rg");
    let c = rows.iter().find(|(k, _)| k == "rg/collision").unwrap().1;
    assert!(c > 0.0 && c <= 1.0, "collision {c}");
}

#[test]
fn blur_matches_a_direct_2d_convolution_with_reflect_padding() {
    let side = 7;
    let w = gaussian_kernel(5, 0.8);
    let plane: Vec<f32> = (0..side * side)
        .map(|i| ((i * 37) % 11) as f32 / 10.0)
        .collect();
    let refl = |i: isize| -> usize {
        let n = side as isize;
        let j = if i < 0 {
            -i
        } else if i >= n {
            2 * (n - 1) - i
        } else {
            i
        };
        j as usize
    };
    let mut want = vec![0.0f32; side * side];
    for y in 0..side {
        for x in 0..side {
            let mut acc = 0.0;
            for (a, &wa) in w.iter().enumerate() {
                for (b, &wb) in w.iter().enumerate() {
                    let yy = refl(y as isize + a as isize - 2);
                    let xx = refl(x as isize + b as isize - 2);
                    acc += wa * wb * plane[yy * side + xx];
                }
            }
            want[y * side + x] = acc;
        }
    }
    let mut got = plane.clone();
    blur_plane(&mut got, side, &w);
    assert!(
        got.iter().all(|v| v.is_finite()),
        "blur gave a non-finite value"
    );
    let diff = got
        .iter()
        .zip(&want)
        .fold(0.0f32, |m, (a, b)| m.max((a - b).abs()));
    assert!(diff < 1e-6, "{diff}");
}

/// `n` stimuli in episodes of `len` frames; the first value of slot i is 7i/255.
fn episodes(n: usize, len: usize, obs_len: usize) -> Stimuli {
    let mut s = Stimuli::new(obs_len, n, 0.75);
    for i in 0..n {
        let obs: Vec<f32> = (0..obs_len)
            .map(|j| ((i * 7 + j) % 256) as f32 / 255.0)
            .collect();
        s.push(&obs, [2 + (i % 40) as u32; GOAL_LEN], [0; VIEW_BYTES]);
        if (i + 1) % len == 0 {
            s.end_episode();
        }
    }
    s
}

#[test]
fn same_episode_copy_and_exclusions() {
    let s = episodes(40, 4, 3);
    assert_eq!(s.episode(0), 0);
    assert_eq!(s.episode(3), 0);
    assert_eq!(s.episode(4), 1);
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let mut copies = HashSet::new();
    for _ in 0..100 {
        let c = s.same_episode(Split::Train, 5, &mut rng);
        assert!(c != 5 && s.episode(c) == s.episode(5) && c < 30);
        copies.insert(c);
        let d = s.distractors_excluding(Split::Train, &[5, c], 28, &mut rng);
        assert_eq!(d.iter().collect::<HashSet<_>>().len(), 28);
        assert!(d.iter().all(|&i| i < 30 && i != 5 && i != c));
        let o = s.other_episodes(Split::Validation, 33, 3, &mut rng);
        assert!(o.iter().all(|&i| s.episode(i) != s.episode(33)));
    }
    assert_eq!(
        copies,
        HashSet::from([4, 6, 7]),
        "uniform over the other frames"
    );
    // episode 7 (slots 28..32) straddles the split: train copies stay in train
    for _ in 0..20 {
        let c = s.same_episode(Split::Train, 28, &mut rng);
        assert!((28..30).contains(&c) && c != 28);
    }
    // a lone frame is its own copy
    let mut lone = Stimuli::new(3, 8, 0.75);
    for i in 0..8 {
        lone.push(&[i as f32 / 255.0; 3], [0; GOAL_LEN], [0; VIEW_BYTES]);
        lone.end_episode();
    }
    assert_eq!(lone.same_episode(Split::Train, 2, &mut rng), 2);
    // a checkpoint round trip: parts alone give every slot its own episode,
    // episode_ids restore the pairs
    let (obs, goals, views, head) = s.parts();
    let (ids, next) = s.episode_ids();
    let (ids, next) = (ids.to_vec(), next);
    let mut r = Stimuli::new(3, 40, 0.75);
    r.restore(obs.to_vec(), goals.to_vec(), views.to_vec(), head);
    assert_eq!(r.same_episode(Split::Train, 5, &mut rng), 5);
    r.restore_episodes(ids, next);
    assert_eq!(r.episode(5), s.episode(5));
    assert_ne!(r.same_episode(Split::Train, 5, &mut rng), 5);
}

#[test]
fn object_centric_game_shows_the_listener_another_frame_of_the_episode() {
    let side = 16;
    let obs_len = 12 * side * side;
    let base = RgConfig {
        speaker_mlp: vec![8, 6],
        token_embed: 5,
        speaker_hidden: 8,
        listener_channels: [2, 3, 3],
        listener_converter: [5, 4, 6],
        listener_embed: 4,
        k_train: 5,
        k_val: 3,
        batch_size: 4,
        blur_p: 0.0,
        ..RgConfig::default()
    };
    let data = episodes(32, 4, obs_len);
    let slot_of = |x: &[f32]| -> usize {
        let v = (x[0] * 255.0).round() as usize;
        (0..32)
            .find(|i| (i * 7) % 256 == v)
            .expect("a stored frame")
    };
    for oc in [false, true] {
        let cfg = RgConfig {
            object_centric: oc,
            ..base.clone()
        };
        let mut rng = ChaCha8Rng::seed_from_u64(6);
        let m = RgModel::new(&cfg, 12, side, [2, 2, 3], &mut rng);
        for rep in 0..10 {
            let targets: Vec<usize> = (0..4).map(|i| (rep * 4 + i * 5) % 24).collect();
            let b = m.assemble(&data, Split::Train, &targets, &mut rng);
            let k1 = cfg.k_train + 1;
            for (g, &t) in targets.iter().enumerate() {
                let sp = slot_of(&b.speaker_x.data()[g * obs_len..]);
                assert_eq!(sp, t, "the speaker sees the target itself");
                let slots: Vec<usize> = (0..k1)
                    .map(|j| slot_of(&b.stimuli.data()[(g * k1 + j) * obs_len..]))
                    .collect();
                assert_eq!(slots.iter().collect::<HashSet<_>>().len(), k1);
                assert!(slots.iter().all(|&i| i < 24), "train pool");
                let shown = slots[b.label[g]];
                if oc {
                    assert_ne!(shown, t, "object-centric: another frame");
                    assert_eq!(data.episode(shown), data.episode(t));
                    assert!(!slots.contains(&t));
                } else {
                    assert_eq!(shown, t);
                }
            }
        }
    }
    // the descriptive object-centric game replaces the copy by another episode's frame
    let cfg = RgConfig {
        object_centric: true,
        descriptive: true,
        ..base
    };
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    let mut m = RgModel::new(&cfg, 12, side, [2, 2, 3], &mut rng);
    let mut removed = 0;
    for rep in 0..40 {
        let targets: Vec<usize> = (0..4).map(|i| (rep + i * 6) % 24).collect();
        let b = m.assemble(&data, Split::Train, &targets, &mut rng);
        for (g, &t) in targets.iter().enumerate() {
            if b.label[g] == cfg.k_train + 1 {
                removed += 1;
                let k1 = cfg.k_train + 1;
                for j in 0..k1 {
                    let i = slot_of(&b.stimuli.data()[(g * k1 + j) * obs_len..]);
                    assert_ne!(i, t);
                }
            }
        }
    }
    assert!(removed > 0, "w.p. 1/(K+2) per game");
    let tok = Tokenizer::new(false);
    let st = m.pass(&data, &tok, Split::Train, &mut rng);
    assert_eq!(st.games, 24);
    assert!(st.loss.is_finite());
}

#[test]
fn impatient_hinge_by_hand() {
    // B = 2 games, L = 2 positions, 3 candidates (the last one may be ν)
    let s: [[[f64; 3]; 2]; 2] = [
        [[0.5, 2.0, 1.5], [3.0, 0.0, -1.0]],
        [[0.0, 0.0, 0.0], [1.0, -2.0, 0.2]],
    ];
    let target = [1usize, 2];
    let mut want = 0.0f64;
    for (b, game) in s.iter().enumerate() {
        for row in game {
            let st = row[target[b]];
            let h: f64 = (0..3)
                .filter(|&j| j != target[b])
                .map(|j| (1.0 - st + row[j]).max(0.0))
                .sum();
            want += h / 2.0; // mean over the positions
        }
    }
    want /= 2.0; // batch mean
    let flat: Vec<f32> = s.iter().flatten().flatten().map(|&v| v as f32).collect();
    let mut t = Tape::new();
    let x = t.input(Tensor::from_vec(&[2, 2, 3], flat));
    let l = impatient_hinge(&mut t, x, &target);
    // by hand: game 0: (0.5 + 4)/2 = 2.25; game 1: (2 + 1.8)/2 = 1.9
    assert!((want - (2.25 + 1.9) / 2.0).abs() < 1e-12);
    assert!((t.value(l).item() as f64 - want).abs() < 1e-6);
}
