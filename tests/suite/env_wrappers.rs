//! The paper's wrappers (ether-algorithms §1–2): one pickup per episode,
//! the 40-step limit as terminal timeout, outcome classes, frame stack at
//! reset and after steps (oldest first, /255), previous action/reward,
//! symbolic view of the same frame, 64 x 64 resize, and the goal tokeniser.

use ether::env::mission::Mission;
use ether::env::tokenizer::{Tokenizer, EOS, GOAL_LEN};
use ether::env::world::{Color, Kind, Obj, Pos, World};
use ether::env::wrappers::Shared;
use ether::env::{
    Action, Description, Outcome, PaperConfig, PaperEnv, PickupDist, SelectBy, TileAtlas,
};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// Agent at (3, 3) facing east at a red key; a blue ball to its north.
fn level(strict: bool) -> PickupDist {
    let mut w = World::empty_room();
    w.set(Pos::new(4, 3), Some(Obj::new(Kind::Key, Color::Red)));
    w.set(Pos::new(3, 2), Some(Obj::new(Kind::Ball, Color::Blue)));
    PickupDist::new(
        w,
        Description::of(Obj::new(Kind::Ball, Color::Blue), SelectBy::Both),
        strict,
    )
}

fn env(cfg: PaperConfig) -> PaperEnv {
    let mut e = PaperEnv::new(Shared::new(cfg), ChaCha8Rng::seed_from_u64(5));
    e.reset_to(level(false));
    e
}

#[test]
fn one_pickup_ends_on_a_wrong_pickup() {
    let mut e = env(PaperConfig::default());
    let t = e.step(Action::Pickup);
    assert!(t.done);
    assert_eq!(t.outcome, Some(Outcome::WrongPickup));
    assert_eq!(t.picked, Some(Obj::new(Kind::Key, Color::Red)));
    assert_eq!(t.reward, 0.0);
    // without the wrapper the lenient level just goes on
    let mut e = env(PaperConfig {
        one_pickup: false,
        ..PaperConfig::default()
    });
    let t = e.step(Action::Pickup);
    assert!(!t.done && t.outcome.is_none());
    assert_eq!(t.picked, Some(Obj::new(Kind::Key, Color::Red)));
}

#[test]
fn success_reward_and_outcome() {
    let mut e = env(PaperConfig::default());
    assert!(!e.step(Action::Left).done);
    let t = e.step(Action::Pickup);
    assert_eq!(t.outcome, Some(Outcome::Success));
    assert_eq!(t.reward, 1.0 - 0.9 * (2.0 / 49.0));
    assert_eq!(t.picked, Some(Obj::new(Kind::Ball, Color::Blue)));
}

#[test]
fn time_limit_is_a_terminal_timeout() {
    let mut e = env(PaperConfig::default());
    for i in 1..40 {
        let t = e.step(Action::Done);
        assert!(!t.done, "ended early at step {i}");
    }
    let t = e.step(Action::Done);
    assert!(t.done && t.episode_step == 40);
    assert_eq!(t.outcome, Some(Outcome::Timeout));
    // no wrapper limit: the level's own truncation at 49 is the timeout
    let mut e = env(PaperConfig {
        time_limit: None,
        ..PaperConfig::default()
    });
    let ends: Vec<u32> = (0..49)
        .map(|_| e.step(Action::Done))
        .filter(|t| t.done)
        .map(|t| t.episode_step)
        .collect();
    assert_eq!(ends, vec![49]);
}

#[test]
fn strict_wrong_pickup_is_a_wrong_pickup() {
    let mut e = env(PaperConfig {
        one_pickup: false,
        strict: true,
        ..PaperConfig::default()
    });
    e.reset_to(level(true));
    let t = e.step(Action::Pickup);
    assert_eq!(t.outcome, Some(Outcome::WrongPickup));
}

/// The current frame rendered independently (HWC) and converted to CHW /255.
fn expected_frame(e: &PaperEnv, atlas: &TileAtlas) -> Vec<f32> {
    let mut hwc = vec![0u8; atlas.view_bytes()];
    atlas.render_view_hwc(&e.level().view().encoded(), &mut hwc);
    let s = atlas.view_px();
    let mut chw = vec![0f32; hwc.len()];
    for p in 0..s * s {
        for c in 0..3 {
            chw[c * s * s + p] = hwc[p * 3 + c] as f32 / 255.0;
        }
    }
    chw
}

#[test]
fn frame_stack_fills_at_reset_and_keeps_oldest_first() {
    let cfg = PaperConfig::default();
    let atlas = TileAtlas::new(8);
    let mut e = env(cfg.clone());
    let fl = 3 * 56 * 56;
    let mut obs = vec![0f32; cfg.obs_len()];
    assert_eq!(obs.len(), 12 * 56 * 56);
    e.write_obs(&mut obs);
    let f0 = expected_frame(&e, &atlas);
    for k in 0..4 {
        assert_eq!(&obs[k * fl..(k + 1) * fl], &f0[..], "reset frame {k}");
    }
    assert_eq!((e.prev_action(), e.prev_reward()), (0, 0.0));
    let mut frames = vec![f0];
    for a in [
        Action::Right,
        Action::Right,
        Action::Forward,
        Action::Left,
        Action::Left,
    ] {
        e.step(a);
        frames.push(expected_frame(&e, &atlas));
        assert_eq!(e.prev_action(), a as u8);
        assert_eq!(&e.symbolic()[..], &e.level().view().encoded()[..]);
        e.write_obs(&mut obs);
        let n = frames.len();
        for k in 0..4 {
            // slot k holds frame n-4+k, clamped to the first frame
            let want = &frames[(n + k).saturating_sub(4)];
            assert_eq!(
                &obs[k * fl..(k + 1) * fl],
                &want[..],
                "after {} steps, slot {k}",
                n - 1
            );
        }
    }
    assert!(obs.iter().all(|v| (0.0..=1.0).contains(v)));
}

#[test]
fn final_observation_survives_the_reset() {
    let cfg = PaperConfig::default();
    let atlas = TileAtlas::new(8);
    let mut e = env(cfg.clone());
    e.step(Action::Pickup);
    let last = expected_frame(&e, &atlas);
    e.reset();
    let mut obs = vec![0f32; cfg.obs_len()];
    e.write_last_episode_obs(&mut obs);
    assert_eq!(&obs[obs.len() - last.len()..], &last[..]);
}

#[test]
fn resize_to_64_keeps_the_stack_shape() {
    let cfg = PaperConfig {
        obs_size: 64,
        ..PaperConfig::default()
    };
    let e = env(cfg.clone());
    let mut obs = vec![0f32; cfg.obs_len()];
    assert_eq!(obs.len(), 12 * 64 * 64);
    e.write_obs(&mut obs);
    // top-left pixel of every frame: the hidden/wall tile's corner, within [0, 1]
    assert!(obs.iter().all(|v| (0.0..=1.0).contains(v)));
    let mean: f32 = obs.iter().sum::<f32>() / obs.len() as f32;
    let native = env(PaperConfig::default());
    let mut o56 = vec![0f32; PaperConfig::default().obs_len()];
    native.write_obs(&mut o56);
    let mean56: f32 = o56.iter().sum::<f32>() / o56.len() as f32;
    assert!(
        (mean - mean56).abs() < 0.01,
        "resize changes the mean brightness: {mean} vs {mean56}"
    );
    // Pixel by pixel: a bilinear resize with half-pixel centres (edge
    // clamped) of the native frame, computed here in f64. Orientation
    // matters: the reference of the mirrored or transposed frame differs.
    let (src, dst) = (56usize, 64usize);
    let tap = |o: usize| {
        let s = ((o as f64 + 0.5) * src as f64 / dst as f64 - 0.5).max(0.0);
        let i0 = (s.floor() as usize).min(src - 1);
        (i0, (i0 + 1).min(src - 1), s - i0 as f64)
    };
    let bilinear = |plane: &[f32], at: &dyn Fn(usize, usize) -> usize, oy: usize, ox: usize| {
        let ((y0, y1, wy), (x0, x1, wx)) = (tap(oy), tap(ox));
        let p = |y, x| plane[at(y, x)] as f64;
        let top = p(y0, x0) * (1.0 - wx) + p(y0, x1) * wx;
        let bot = p(y1, x0) * (1.0 - wx) + p(y1, x1) * wx;
        top * (1.0 - wy) + bot * wy
    };
    let upright = |y: usize, x: usize| y * src + x;
    let mirrored = |y: usize, x: usize| y * src + (src - 1 - x);
    let transposed = |y: usize, x: usize| x * src + y;
    let mut worst = [0f64; 3];
    for plane in 0..12 {
        let (from, to) = (
            &o56[plane * src * src..][..src * src],
            &obs[plane * dst * dst..][..dst * dst],
        );
        for oy in 0..dst {
            for ox in 0..dst {
                let got = to[oy * dst + ox] as f64;
                assert!(got.is_finite(), "plane {plane} ({oy}, {ox}) = {got}");
                for (k, at) in [
                    &upright as &dyn Fn(usize, usize) -> usize,
                    &mirrored,
                    &transposed,
                ]
                .into_iter()
                .enumerate()
                {
                    worst[k] = worst[k].max((got - bilinear(from, at, oy, ox)).abs());
                }
            }
        }
    }
    assert!(
        worst[0] < 1e-5,
        "resize differs from bilinear by {:e}",
        worst[0]
    );
    assert!(
        worst[1] > 0.1 && worst[2] > 0.1,
        "the frame is too symmetric to tell a mirrored or transposed resize apart: {worst:?}"
    );
}

#[test]
fn goal_tokens_round_trip() {
    let t = Tokenizer::default();
    for m in Mission::all_strings() {
        let ids = t.encode(&m).expect("mission words are in the vocabulary");
        let n = m.split(' ').count();
        assert!(
            ids[..n].iter().all(|&i| (2..=46).contains(&i)),
            "{m}: {ids:?}"
        );
        assert!(ids[n..].iter().all(|&i| i == EOS));
        assert_eq!(t.decode(&ids), m);
    }
    let bug = Tokenizer::new(true);
    let ids = bug.encode("pick up the red ball").expect("encodes");
    assert_eq!(bug.decode(&ids), "pick up the red");
    assert!(t.encode("pick up the shiny ball").is_err());
    assert!(t.encode(&["a"; GOAL_LEN].join(" ")).is_err());
    // a generated env carries its mission's ids
    let e = env(PaperConfig::default());
    assert_eq!(t.decode(e.goal()), e.level().mission.text);
}
