//! The greedy episode loop shared by training's periodic evaluation
//! (`r2d2/train.rs`) and `ether eval`: N envs with the paper's wrappers
//! stepped together, a [`Policy`] choosing every env's action, episodes
//! drawn fresh from a seed or started from explicit layouts, outcomes
//! counted in a fixed order, and (optionally) every frame of the first
//! episodes kept for GIFs.
//!
//! [`NetPolicy`] is the agent's R2D2 network (ε = 0, BatchNorm in eval
//! mode); other policies (random, expert) plug in through the same trait,
//! which the tests use to check the loop against `ether env baseline`.

use crate::env::level::PickupDist;
use crate::env::render::TileAtlas;
use crate::env::vec_env::stream_seed;
use crate::env::wrappers::{Outcome, PaperConfig, PaperEnv, Shared};
use crate::r2d2::network::{distinct_goals, ActInputs, AgentNet, GOAL_LEN, N_ACTIONS};
use autodiff::{Params, Tape, Tensor};
use nn::Mode;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::collections::HashMap;
use std::sync::Arc;

/// Goal encodings of the current goals, each distinct goal encoded once and
/// cached until the parameters change (then clear `map`).
pub struct GoalCache {
    pub map: HashMap<[u8; GOAL_LEN], Vec<f32>>,
    pub tape: Tape,
}

impl GoalCache {
    /// An empty cache.
    pub fn new() -> GoalCache {
        GoalCache {
            map: HashMap::new(),
            tape: Tape::no_grad(),
        }
    }

    /// `[goals.len(), goal_out]` encodings of `goals` under `params`.
    pub fn rows(&mut self, net: &AgentNet, params: &Params, goals: &[[u8; GOAL_LEN]]) -> Tensor {
        let missing: Vec<[u8; GOAL_LEN]> = goals
            .iter()
            .filter(|g| !self.map.contains_key(*g))
            .copied()
            .collect();
        // One goal per call: a row's value then never depends on which other
        // goals happened to miss the cache (GEMM paths differ with the row
        // count), which an exact resume with an empty cache relies on.
        let (list, _) = distinct_goals(&missing);
        for g in list {
            self.tape.clear();
            let e = net.encode_goals(&mut self.tape, params, &[g]);
            self.map.insert(g, self.tape.value(e).data().to_vec());
            self.tape.clear();
        }
        let d = net.cfg.goal_out;
        let mut data = Vec::with_capacity(goals.len() * d);
        for g in goals {
            data.extend_from_slice(&self.map[g]);
        }
        Tensor::from_vec(&[goals.len(), d], data)
    }
}

impl Default for GoalCache {
    fn default() -> Self {
        Self::new()
    }
}

/// Goal token ids as the network's u8 goal key.
pub fn goal_u8(g: &[u32]) -> [u8; GOAL_LEN] {
    let mut out = [0u8; GOAL_LEN];
    for (o, &t) in out.iter_mut().zip(g) {
        *o = t as u8;
    }
    out
}

pub use tensor::reduce::argmax;

/// Zero row `i` of a `[N, W]` tensor.
pub fn zero_row(t: &mut Tensor, i: usize) {
    let w = t.shape()[1];
    t.data_mut()[i * w..(i + 1) * w].fill(0.0);
}

/// Chooses every env's next action.
pub trait Policy {
    /// One action id (< 7) per env, from the envs' current observations.
    fn act(&mut self, envs: &[PaperEnv]) -> Vec<usize>;
    /// Env `i` starts a new episode (recurrent state back to zero).
    fn episode_start(&mut self, i: usize);
}

/// The agent's network, greedy: ε = 0, BatchNorm in eval mode, the LSTM
/// state carried within an episode and zeroed at its start.
pub struct NetPolicy<'a> {
    net: &'a AgentNet,
    params: &'a Params,
    cache: GoalCache,
    tape: Tape,
    h: Tensor,
    c: Tensor,
    obs: Arc<Tensor>,
}

impl<'a> NetPolicy<'a> {
    /// For `n` envs.
    pub fn new(net: &'a AgentNet, params: &'a Params, n: usize) -> NetPolicy<'a> {
        let hsz = net.cfg.lstm_hidden;
        NetPolicy {
            net,
            params,
            cache: GoalCache::new(),
            tape: Tape::no_grad(),
            h: Tensor::zeros(&[n, hsz]),
            c: Tensor::zeros(&[n, hsz]),
            // Shared with the acting tape, which is cleared before the next write.
            obs: Arc::new(Tensor::zeros(&net.obs_shape(n))),
        }
    }
}

impl Policy for NetPolicy<'_> {
    fn act(&mut self, envs: &[PaperEnv]) -> Vec<usize> {
        let ol = self.net.obs_len();
        let obs = Arc::make_mut(&mut self.obs).data_mut();
        for (o, env) in obs.chunks_exact_mut(ol).zip(envs) {
            env.write_obs(o);
        }
        let g: Vec<[u8; GOAL_LEN]> = envs.iter().map(|e| goal_u8(e.goal())).collect();
        let e = self.cache.rows(self.net, self.params, &g);
        let pa: Vec<usize> = envs.iter().map(|e| e.prev_action() as usize).collect();
        let pr: Vec<f32> = envs.iter().map(|e| e.prev_reward()).collect();
        let inputs = ActInputs {
            obs: &self.obs,
            goal_enc: &e,
            prev_actions: &pa,
            prev_rewards: &pr,
        };
        let state = (&self.h, &self.c);
        let (q, h2, c2) = self
            .net
            .act(&mut self.tape, self.params, inputs, state, Mode::Eval);
        self.tape.clear();
        (self.h, self.c) = (h2, c2);
        q.data().chunks_exact(N_ACTIONS).map(argmax).collect()
    }

    fn episode_start(&mut self, i: usize) {
        zero_row(&mut self.h, i);
        zero_row(&mut self.c, i);
    }
}

/// Where the episodes come from.
pub enum Source<'a> {
    /// `episodes` fresh episodes; env `i` draws from
    /// `stream_seed(seed, "env", i)` (as `VecEnv::new(cfg, n, seed)`), and
    /// each env contributes its first episodes up to an equal quota, so the
    /// set does not depend on which env finishes first.
    Generated { seed: u64, episodes: usize },
    /// One episode from each layout, in order.
    Layouts(&'a [PickupDist]),
}

/// How one episode ended.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct EpisodeResult {
    /// Episode index: the layout's index, or for generated episodes the
    /// order in which the counted episodes started (actor order per step).
    pub index: usize,
    pub outcome: Outcome,
    pub length: u32,
    pub mission_index: usize,
}

/// The counted episodes, and the frames of those recorded.
#[derive(Debug, Default)]
pub struct Played {
    /// Counted episodes in `index` order.
    pub episodes: Vec<EpisodeResult>,
    /// Mission texts, indexed by [`EpisodeResult::mission_index`].
    pub missions: Vec<String>,
    /// `(index, pictures)` of the first `record` episodes: one HWC RGB
    /// picture (room | view) per state, initial state included.
    pub frames: Vec<(usize, Vec<Vec<u8>>)>,
}

impl Played {
    /// Success, wrong-pickup, timeout counts.
    pub fn counts(&self) -> [usize; 3] {
        let mut c = [0; 3];
        for e in &self.episodes {
            c[outcome_col(e.outcome)] += 1;
        }
        c
    }

    /// Mean episode length (0 with no episode).
    pub fn mean_length(&self) -> f64 {
        let s: u64 = self.episodes.iter().map(|e| u64::from(e.length)).sum();
        s as f64 / self.episodes.len().max(1) as f64
    }
}

/// Column of an outcome in (success, wrong pickup, timeout).
pub fn outcome_col(o: Outcome) -> usize {
    match o {
        Outcome::Success => 0,
        Outcome::WrongPickup => 1,
        Outcome::Timeout => 2,
    }
}

/// Tile size of recorded pictures.
pub const GIF_TILE: usize = 16;

/// Play greedy episodes from `source` with at most `n_envs` envs under
/// `policy`, recording the frames of the first `record` episodes (by index).
///
/// # Panics
/// If `n_envs` is 0 or the source has no episode.
pub fn play(
    cfg: &PaperConfig,
    n_envs: usize,
    source: &Source,
    policy: &mut dyn Policy,
    record: usize,
) -> Played {
    let total = match source {
        Source::Generated { episodes, .. } => *episodes,
        Source::Layouts(l) => l.len(),
    };
    assert!(
        n_envs > 0 && total > 0,
        "eval::play: {n_envs} envs, {total} episodes"
    );
    let n = n_envs.min(total);
    let shared = Shared::new(cfg.clone());
    let seed = match source {
        Source::Generated { seed, .. } => *seed,
        Source::Layouts(_) => 0,
    };
    let mut envs: Vec<PaperEnv> = (0..n)
        .map(|i| {
            let rng = ChaCha8Rng::seed_from_u64(stream_seed(seed, "env", i as u64));
            PaperEnv::new(shared.clone(), rng)
        })
        .collect();
    if let Source::Layouts(l) = source {
        for (env, level) in envs.iter_mut().zip(l.iter()) {
            env.reset_to(level.clone());
        }
    }
    let quota: Vec<usize> = (0..n)
        .map(|i| total / n + usize::from(i < total % n))
        .collect();
    let mut done_count = vec![0usize; n];
    // The index of each env's running episode, None when it is not counted.
    let mut slot: Vec<Option<usize>> = (0..n).map(Some).collect();
    let mut next = n;
    let atlas = (record > 0).then(|| TileAtlas::new(GIF_TILE));
    let mut recording: Vec<Vec<Vec<u8>>> = vec![Vec::new(); n];
    let mut mission_ids: HashMap<String, usize> = HashMap::new();
    let mut out = Played::default();
    let snap = |env: &PaperEnv, id: Option<usize>, rec: &mut Vec<Vec<u8>>| {
        if let (Some(a), Some(id)) = (&atlas, id) {
            if id < record {
                rec.push(crate::env::cli::picture(env, a));
            }
        }
    };
    for i in 0..n {
        snap(&envs[i], slot[i], &mut recording[i]);
    }
    while out.episodes.len() < total {
        let actions = policy.act(&envs);
        for i in 0..n {
            let a = crate::env::world::Action::from_id(actions[i]).expect("policy: id < 7");
            let t = envs[i].step(a);
            snap(&envs[i], slot[i], &mut recording[i]);
            let Some(outcome) = t.outcome else { continue };
            if let Some(id) = slot[i] {
                let text = envs[i].level().mission.text.clone();
                let k = mission_ids.len();
                let mission_index = *mission_ids.entry(text.clone()).or_insert_with(|| {
                    out.missions.push(text);
                    k
                });
                out.episodes.push(EpisodeResult {
                    index: id,
                    outcome,
                    length: t.episode_step,
                    mission_index,
                });
                if !recording[i].is_empty() {
                    out.frames.push((id, std::mem::take(&mut recording[i])));
                }
            }
            done_count[i] += 1;
            slot[i] = match source {
                Source::Generated { .. } => {
                    envs[i].reset();
                    (done_count[i] < quota[i]).then(|| {
                        next += 1;
                        next - 1
                    })
                }
                Source::Layouts(l) if next < l.len() => {
                    envs[i].reset_to(l[next].clone());
                    next += 1;
                    Some(next - 1)
                }
                // No layout left: the env keeps playing, uncounted.
                Source::Layouts(_) => {
                    envs[i].reset();
                    None
                }
            };
            policy.episode_start(i);
            snap(&envs[i], slot[i], &mut recording[i]);
        }
    }
    out.episodes.sort_by_key(|e| e.index);
    out.frames.sort_by_key(|f| f.0);
    out
}
