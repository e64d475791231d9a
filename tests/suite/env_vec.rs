//! The vectorised env is deterministic: one master seed gives the same
//! trajectories (observations, rewards, outcomes, goals) on 1 and 2
//! threads, and different seeds give different ones. Auto-reset restarts
//! finished envs with prev action/reward 0.

use ether::env::{PaperConfig, VecEnv};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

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
                eat(format!("{:?}{:?}", st.outcome[i], st.picked[i]).len() as u64);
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
