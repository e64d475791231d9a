//! N wrapped envs stepped in parallel with rayon, with auto-reset, for the
//! actor loop (ether-algorithms §7.1). Each env owns its RNG stream,
//! derived from one master seed by [`stream_seed`], and envs are stepped
//! independently, so trajectories do not depend on the thread count.
//!
//! Per-step results land in contiguous per-field vectors ([`VecStep`]);
//! observations are written on request into one `[N, 3K, S, S]` f32
//! buffer. Parallelism is whatever rayon pool the caller runs in (use
//! `ThreadPool::install` to pin a thread count). To expose a new per-env
//! quantity, add a field to [`VecStep`] and fill it in [`VecEnv::step`].

use super::tokenizer::GOAL_LEN;
use super::view::VIEW_BYTES;
use super::world::{Action, Obj};
use super::wrappers::{Outcome, PaperConfig, PaperEnv, Shared, Transition};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use std::sync::Arc;

/// SplitMix64 finaliser: a fixed bijective 64-bit mixer.
fn mix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// Sub-seed for component `name`, instance `index`, of a run with seed
/// `master`: FNV-1a of the name, then SplitMix64 mixing. Adding components
/// never shifts the seeds of others.
pub fn stream_seed(master: u64, name: &str, index: u64) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in name.bytes() {
        h = (h ^ b as u64).wrapping_mul(0x0100_0000_01b3);
    }
    mix64(mix64(master ^ h) ^ mix64(index))
}

/// Results of one vectorised step, one entry per env (index order).
#[derive(Clone, Debug, Default)]
pub struct VecStep {
    /// Env reward of the step.
    pub reward: Vec<f64>,
    /// The episode ended at this step (the env has been reset since).
    pub done: Vec<bool>,
    /// Outcome of the finished episode (`Some` iff `done`).
    pub outcome: Vec<Option<Outcome>>,
    /// Object picked up at this step, if any.
    pub picked: Vec<Option<Obj>>,
    /// Length of the finished episode (0 where not `done`).
    pub episode_len: Vec<u32>,
}

/// N [`PaperEnv`]s with auto-reset.
pub struct VecEnv {
    shared: Arc<Shared>,
    envs: Vec<PaperEnv>,
    last: VecStep,
    /// Per-env transitions of the last step (reused, no per-step allocation).
    trans: Vec<Transition>,
    /// Finished episodes' final symbolic views, `[N, 7, 7, 3]` (valid where `done`).
    final_symbolic: Vec<u8>,
}

impl VecEnv {
    /// `n` envs, env `i` seeded with `stream_seed(master_seed, "env", i)`.
    pub fn new(cfg: PaperConfig, n: usize, master_seed: u64) -> VecEnv {
        let shared = Shared::new(cfg);
        let envs = (0..n)
            .map(|i| {
                let rng = ChaCha8Rng::seed_from_u64(stream_seed(master_seed, "env", i as u64));
                PaperEnv::new(shared.clone(), rng)
            })
            .collect();
        VecEnv {
            shared,
            envs,
            last: VecStep {
                reward: vec![0.0; n],
                done: vec![false; n],
                outcome: vec![None; n],
                picked: vec![None; n],
                episode_len: vec![0; n],
            },
            final_symbolic: vec![0; n * VIEW_BYTES],
            trans: vec![
                Transition {
                    reward: 0.0,
                    done: false,
                    outcome: None,
                    picked: None,
                    episode_step: 0,
                };
                n
            ],
        }
    }

    /// Number of envs.
    pub fn len(&self) -> usize {
        self.envs.len()
    }

    pub fn is_empty(&self) -> bool {
        self.envs.is_empty()
    }

    /// Settings.
    pub fn config(&self) -> &PaperConfig {
        &self.shared.cfg
    }

    /// f32 elements of one env's observation (`3K * S * S`).
    pub fn obs_len(&self) -> usize {
        self.shared.cfg.obs_len()
    }

    /// Steps every env with its action (ids 0..=6); envs whose episode
    /// ends are reset at once, so the next observation of such an env is
    /// its new episode's first.
    ///
    /// # Panics
    /// If `actions.len() != self.len()` or an id is >= 7.
    #[track_caller]
    pub fn step(&mut self, actions: &[usize]) -> &VecStep {
        assert_eq!(
            actions.len(),
            self.envs.len(),
            "VecEnv::step: {} actions for {} envs",
            actions.len(),
            self.envs.len()
        );
        if let Some(&a) = actions.iter().find(|&&a| a >= Action::COUNT) {
            panic!("VecEnv::step: action id {a} >= 7");
        }
        self.envs
            .par_iter_mut()
            .zip(self.final_symbolic.par_chunks_mut(VIEW_BYTES))
            .zip(self.trans.par_iter_mut())
            .zip(actions.par_iter())
            .with_min_len(4)
            .for_each(|(((env, fin), tr), &a)| {
                let t = env.step(Action::from_id(a).expect("checked above"));
                if t.done {
                    fin.copy_from_slice(env.symbolic());
                    env.reset();
                }
                *tr = t;
            });
        for (i, t) in self.trans.iter().enumerate() {
            self.last.reward[i] = t.reward;
            self.last.done[i] = t.done;
            self.last.outcome[i] = t.outcome;
            self.last.picked[i] = t.picked;
            self.last.episode_len[i] = if t.done { t.episode_step } else { 0 };
        }
        &self.last
    }

    /// The last step's results.
    pub fn last_step(&self) -> &VecStep {
        &self.last
    }

    /// Writes all observations, `[N, 3K, S, S]` f32 in [0, 1], oldest
    /// frame first (parallel over envs).
    ///
    /// # Panics
    /// If `out.len() != N * obs_len()`.
    #[track_caller]
    pub fn write_obs(&self, out: &mut [f32]) {
        let n = self.obs_len();
        assert_eq!(
            out.len(),
            self.envs.len() * n,
            "VecEnv::write_obs: buffer of {} floats, [{}, {}] needs {}",
            out.len(),
            self.envs.len(),
            n,
            self.envs.len() * n
        );
        out.par_chunks_mut(n)
            .zip(self.envs.par_iter())
            .for_each(|(o, env)| env.write_obs(o));
    }

    /// Writes the final observation `[3K, S, S]` of env `i`'s last finished
    /// episode (use where `done[i]`, before stepping again).
    #[track_caller]
    pub fn write_final_obs(&self, i: usize, out: &mut [f32]) {
        self.envs[i].write_last_episode_obs(out);
    }

    /// Symbolic views of the current frames, `[N, 7, 7, 3]` u8.
    pub fn write_symbolic(&self, out: &mut [u8]) {
        for (o, env) in out.chunks_exact_mut(VIEW_BYTES).zip(&self.envs) {
            o.copy_from_slice(env.symbolic());
        }
    }

    /// Final symbolic view of env `i`'s last finished episode.
    pub fn final_symbolic(&self, i: usize) -> &[u8] {
        &self.final_symbolic[i * VIEW_BYTES..(i + 1) * VIEW_BYTES]
    }

    /// Goal ids of the current episodes, `[N, 10]`.
    pub fn write_goals(&self, out: &mut [u32]) {
        for (o, env) in out.chunks_exact_mut(GOAL_LEN).zip(&self.envs) {
            o.copy_from_slice(env.goal());
        }
    }

    /// Previous action ids `[N]` (0 right after a reset).
    pub fn write_prev_actions(&self, out: &mut [u8]) {
        for (o, env) in out.iter_mut().zip(&self.envs) {
            *o = env.prev_action();
        }
    }

    /// Previous rewards `[N]` (0 right after a reset).
    pub fn write_prev_rewards(&self, out: &mut [f32]) {
        for (o, env) in out.iter_mut().zip(&self.envs) {
            *o = env.prev_reward();
        }
    }

    /// Env `i` (mission text, world state, frames).
    pub fn env(&self, i: usize) -> &PaperEnv {
        &self.envs[i]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::RngCore;

    #[test]
    fn stream_seeds_are_pinned() {
        // pin the mixing function and ChaCha8's first output: changing
        // either silently changes every run's episodes
        assert_eq!(stream_seed(0, "env", 0), stream_seed(0, "env", 0));
        assert_ne!(stream_seed(0, "env", 0), stream_seed(0, "env", 1));
        assert_ne!(stream_seed(0, "env", 0), stream_seed(0, "actor", 0));
        let s = stream_seed(1, "env", 2);
        assert_eq!(s, 0xdb5a_478c_c226_3981, "stream_seed changed: {s:#x}");
        let first = ChaCha8Rng::seed_from_u64(s).next_u64();
        assert_eq!(
            first, 0x5fd0_f5e7_68da_6f74,
            "ChaCha8 first output: {first:#x}"
        );
    }
}
