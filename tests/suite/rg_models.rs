//! Speaker and listener of the referential game (spec §4.3–4.4): shapes,
//! STGS with fixed noise (hard forward = one-hot of the argmax, gradient =
//! the soft path's), greedy eval messages, and a directional gradient check
//! through speaker → listener → impatient hinge at tiny sizes.

use autodiff::gradcheck::{check_directional, CheckOptions};
use autodiff::{Params, Tape, Tensor, Var};
use ether::env::tokenizer::{EOS, GOAL_LEN, VOCAB};
use ether::nets::encoder::Encoder;
use ether::rg::speaker::argmax;
use ether::rg::{Listener, MessageMode, RgConfig, Speaker};
use nn::Mode;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// Tiny sizes: 12 × 16 × 16 stimuli.
fn tiny_cfg() -> RgConfig {
    RgConfig {
        speaker_mlp: vec![8, 6],
        token_embed: 5,
        speaker_hidden: 7,
        listener_channels: [2, 3, 3],
        listener_converter: [5, 4, 6],
        listener_embed: 4,
        ..RgConfig::default()
    }
}

struct Game {
    p: Params,
    enc: Encoder,
    sp: Speaker,
    li: Listener,
}

fn game(cfg: &RgConfig, side: usize) -> Game {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let mut p = Params::new();
    let enc = Encoder::new(12, [2, 2, 3], &mut p, "enc", &mut rng);
    let s = enc.out_side(side);
    let sp = Speaker::new(cfg, 3 * s * s, &mut p, "speaker", &mut rng);
    let li = Listener::new_with(cfg, 12, side, &enc, &mut p, "listener", &mut rng);
    Game { p, enc, sp, li }
}

fn rnd(shape: &[usize], seed: u64) -> Tensor {
    Tensor::uniform(shape, 0.0, 1.0, &mut ChaCha8Rng::seed_from_u64(seed))
}

#[test]
fn shapes_follow_the_spec_at_full_size() {
    let cfg = RgConfig::default();
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut p = Params::new();
    let enc = Encoder::new(12, [32, 32, 64], &mut p, "enc", &mut rng);
    let sp = Speaker::new(&cfg, 3136, &mut p, "speaker", &mut rng);
    let li = Listener::new(&cfg, 12, 56, &mut p, "listener", &mut rng);
    let (g, k1) = (2, 3);
    let mut t = Tape::no_grad();
    let x = t.input(rnd(&[g, 12, 56, 56], 1));
    let noise = Speaker::draw_noise(g, &mut rng);
    let out = sp.forward(
        &mut t,
        &p,
        &enc,
        x,
        Mode::Train,
        MessageMode::Stgs(&noise),
        None,
        &mut rng,
    );
    assert_eq!(t.shape(out.message), &[g, GOAL_LEN, VOCAB]);
    assert_eq!(out.logits.len(), GOAL_LEN);
    assert_eq!(t.shape(out.logits[0]), &[g, VOCAB]);
    assert_eq!(t.shape(out.tau[0]), &[g, 1]);
    assert_eq!(t.shape(out.cos.unwrap()), &[g, VOCAB]);
    let stim = t.input(rnd(&[g * k1, 12, 56, 56], 2));
    let s = li.forward(&mut t, &p, out.message, stim, Mode::Train);
    assert_eq!(t.shape(s), &[g, GOAL_LEN, k1]);
    // spec §4.4 sizes: 26 → 13 → 7, flatten 6272
    assert_eq!(
        p.get(p.id("listener.convert0.weight").unwrap()).shape(),
        &[32, 6272]
    );
    assert_eq!(
        p.get(p.id("speaker.mlp.0.linear.weight").unwrap()).shape(),
        &[1024, 3136]
    );
    for tau in &out.tau {
        // τ = 1/(softplus + 0.2) lies in (0, 5)
        assert!(t.value(*tau).data().iter().all(|&v| v > 0.0 && v < 5.0));
    }
}

#[test]
fn stgs_forward_is_onehot_of_the_argmax_and_ids_mask_after_eos() {
    let cfg = tiny_cfg();
    let g = game(&cfg, 16);
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let b = 4;
    let noise = Speaker::draw_noise(b, &mut rng);
    let mut t = Tape::new();
    let x = t.input(rnd(&[b, 12, 16, 16], 9));
    let out = g.sp.forward(
        &mut t,
        &g.p,
        &g.enc,
        x,
        Mode::Train,
        MessageMode::Stgs(&noise),
        None,
        &mut rng,
    );
    let m = t.value(out.message).data().to_vec();
    for l in 0..GOAL_LEN {
        let lp = t.value(out.logp[l]).data();
        let tau = t.value(out.tau[l]).data();
        for i in 0..b {
            let z: Vec<f32> = (0..VOCAB)
                .map(|w| (lp[i * VOCAB + w] + noise[l].data()[i * VOCAB + w]) / tau[i])
                .collect();
            let row = &m[(i * GOAL_LEN + l) * VOCAB..][..VOCAB];
            let hot = argmax(&z);
            for (w, &v) in row.iter().enumerate() {
                assert_eq!(v, if w == hot { 1.0 } else { 0.0 });
            }
            assert_eq!(
                out.ids[i][l] as usize == argmax(&lp[i * VOCAB..][..VOCAB]),
                {
                    let first_eos = (0..l).any(|k| out.ids[i][k] == EOS);
                    !first_eos || out.ids[i][l] == EOS
                }
            );
        }
    }
    for row in &out.ids {
        if let Some(k) = row.iter().position(|&w| w == EOS) {
            assert!(row[k..].iter().all(|&w| w == EOS));
        }
    }
}

/// The listener's hinge on the speaker's message (`compose_st`: rebuild STGS from primitives).
#[allow(clippy::too_many_arguments)]
fn hinge_of(
    g: &Game,
    p: &Params,
    t: &mut Tape,
    x: Var,
    stim: Var,
    mode: MessageMode,
    compose_st: bool,
    teacher: Option<&[u32]>,
) -> Var {
    let mut rng = ChaCha8Rng::seed_from_u64(11); // dropout masks: same every call
    let out =
        g.sp.forward(t, p, &g.enc, x, Mode::Train, mode, teacher, &mut rng);
    let mut msg = out.message;
    if compose_st {
        // hard + soft − detach(soft): the straight-through estimator from primitives
        let b = t.shape(msg)[0];
        let flat = t.reshape(msg, &[b * GOAL_LEN, VOCAB]);
        let hard = t.argmax_one_hot(flat);
        let stop = t.detach(flat);
        let d = t.sub(flat, stop);
        let y = t.add(d, hard);
        msg = t.reshape(y, &[b, GOAL_LEN, VOCAB]);
    }
    let s =
        g.li.forward_with(t, p, Some(&g.enc), msg, stim, Mode::Train);
    let h = t.hinge_impatient(s, &[1, 0, 2]);
    t.mean_all(h)
}

#[test]
fn stgs_gradient_is_the_soft_paths() {
    let cfg = tiny_cfg();
    let g = game(&cfg, 16);
    let noise = Speaker::draw_noise(3, &mut ChaCha8Rng::seed_from_u64(2));
    let grads = |st: bool| {
        let mut t = Tape::new();
        let x = t.input(rnd(&[3, 12, 16, 16], 4));
        let stim = t.input(rnd(&[9, 12, 16, 16], 5));
        let mode = if st {
            MessageMode::Stgs(&noise)
        } else {
            MessageMode::Soft(&noise)
        };
        let loss = hinge_of(&g, &g.p, &mut t, x, stim, mode, !st, None);
        (t.value(loss).item(), t.backward(loss))
    };
    let (la, ga) = grads(true);
    let (lb, gb) = grads(false);
    assert_eq!(la, lb);
    let mut worst = 0.0f32;
    let mut speaker_grad = 0.0f32;
    for (id, a) in &ga.params {
        let b = gb.param(*id).expect("same parameters reached");
        let scale = a.data().iter().fold(1e-6f32, |m, v| m.max(v.abs()));
        worst = worst.max(a.max_abs_diff(b) / scale);
        if g.p.name(*id).starts_with("speaker.temperature") {
            speaker_grad += a.data().iter().map(|v| v.abs()).sum::<f32>();
        }
    }
    eprintln!("STGS vs composed straight-through: worst rel diff {worst:.3e}");
    assert!(
        worst < 1e-5,
        "STGS gradient differs from the composed soft path: {worst}"
    );
    assert!(speaker_grad > 0.0, "the temperature head gets a gradient");
}

#[test]
fn shared_encoder_listener_has_no_cnn_and_sizes_the_converter_from_e() {
    let cfg = RgConfig {
        listener_shares_encoder: true,
        ..RgConfig::default()
    };
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut p = Params::new();
    let enc = Encoder::new(12, [32, 32, 64], &mut p, "enc", &mut rng);
    let li = Listener::new_with(&cfg, 12, 56, &enc, &mut p, "listener", &mut rng);
    assert!(li.convs.is_empty() && p.id("listener.conv0.weight").is_none());
    assert_eq!(
        p.get(p.id("listener.convert0.weight").unwrap()).shape(),
        &[64, 3136]
    );
    assert_eq!(
        p.get(p.id("listener.convert1.weight").unwrap()).shape(),
        &[256, 64]
    );
}

#[test]
fn eval_message_is_greedy_onehot() {
    let cfg = tiny_cfg();
    let g = game(&cfg, 16);
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let mut t = Tape::no_grad();
    let x = t.input(rnd(&[3, 12, 16, 16], 4));
    let out = g.sp.forward(
        &mut t,
        &g.p,
        &g.enc,
        x,
        Mode::Eval,
        MessageMode::Greedy,
        None,
        &mut rng,
    );
    let m = t.value(out.message).data();
    for (i, row) in out.ids.iter().enumerate() {
        for (l, &w) in row.iter().enumerate() {
            let r = &m[(i * GOAL_LEN + l) * VOCAB..][..VOCAB];
            assert_eq!(argmax(r), w as usize);
            assert_eq!(r.iter().sum::<f32>(), 1.0);
        }
    }
    // teacher forcing changes the inputs, hence later logits
    let goals: Vec<u32> = (0..3 * GOAL_LEN).map(|k| 2 + (k as u32 * 7) % 40).collect();
    let tf = g.sp.forward(
        &mut t,
        &g.p,
        &g.enc,
        x,
        Mode::Eval,
        MessageMode::Greedy,
        Some(&goals),
        &mut rng,
    );
    assert_eq!(t.value(tf.logits[0]), t.value(out.logits[0]));
    assert_ne!(t.value(tf.logits[3]), t.value(out.logits[3]));
}

#[test]
fn game_gradient_directional_speaker_listener_hinge() {
    // Soft Gumbel messages: the piecewise-constant hard forward has no finite
    // difference, and STGS's gradient is the soft path's (test above). The
    // GRU inputs are teacher-forced for the same reason (greedy ids are argmaxes).
    let teacher: Vec<u32> = (0..3 * GOAL_LEN).map(|k| 2 + (k as u32 * 5) % 50).collect();
    for (seed, descriptive, shares) in [(1u64, false, false), (2, true, false), (3, false, true)] {
        let cfg = RgConfig {
            descriptive,
            listener_shares_encoder: shares,
            ..tiny_cfg()
        };
        let g = game(&cfg, 16);
        let noise = Speaker::draw_noise(3, &mut ChaCha8Rng::seed_from_u64(seed));
        let inputs = [rnd(&[3, 12, 16, 16], 4), rnd(&[9, 12, 16, 16], 5)];
        let f = |t: &mut Tape, p: &Params, v: &[Var]| {
            hinge_of(
                &g,
                p,
                t,
                v[0],
                v[1],
                MessageMode::Soft(&noise),
                false,
                Some(&teacher),
            )
        };
        // eps 1e-4: at 1e-3 a ReLU / hinge kink lies inside the step. One
        // direction per tensor (66 of them): the small ones (BN β, biases,
        // directional derivatives ~1e-4) carry absolute numeric errors of
        // ~2e-4 from kinks and f32 noise (per-tensor errors up to 1.7 against
        // the largest derivative's 1e-3 floor), so this check runs with an
        // explicit absolute floor of 5e-3 and tolerance 0.5 (the big conv
        // weights' directions cross kinks too: 3.6e-1 on enc.conv0.weight with
        // descriptive messages): it catches a tensor without gradient, a
        // non-finite one, one off by a factor 2 and a small one off by more
        // than 2.5e-3. Weak, and said so: the op checks carry the precision.
        //
        // The temperature head (`speaker.temperature.*`) is held out of this
        // assertion by name (and printed): its directional derivatives here
        // (analytic −6.8e-4 against numeric −1.5e-3 for seed 1, 4.1e-4
        // against −2.7e-3 for seed 2) are of the size of the kinks' and
        // f32's numeric error after the listener. Its gradient is checked
        // alone, at the default tolerance, in
        // `temperature_head_gradient_matches_finite_differences`.
        let opts = CheckOptions {
            seed,
            eps: 1e-4,
            abs_floor: 5e-3,
            tol: 0.5,
            ..CheckOptions::default()
        };
        let what = format!(
            "rg_game speaker→listener→hinge descriptive={descriptive} shared_encoder={shares}"
        );
        let rep = check_directional(&g.p, &inputs, f, &opts);
        assert!(
            rep.missing.is_empty(),
            "{what}: no gradient for {:?}",
            rep.missing
        );
        assert!(rep.comparisons > 30, "{what}: {rep:?}");
        let held_out = |n: &str| n.starts_with("param speaker.temperature");
        for (name, e) in &rep.per_tensor {
            if held_out(name) {
                eprintln!("GRADCHECK {what} held out (checked alone) {name} {e:.3e}");
            } else {
                assert!(
                    *e < opts.tol,
                    "gradcheck `{what}` failed on {name}: {e:.3e}; {rep:?}"
                );
            }
        }
    }
}

/// The temperature head alone, where nothing else is in the way: teacher-forced
/// soft Gumbel messages scored by a fixed linear read-out (smooth in τ, no
/// ReLU or hinge after the message). The whole-game check above holds this
/// head out, because its directional derivatives (~1e-3) are of the size of
/// the kinks' and f32's numeric error there; here its gradient must match
/// finite differences at the default tolerance.
#[test]
fn temperature_head_gradient_matches_finite_differences() {
    let teacher: Vec<u32> = (0..3 * GOAL_LEN).map(|k| 2 + (k as u32 * 7) % 50).collect();
    for seed in [1u64, 2, 3] {
        let g = game(&tiny_cfg(), 16);
        let noise = Speaker::draw_noise(3, &mut ChaCha8Rng::seed_from_u64(seed));
        let readout = Tensor::uniform(
            &[3, GOAL_LEN, VOCAB],
            -1.0,
            1.0,
            &mut ChaCha8Rng::seed_from_u64(seed + 100),
        );
        let f = |t: &mut Tape, p: &Params, v: &[Var]| {
            let mut rng = ChaCha8Rng::seed_from_u64(11);
            let out = g.sp.forward(
                t,
                p,
                &g.enc,
                v[0],
                Mode::Train,
                MessageMode::Soft(&noise),
                Some(&teacher),
                &mut rng,
            );
            let w = t.input(readout.clone());
            let y = t.mul(out.message, w);
            t.sum_all(y)
        };
        let opts = CheckOptions {
            seed,
            ..CheckOptions::default()
        };
        let rep = check_directional(&g.p, &[rnd(&[3, 12, 16, 16], 4)], f, &opts);
        let temp: Vec<_> = rep
            .per_tensor
            .iter()
            .filter(|(n, _)| n.starts_with("param speaker.temperature"))
            .collect();
        assert_eq!(temp.len(), 1, "the head's weight (it has no bias): {rep:?}");
        for (name, e) in temp {
            eprintln!("temperature head, seed {seed}: {name} rel err {e:.3e}");
            assert!(*e < opts.tol, "{name}: {e:.3e} (seed {seed}); {rep:?}");
        }
    }
}
