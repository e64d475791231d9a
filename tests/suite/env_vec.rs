//! The vectorised env is deterministic: one master seed gives the same
//! trajectories (observations, rewards, outcomes, goals) on 1 and 2
//! threads, and different seeds give different ones. Auto-reset restarts
//! finished envs with prev action/reward 0.

use ether::env::{Color, Kind, Obj, Outcome, PaperConfig, VecEnv};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The outcome by value (0 = still running).
fn outcome_code(o: Option<Outcome>) -> u64 {
    match o {
        None => 0,
        Some(Outcome::Success) => 1,
        Some(Outcome::WrongPickup) => 2,
        Some(Outcome::Timeout) => 3,
    }
}

/// The picked object by value: kind and colour (0 = nothing picked).
fn picked_code(p: Option<Obj>) -> u64 {
    p.map_or(0, |o| 1 + ((o.kind as u64) << 8 | o.color as u64))
}

/// Runs `steps` random steps and folds everything observable into a
/// digest (FNV-1a over the bits), plus counts finished episodes.
fn run(threads: usize, seed: u64, steps: usize) -> (u64, usize) {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .expect("thread pool");
    pool.install(|| {
        let n = 8;
        let mut venv = VecEnv::new(PaperConfig::default(), n, seed);
        let mut policy = ChaCha8Rng::seed_from_u64(99);
        let mut obs = vec![0f32; n * venv.obs_len()];
        let mut goals = vec![0u32; n * 10];
        let mut sym = vec![0u8; n * 147];
        let (mut prev_a, mut prev_r) = (vec![0u8; n], vec![0f32; n]);
        let mut h: u64 = 0xcbf2_9ce4_8422_2325;
        let mut eat = |x: u64| h = (h ^ x).wrapping_mul(0x0100_0000_01b3);
        let mut episodes = 0;
        for _ in 0..steps {
            let actions: Vec<usize> = (0..n).map(|_| policy.random_range(0..7)).collect();
            let st = venv.step(&actions).clone();
            for i in 0..n {
                eat(st.reward[i].to_bits());
                eat(st.done[i] as u64);
                eat(outcome_code(st.outcome[i]));
                eat(picked_code(st.picked[i]));
                if st.done[i] {
                    episodes += 1;
                    eat(st.episode_len[i] as u64);
                }
            }
            venv.write_obs(&mut obs);
            venv.write_goals(&mut goals);
            venv.write_symbolic(&mut sym);
            venv.write_prev_actions(&mut prev_a);
            venv.write_prev_rewards(&mut prev_r);
            for i in 0..n {
                if st.done[i] {
                    assert_eq!(
                        (prev_a[i], prev_r[i]),
                        (0, 0.0),
                        "auto-reset clears prev action/reward"
                    );
                } else {
                    assert_eq!(prev_a[i] as usize, actions[i]);
                }
            }
            obs.iter().for_each(|v| eat(v.to_bits() as u64));
            goals.iter().for_each(|&g| eat(g as u64));
            sym.iter().for_each(|&b| eat(b as u64));
        }
        (h, episodes)
    })
}

#[test]
fn same_seed_same_trajectories_on_1_and_2_threads() {
    let (a, ea) = run(1, 42, 300);
    let (b, eb) = run(2, 42, 300);
    assert_eq!(a, b, "thread count changed the trajectories");
    assert_eq!(ea, eb);
    assert!(ea > 50, "random policy finished only {ea} episodes");
    let (c, _) = run(2, 43, 300);
    assert_ne!(a, c, "the master seed has no effect");
}

/// The digest tells every outcome and every object apart, also those whose
/// names have the same length (a purple and a yellow ball, a key and a box),
/// which a digest of the debug string's length did not.
#[test]
fn digest_codes_tell_apart_every_outcome_and_object() {
    let mut objs = vec![None];
    for kind in [Kind::Key, Kind::Ball, Kind::Box] {
        for color in Color::ALL {
            objs.push(Some(Obj { kind, color }));
        }
    }
    let codes: std::collections::HashSet<u64> = objs.iter().map(|&o| picked_code(o)).collect();
    assert_eq!(codes.len(), objs.len(), "two objects share a digest code");
    let outs = [
        None,
        Some(Outcome::Success),
        Some(Outcome::WrongPickup),
        Some(Outcome::Timeout),
    ];
    let codes: std::collections::HashSet<u64> = outs.iter().map(|&o| outcome_code(o)).collect();
    assert_eq!(codes.len(), outs.len(), "two outcomes share a digest code");
}
