//! The ETHER paper's wrappers around one [`PickupDist`] (ether-algorithms
//! §1): a step limit treated as terminal (40), one pickup per episode, the
//! outcome class, a frame stack (4 frames oldest first, reset fills it with
//! the first frame) of planar RGB views, previous action and reward, the
//! symbolic view of the same frame and the goal token ids; optional
//! bilinear resize (56 → 64, the paper's text).
//!
//! Frames are kept as u8 CHW in a ring, so a step writes one 7T x 7T x 3
//! frame and nothing else; [`PaperEnv::write_obs`] turns the ring into the
//! network's f32 `[3K, S, S]` input when the actor asks for it. To add a
//! wrapper, add a [`PaperConfig`] field (with its default) and its effect
//! in [`PaperEnv::step`].

use super::generate::generate;
use super::level::PickupDist;
use super::render::TileAtlas;
use super::tokenizer::{Tokenizer, GOAL_LEN};
use super::view::VIEW_BYTES;
use super::world::{Action, Obj};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::sync::Arc;

/// Wrapper settings; the defaults are the paper's setup.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PaperConfig {
    /// Episode step limit, treated as terminal (timeout); `None` = only the
    /// level's own 49-step truncation.
    pub time_limit: Option<u32>,
    /// End the episode when a `pickup` leaves the agent carrying anything.
    pub one_pickup: bool,
    /// Frames stacked on the channel axis (K → 3K channels).
    pub frame_stack: usize,
    /// Tile size of the partial RGB view (view side 7 x tile).
    pub tile_size: usize,
    /// Observation side S; a value other than `7 * tile_size` resizes each
    /// frame bilinearly (half-pixel centres, edge clamp) to S x S.
    pub obs_size: usize,
    /// The Debug (strict) level: a wrong pickup fails the episode.
    pub strict: bool,
    /// Bug-compat: overwrite the last goal word with EoS (§2).
    pub truncate_last_goal_word: bool,
}

impl Default for PaperConfig {
    fn default() -> Self {
        PaperConfig {
            time_limit: Some(40),
            one_pickup: true,
            frame_stack: 4,
            tile_size: 8,
            obs_size: 56,
            strict: false,
            truncate_last_goal_word: false,
        }
    }
}

impl PaperConfig {
    /// Side of a rendered frame before any resize.
    pub fn frame_side(&self) -> usize {
        7 * self.tile_size
    }

    /// f32 elements of one env's observation, `3K * S * S`.
    pub fn obs_len(&self) -> usize {
        3 * self.frame_stack * self.obs_size * self.obs_size
    }
}

/// How an episode ended (paper §1 outcome classes).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Outcome {
    /// A matching object was picked up (env reward > 0).
    Success,
    /// A non-matching object was picked up (one-pickup wrapper, or strict).
    WrongPickup,
    /// The step limit (or the level's truncation) was reached.
    Timeout,
}

/// What one wrapped step returned.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Transition {
    /// Env reward of this step (`1 - 0.9 t / 49` on success, else 0).
    pub reward: f64,
    /// The episode is over (always terminal for learning: no bootstrap).
    pub done: bool,
    /// Set iff `done`.
    pub outcome: Option<Outcome>,
    /// The object this step's `pickup` grabbed, if any (for the oracle
    /// predicate of HIGhER: kind and colour of the picked object).
    pub picked: Option<Obj>,
    /// Steps in the episode so far (1 after the first step).
    pub episode_step: u32,
}

/// Shared read-only resources of many envs: settings, tile atlas, resize
/// tables and the goal vocabulary.
#[derive(Debug)]
pub struct Shared {
    pub cfg: PaperConfig,
    pub atlas: TileAtlas,
    pub tokenizer: Tokenizer,
    resize: Option<Resize>,
    /// `v / 255` for every byte, so conversion is a table lookup that gives
    /// exactly the quotient.
    to_unit: [f32; 256],
}

impl Shared {
    /// # Panics
    /// If `frame_stack`, `tile_size` or `obs_size` is 0.
    #[track_caller]
    pub fn new(cfg: PaperConfig) -> Arc<Shared> {
        assert!(
            cfg.frame_stack > 0 && cfg.tile_size > 0 && cfg.obs_size > 0,
            "PaperConfig: frame_stack, tile_size and obs_size must be positive, got {cfg:?}"
        );
        let side = cfg.frame_side();
        let resize = (cfg.obs_size != side).then(|| Resize::new(side, cfg.obs_size));
        Arc::new(Shared {
            atlas: TileAtlas::new(cfg.tile_size),
            tokenizer: Tokenizer::new(cfg.truncate_last_goal_word),
            resize,
            to_unit: std::array::from_fn(|v| v as f32 / 255.0),
            cfg,
        })
    }
}

/// Bilinear resampling table for one axis (same for both axes).
#[derive(Debug)]
struct Resize {
    src: usize,
    dst: usize,
    /// Per output coordinate: (low source index, high source index, weight of high).
    taps: Vec<(usize, usize, f32)>,
}

impl Resize {
    fn new(src: usize, dst: usize) -> Resize {
        let scale = src as f64 / dst as f64;
        let taps = (0..dst)
            .map(|o| {
                let s = ((o as f64 + 0.5) * scale - 0.5).max(0.0);
                let i0 = (s.floor() as usize).min(src - 1);
                let i1 = (i0 + 1).min(src - 1);
                (i0, i1, (s - i0 as f64) as f32)
            })
            .collect();
        Resize { src, dst, taps }
    }

    /// Resizes one u8 plane (`src x src`) into f32 (`dst x dst`), in [0, 1].
    fn plane(&self, from: &[u8], to: &mut [f32], unit: &[f32; 256]) {
        for (oy, &(y0, y1, wy)) in self.taps.iter().enumerate() {
            let (r0, r1) = (
                &from[y0 * self.src..][..self.src],
                &from[y1 * self.src..][..self.src],
            );
            for (ox, &(x0, x1, wx)) in self.taps.iter().enumerate() {
                let top = unit[r0[x0] as usize] * (1.0 - wx) + unit[r0[x1] as usize] * wx;
                let bot = unit[r1[x0] as usize] * (1.0 - wx) + unit[r1[x1] as usize] * wx;
                to[oy * self.dst + ox] = top * (1.0 - wy) + bot * wy;
            }
        }
    }
}

/// Frame ring: K planar u8 frames, `head` = the oldest.
#[derive(Clone, Debug)]
struct Ring {
    frames: Vec<u8>,
    head: usize,
}

/// One PickupDist episode stream with the paper's wrappers.
#[derive(Clone, Debug)]
pub struct PaperEnv {
    shared: Arc<Shared>,
    rng: ChaCha8Rng,
    level: PickupDist,
    ring: Ring,
    /// The ring of the episode that ended last (kept for its final
    /// observation; swapped, not copied, on reset).
    last_ring: Ring,
    symbolic: [u8; VIEW_BYTES],
    goal: [u32; GOAL_LEN],
    episode_step: u32,
    prev_action: u8,
    prev_reward: f32,
}

impl PaperEnv {
    /// A new env that draws its episodes from `rng`; starts reset.
    pub fn new(shared: Arc<Shared>, mut rng: ChaCha8Rng) -> PaperEnv {
        let level = generate(&mut rng, shared.cfg.strict);
        let bytes = shared.cfg.frame_stack * shared.atlas.view_bytes();
        let ring = Ring {
            frames: vec![0; bytes],
            head: 0,
        };
        let mut env = PaperEnv {
            last_ring: ring.clone(),
            ring,
            shared,
            rng,
            level,
            symbolic: [0; VIEW_BYTES],
            goal: [0; GOAL_LEN],
            episode_step: 0,
            prev_action: 0,
            prev_reward: 0.0,
        };
        env.start_episode();
        env
    }

    /// Starts a fresh generated episode.
    pub fn reset(&mut self) {
        self.level = generate(&mut self.rng, self.shared.cfg.strict);
        self.start_episode();
    }

    /// Starts an episode from an explicit level (e.g. a fixture layout).
    pub fn reset_to(&mut self, level: PickupDist) {
        self.level = level;
        self.start_episode();
    }

    fn start_episode(&mut self) {
        std::mem::swap(&mut self.ring, &mut self.last_ring);
        self.episode_step = 0;
        self.prev_action = 0;
        self.prev_reward = 0.0;
        self.goal = self
            .shared
            .tokenizer
            .encode(&self.level.mission.text)
            .expect("every PickupDist mission word is in the vocabulary");
        self.render_frame();
        // reset fills the whole stack with the first frame
        let fb = self.shared.atlas.view_bytes();
        let (first, rest) = self.ring.frames.split_at_mut(fb);
        for f in rest.chunks_exact_mut(fb) {
            f.copy_from_slice(first);
        }
        self.ring.head = 0;
    }

    /// Encodes the current view and renders it into the ring's newest slot
    /// (the oldest frame's slot), then advances the ring.
    fn render_frame(&mut self) {
        let fb = self.shared.atlas.view_bytes();
        self.level.view().encode(&mut self.symbolic);
        let slot = self.ring.head;
        self.shared.atlas.render_view_chw(
            &self.symbolic,
            &mut self.ring.frames[slot * fb..(slot + 1) * fb],
        );
        self.ring.head = (slot + 1) % self.shared.cfg.frame_stack;
    }

    /// One step with the paper's wrappers. After `done` the caller must
    /// [`reset`](Self::reset) before stepping again (see `VecEnv`).
    pub fn step(&mut self, action: Action) -> Transition {
        let cfg = &self.shared.cfg;
        let before = self.level.carrying();
        let r = self.level.step(action);
        self.episode_step += 1;
        let now = self.level.carrying();
        let picked = if action == Action::Pickup && before.is_none() {
            now
        } else {
            None
        };
        let outcome = if r.reward > 0.0 {
            Some(Outcome::Success)
        } else if r.terminated || (cfg.one_pickup && action == Action::Pickup && now.is_some()) {
            Some(Outcome::WrongPickup)
        } else if r.truncated || cfg.time_limit.is_some_and(|l| self.episode_step >= l) {
            Some(Outcome::Timeout)
        } else {
            None
        };
        self.render_frame();
        self.prev_action = action as u8;
        self.prev_reward = r.reward as f32;
        Transition {
            reward: r.reward,
            done: outcome.is_some(),
            outcome,
            picked,
            episode_step: self.episode_step,
        }
    }

    /// Writes the stacked observation `[3K, S, S]` (oldest frame first,
    /// values in [0, 1]) into `out`.
    ///
    /// # Panics
    /// If `out.len() != cfg.obs_len()`.
    #[track_caller]
    pub fn write_obs(&self, out: &mut [f32]) {
        write_ring(&self.shared, &self.ring, out);
    }

    /// Like [`write_obs`](Self::write_obs) for the final observation of
    /// the episode that ended last (valid after an auto-reset).
    #[track_caller]
    pub fn write_last_episode_obs(&self, out: &mut [f32]) {
        write_ring(&self.shared, &self.last_ring, out);
    }

    /// The newest frame, planar u8 `[3, 7T, 7T]`.
    pub fn frame_chw(&self) -> &[u8] {
        let (k, fb) = (self.shared.cfg.frame_stack, self.shared.atlas.view_bytes());
        let newest = (self.ring.head + k - 1) % k;
        &self.ring.frames[newest * fb..(newest + 1) * fb]
    }

    /// The 7 x 7 x 3 symbolic view of the newest frame.
    pub fn symbolic(&self) -> &[u8; VIEW_BYTES] {
        &self.symbolic
    }

    /// Goal token ids of the current mission.
    pub fn goal(&self) -> &[u32; GOAL_LEN] {
        &self.goal
    }

    /// Previous action id (0 at reset).
    pub fn prev_action(&self) -> u8 {
        self.prev_action
    }

    /// Previous env reward (0 at reset).
    pub fn prev_reward(&self) -> f32 {
        self.prev_reward
    }

    /// The underlying level (world, mission).
    pub fn level(&self) -> &PickupDist {
        &self.level
    }

    /// Steps taken in the current episode.
    pub fn episode_step(&self) -> u32 {
        self.episode_step
    }

    /// Shared resources.
    pub fn shared(&self) -> &Arc<Shared> {
        &self.shared
    }
}

#[track_caller]
fn write_ring(shared: &Shared, ring: &Ring, out: &mut [f32]) {
    let cfg = &shared.cfg;
    assert_eq!(
        out.len(),
        cfg.obs_len(),
        "PaperEnv::write_obs: output has {} floats, [3K, S, S] = [{}, {}, {}] needs {}",
        out.len(),
        3 * cfg.frame_stack,
        cfg.obs_size,
        cfg.obs_size,
        cfg.obs_len()
    );
    let (k, fb) = (cfg.frame_stack, shared.atlas.view_bytes());
    let plane_out = cfg.obs_size * cfg.obs_size;
    for j in 0..k {
        let slot = (ring.head + j) % k;
        let frame = &ring.frames[slot * fb..(slot + 1) * fb];
        let dst = &mut out[j * 3 * plane_out..(j + 1) * 3 * plane_out];
        match &shared.resize {
            None => {
                // a plain division loop vectorises (u8 → f32, vdivps) and is
                // bit-identical to the per-element quotient
                for (d, &s) in dst.iter_mut().zip(frame) {
                    *d = s as f32 / 255.0;
                }
            }
            Some(rs) => {
                let plane_in = fb / 3;
                for c in 0..3 {
                    rs.plane(
                        &frame[c * plane_in..(c + 1) * plane_in],
                        &mut dst[c * plane_out..(c + 1) * plane_out],
                        &shared.to_unit,
                    );
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bilinear_taps_use_half_pixel_centres() {
        let r = Resize::new(2, 4);
        let unit: [f32; 256] = std::array::from_fn(|v| v as f32);
        let mut out = [0f32; 16];
        r.plane(&[0, 100, 0, 100], &mut out, &unit);
        assert_eq!(&out[..4], &[0.0, 25.0, 75.0, 100.0]);
        let r = Resize::new(56, 64);
        let mut out = vec![0f32; 64 * 64];
        r.plane(&[200; 56 * 56], &mut out, &unit);
        assert!(out.iter().all(|&v| (v - 200.0).abs() < 1e-4));
    }
}
