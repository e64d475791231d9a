//! `rg.candidates`: the `sampled` game (K distractors drawn per game) is
//! bit-identical to the code before the key existed (a digest of its
//! losses and weights), and the `batch` game (every message scored against
//! the batch's encoded listener copies) gives the loss and gradients of the
//! explicit per-game construction with those same candidates.

use autodiff::gradcheck::{check_directional, CheckOptions};
use autodiff::{Params, Tape, Tensor, Var};
use ether::env::tokenizer::{Tokenizer, GOAL_LEN, VOCAB};
use ether::rg::{
    losses, Candidates, CoMode, MessageMode, PassStats, RgConfig, RgModel, Split, Stimuli,
};
use nn::Mode;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// Tiny game sizes (12 × 16 × 16 stimuli, K = 3 / 2, batch 4), 24 stimuli.
fn tiny(extra: RgConfig) -> (RgModel, Stimuli, Tokenizer, ChaCha8Rng) {
    crate::rg_game::tiny_game_with(extra, 24)
}

/// FNV-1a over f32 / f64 bit patterns.
fn fnv(acc: u64, bits: u64) -> u64 {
    let mut h = acc;
    for b in bits.to_le_bytes() {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x100_0000_01b3);
    }
    h
}

/// Two train passes and a validation pass of the tiny ETHER+ game: the
/// digest of their losses, accuracies and the final parameters.
fn digest(cfg: RgConfig) -> (u64, Vec<f64>) {
    let (mut m, data, tok, mut rng) = tiny(cfg);
    let mut h = 0xcbf2_9ce4_8422_2325u64;
    let mut seen = Vec::new();
    for split in [Split::Train, Split::Train, Split::Validation] {
        let s = m.pass(&data, &tok, split, &mut rng);
        for v in [s.loss, s.hinge, s.co, s.accuracy()] {
            h = fnv(h, v.to_bits());
            seen.push(v);
        }
    }
    for id in m.params.ids() {
        for v in m.params.get(id).data() {
            h = fnv(h, u64::from(v.to_bits()));
        }
    }
    (h, seen)
}

#[test]
fn sampled_candidates_are_bit_identical_to_before_the_key() {
    let (h, seen) = digest(RgConfig {
        cooccurrence: CoMode::Dual,
        ..RgConfig::default()
    });
    // pinned when rg.candidates was added; the smoke runs of `ether train
    // --agent ether+ --preset repro` gave the same metrics rows before and after
    assert_eq!(
        h, 0x6173_ff3c_bd72_fa03,
        "sampled game digest changed: {seen:?}"
    );
}

#[test]
fn batch_candidates_are_the_batch_listener_copies() {
    // No augmentation: game i's speaker input and listener copy i are target i.
    let (m, data, _, mut rng) = tiny(RgConfig {
        candidates: Candidates::Batch,
        blur_p: 0.0,
        ..RgConfig::default()
    });
    let targets = [5usize, 0, 17, 9];
    let b = m.assemble_shared(&data, &targets, &mut rng);
    let n = data.obs_len;
    assert!(b.shared);
    assert_eq!(b.label, [0, 1, 2, 3]);
    assert_eq!(b.stimuli.shape(), &[4, 12, 16, 16]);
    let mut want = vec![0.0f32; n];
    for (i, &t) in targets.iter().enumerate() {
        data.write_obs(t, &mut want);
        assert_eq!(&b.stimuli.data()[i * n..(i + 1) * n], &want[..]);
        assert_eq!(&b.speaker_x.data()[i * n..(i + 1) * n], &want[..]);
    }
    // with the blur on, the speaker's and the listener's copies are separate draws
    let (m, data, _, mut rng) = tiny(RgConfig {
        candidates: Candidates::Batch,
        blur_p: 1.0,
        ..RgConfig::default()
    });
    let b = m.assemble_shared(&data, &targets, &mut rng);
    assert_ne!(b.stimuli.data(), b.speaker_x.data());
}

/// The G listener copies repeated for every game: [G·G, C, S, S], game-major.
fn repeated(stimuli: &Tensor) -> Tensor {
    let g = stimuli.shape()[0];
    let n = stimuli.data().len() / g;
    let mut shape = stimuli.shape().to_vec();
    shape[0] = g * g;
    let mut v = Vec::with_capacity(g * g * n);
    for _ in 0..g {
        v.extend_from_slice(stimuli.data());
    }
    Tensor::from_vec(&shape, v)
}

fn close(a: &[f32], b: &[f32], what: &str) {
    close_to(a, b, 0.0, 1e-4, what);
}

/// Equal to `rel` of the larger of `a`'s largest magnitude and `floor`.
fn close_to(a: &[f32], b: &[f32], floor: f32, rel: f32, what: &str) {
    assert_eq!(a.len(), b.len(), "{what}: lengths");
    let scale = a.iter().fold(floor, |m, v| m.max(v.abs())).max(1e-6);
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        assert!(
            (x - y).abs() <= rel * scale,
            "{what}[{i}]: fused {x} vs composed {y} (scale {scale})"
        );
    }
}

#[test]
fn batch_listener_matches_the_explicit_per_game_construction() {
    // Train mode (batch-norm statistics of the batch): scores, the impatient
    // hinge and every gradient (listener parameters and the message) of the
    // fused path equal those of per-game candidate lists made of the
    // batch's G copies, game i's own at position i.
    for shares in [false, true] {
        let (m, data, _, mut rng) = tiny(RgConfig {
            candidates: Candidates::Batch,
            listener_shares_encoder: shares,
            ..RgConfig::default()
        });
        let b = m.assemble_shared(&data, &[3, 11, 7, 0], &mut rng);
        let msg = Tensor::uniform(&[4, GOAL_LEN, VOCAB], 0.0, 1.0, &mut rng);
        let run = |stim: Tensor, fused: bool| {
            let mut t = Tape::new();
            let mv = t.input_with_grad(msg.clone());
            let sv = t.input(stim);
            let s = if fused {
                m.listener
                    .forward_shared(&mut t, &m.params, Some(&m.encoder), mv, sv, Mode::Train)
            } else {
                m.listener
                    .forward_with(&mut t, &m.params, Some(&m.encoder), mv, sv, Mode::Train)
            };
            let l = losses::impatient_hinge(&mut t, s, &b.label);
            let scores = t.value(s).data().to_vec();
            let loss = t.value(l).item();
            let g = t.backward(l);
            (scores, loss, g, mv)
        };
        let (sf, lf, gf, mf) = run(b.stimuli.clone(), true);
        let (sc, lc, gc, mc) = run(repeated(&b.stimuli), false);
        close(&sf, &sc, "scores");
        assert!(lf > 0.0, "the untrained hinge is positive");
        close(&[lf], &[lc], "hinge");
        close(
            gf.leaves[&mf].data(),
            gc.leaves[&mc].data(),
            "message gradient",
        );
        assert_eq!(gf.params.len(), gc.params.len());
        assert!(!gf.params.is_empty());
        // to 1e-3 of the largest gradient: behind the two BN1d some tensors'
        // gradients are zero up to cancellation residue (up to ~1e-4 of the
        // largest; the composed path sums G times as many rows)
        let top = gf
            .params
            .values()
            .flat_map(|g| g.data().iter().map(|v| v.abs()))
            .fold(0.0f32, f32::max);
        for (id, g) in &gf.params {
            close_to(
                g.data(),
                gc.params[id].data(),
                top,
                1e-3,
                m.params.name(*id),
            );
        }
    }
}

#[test]
fn batch_game_loss_matches_the_composed_game() {
    // The whole training loss of one game batch (speaker, hinge, lazy,
    // co-occurrence) through RgModel::batch: fused candidates against the
    // per-game construction with the same candidates, same model and RNG.
    let cfg = RgConfig {
        candidates: Candidates::Batch,
        cooccurrence: CoMode::Dual,
        // The lazy term on from the first batch.
        lazy_gate_acc: -1.0,
        ..RgConfig::default()
    };
    let (mut a, data, tok, mut rng) = tiny(cfg.clone());
    let (mut c, _, _, _) = tiny(cfg);
    let fused = a.assemble_shared(&data, &[2, 8, 13, 5], &mut rng);
    let composed = ether::rg::game::Batch {
        speaker_x: fused.speaker_x.clone(),
        stimuli: repeated(&fused.stimuli),
        shared: false,
        label: fused.label.clone(),
        targets: fused.targets.clone(),
        candidates: Vec::new(),
    };
    let (mut sa, mut sc) = (PassStats::default(), PassStats::default());
    a.batch(&data, &tok, &fused, true, &mut sa, &mut rng.clone());
    c.batch(&data, &tok, &composed, true, &mut sc, &mut rng.clone());
    assert!(sa.co > 0.0 && sa.hinge > 0.0);
    close(&[sa.loss as f32], &[sc.loss as f32], "total loss");
    close(&[sa.hinge as f32], &[sc.hinge as f32], "hinge");
    assert_eq!(sa.co, sc.co);
    assert_eq!(sa.correct, sc.correct);
}

#[test]
fn batch_training_pass_uses_k_of_the_batch_and_validation_keeps_k_val() {
    let (mut m, data, tok, mut rng) = tiny(RgConfig {
        candidates: Candidates::Batch,
        ..RgConfig::default()
    });
    let tr = m.pass(&data, &tok, Split::Train, &mut rng);
    // 18 train targets in batches of 4 (a trailing 2 kept): K = 3
    assert_eq!(tr.games, 18);
    assert_eq!(tr.k, 3);
    assert!(tr.loss.is_finite());
    let va = m.pass(&data, &tok, Split::Validation, &mut rng);
    assert_eq!((va.games, va.k), (6, 2));
    // the digest of the sampled game differs from the batch game's
    let (hs, _) = digest(RgConfig::default());
    let (hb, _) = digest(RgConfig {
        candidates: Candidates::Batch,
        ..RgConfig::default()
    });
    assert_ne!(hs, hb);
}

#[test]
fn batch_candidates_refuse_descriptive_and_object_centric() {
    for extra in [
        RgConfig {
            descriptive: true,
            ..RgConfig::default()
        },
        RgConfig {
            object_centric: true,
            ..RgConfig::default()
        },
    ] {
        let cfg = RgConfig {
            candidates: Candidates::Batch,
            ..extra
        };
        let e = cfg.validate().unwrap_err().to_string();
        assert!(e.contains("rg.candidates"), "{e}");
    }
}

#[test]
fn cooccurrence_loss_without_the_prior_is_computed_and_gradient_checked() {
    // ETHER+ `paper`: semantic prior off, co-occurrence on. The speaker
    // still builds λ_w, A and Bv; p_l is the plain softmax; the loss is
    // positive and its gradient (to λ_w, A, Bv and through v) checks.
    let cfg = RgConfig {
        semantic_prior: false,
        cooccurrence: CoMode::Dual,
        ..RgConfig::default()
    };
    let (mut m, data, tok, mut rng) = tiny(cfg.clone());
    assert!(m.speaker.prior.is_some() && !m.speaker.mix_prior);
    for name in [
        "speaker.prior_emb.weight",
        "speaker.prior_a.weight",
        "speaker.prior_b.weight",
    ] {
        assert!(m.params.id(name).is_some(), "{name}");
    }
    let tr = m.pass(&data, &tok, Split::Train, &mut rng);
    assert!(tr.co > 0.0, "co-occurrence loss {}", tr.co);
    let rows = tr.rows("rg");
    let co = rows.iter().find(|(k, _)| k == "rg/cooccurrence").unwrap().1;
    assert!(co > 0.0);
    // p_l without the prior is softmax(z_l)
    let mut t = Tape::no_grad();
    let x = t.input(Tensor::uniform(&[3, 12, 16, 16], 0.0, 1.0, &mut rng));
    let out = m.speaker.forward(
        &mut t,
        &m.params,
        &m.encoder,
        x,
        Mode::Eval,
        MessageMode::Greedy,
        None,
        &mut rng,
    );
    let sm = t.softmax(out.logits[0], 1);
    assert_eq!(t.value(sm).data(), t.value(out.probs[0]).data());
    assert!(out.cos.is_some());
    // directional gradient check of L_co through the speaker (eval mode: no dropout)
    let goals: Vec<[u32; GOAL_LEN]> = (0..3).map(|i| *data.goal(i * 5)).collect();
    let (tg, mk) = losses::cooccurrence_targets(&goals, CoMode::Dual, 0.2, &mut rng);
    let inputs = [Tensor::uniform(&[3, 12, 16, 16], 0.0, 1.0, &mut rng)];
    let f = |t: &mut Tape, p: &Params, v: &[Var]| {
        let out = m.speaker.forward(
            t,
            p,
            &m.encoder,
            v[0],
            Mode::Eval,
            MessageMode::Greedy,
            None,
            &mut ChaCha8Rng::seed_from_u64(0),
        );
        losses::cooccurrence_loss(t, out.cos.unwrap(), tg.clone(), mk.clone(), 100.0)
    };
    let opts = CheckOptions {
        eps: 1e-4,
        ..CheckOptions::default()
    };
    let rep = check_directional(&m.params, &inputs, f, &opts);
    // The loss reaches the visual features and the prior's λ_w, A, Bv only:
    // the decoder, GRU, temperature and listener have no gradient from it,
    // and every tensor on its path must have one and match.
    let on_path = |n: &str| {
        ["speaker.prior_", "speaker.mlp", "enc"]
            .iter()
            .any(|p| n.starts_with(p))
    };
    let lost: Vec<&String> = rep.missing.iter().filter(|n| on_path(n)).collect();
    assert!(
        lost.is_empty(),
        "co-occurrence, prior off: no gradient for {lost:?}"
    );
    for t in ["speaker.prior_emb", "speaker.prior_a", "speaker.prior_b"] {
        assert!(
            rep.per_tensor.iter().any(|(n, _)| n.contains(t)),
            "co-occurrence, prior off: {t} not compared: {rep:?}"
        );
    }
    eprintln!(
        "GRADCHECK co-occurrence, prior off {:.3e} ({} comparisons)",
        rep.max_rel_err, rep.comparisons
    );
    // Explicit tolerances (measured: prior and MLP tensors ≤ 4.5e-3, the
    // encoder's ≤ 6.6e-3, the input direction 8.4e-2): the input and the
    // encoder's directions cross the conv + BN + ReLU kinks at eps 1e-4, as
    // in the encoder checks; the loss's own tensors are held to 1e-2.
    for (n, e) in &rep.per_tensor {
        let tol = if n.contains("speaker.") { 1e-2 } else { 0.1 };
        assert!(
            *e < tol,
            "gradcheck `co-occurrence, prior off` failed on {n}: {e:.3e} >= {tol:.0e}; {rep:?}"
        );
    }
    assert!(rep.comparisons > 0);
}
