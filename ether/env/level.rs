//! The PickupDist level: a [`World`] plus a [`Mission`], the step counter
//! limit, the success/failure test and the reward (spec §4.3, §6).
//!
//! [`PickupDist`] is the raw upstream environment (`BabyAI-PickupDist-v0`,
//! or `BabyAI-PickupDistDebug-v0` with `strict`). The paper's wrappers
//! (40-step limit, one pickup, frame stack) are in `wrappers.rs`; random
//! generation is in `generate.rs`, explicit layouts come from [`Layout`].

use super::mission::{Description, Mission};
use super::view::View;
use super::world::{Action, Obj, Pos, World};
use anyhow::{bail, Result};

/// `max_steps` of the level: room_size² x rooms x navigations = 49.
pub const MAX_STEPS: u32 = 49;

/// An explicit initial state (what the fixtures' `layout` records).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Layout {
    /// Full world grid, x-major encoding (`(x * 7 + y) * 3`), 147 bytes.
    pub grid: Vec<u8>,
    pub agent_pos: Pos,
    pub agent_dir: u8,
    pub mission: String,
}

/// What one step returned (gymnasium's `reward, terminated, truncated`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepResult {
    /// `1 - 0.9 * t / max_steps` on success, else 0.
    pub reward: f64,
    /// Instruction completed, or (strict) failed.
    pub terminated: bool,
    /// `step_count >= max_steps`.
    pub truncated: bool,
}

/// One PickupDist episode's state.
#[derive(Clone, Debug)]
pub struct PickupDist {
    pub world: World,
    pub mission: Mission,
    /// Debug variant: a wrong pickup fails the episode.
    pub strict: bool,
    pub max_steps: u32,
}

impl PickupDist {
    /// Wraps an already generated world and description; computes M(D).
    pub fn new(world: World, desc: Description, strict: bool) -> PickupDist {
        let mission = Mission::new(desc, &world);
        PickupDist {
            world,
            mission,
            strict,
            max_steps: MAX_STEPS,
        }
    }

    /// Builds the env from an explicit layout (spec §12 item 1).
    ///
    /// # Errors
    /// Invalid grid bytes, an agent outside the interior or on an object,
    /// a bad direction, a mission outside the grammar, or a mission whose
    /// article disagrees with the layout's matching count.
    pub fn from_layout(layout: &Layout, strict: bool) -> Result<PickupDist> {
        let mut world = World::empty_room();
        world.set_cells(World::decode_grid(&layout.grid)?);
        if !layout.agent_pos.interior() {
            bail!(
                "agent at {:?} is not in the room interior",
                layout.agent_pos
            );
        }
        if world.get(layout.agent_pos).is_some() {
            bail!("agent at {:?} stands on an object", layout.agent_pos);
        }
        if layout.agent_dir > 3 {
            bail!("agent direction {} is not in 0..=3", layout.agent_dir);
        }
        world.agent = layout.agent_pos;
        world.dir = layout.agent_dir;
        let (desc, _) = Description::parse(&layout.mission)?;
        let env = PickupDist::new(world, desc, strict);
        if env.mission.text != layout.mission {
            bail!(
                "mission {:?} disagrees with the layout: {} matching objects (walls included) give {:?}",
                layout.mission,
                env.mission.num_matching,
                env.mission.text
            );
        }
        Ok(env)
    }

    /// The current state as a layout (mission string included).
    pub fn layout(&self) -> Layout {
        Layout {
            grid: self.world.encode_grid().to_vec(),
            agent_pos: self.world.agent,
            agent_dir: self.world.dir,
            mission: self.mission.text.clone(),
        }
    }

    /// One step (spec §6.1): counter, action, truncation, instruction check.
    pub fn step(&mut self, action: Action) -> StepResult {
        let w = &mut self.world;
        w.step_count += 1;
        let before = w.carrying;
        w.apply(action);
        let truncated = w.step_count >= self.max_steps;
        let mut terminated = false;
        let mut reward = 0.0;
        if action == Action::Pickup {
            // Every object existed at reset and never changes kind or colour,
            // so "carried object is in M(D)" is "carried object matches D".
            match (before, w.carrying) {
                (None, Some(o)) if self.mission.desc.matches(o) => {
                    terminated = true;
                    reward = 1.0 - 0.9 * (w.step_count as f64 / self.max_steps as f64);
                }
                (_, Some(_)) if self.strict => terminated = true,
                _ => {}
            }
        }
        StepResult {
            reward,
            terminated,
            truncated,
        }
    }

    /// The agent's 7 x 7 partial view of the current state.
    pub fn view(&self) -> View {
        View::of(&self.world)
    }

    /// The carried object, if any.
    pub fn carrying(&self) -> Option<Obj> {
        self.world.carrying
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::world::{Color, Kind};

    fn room_with_key() -> PickupDist {
        let mut w = World::empty_room();
        w.set(Pos::new(4, 3), Some(Obj::new(Kind::Key, Color::Red)));
        w.set(Pos::new(3, 2), Some(Obj::new(Kind::Ball, Color::Red)));
        let d = Description {
            kind: Some(Kind::Key),
            color: None,
        };
        PickupDist::new(w, d, false)
    }

    #[test]
    fn success_reward_is_exact() {
        let mut env = room_with_key();
        assert_eq!(env.mission.text, "pick up the key");
        let r = env.step(Action::Pickup);
        assert_eq!(r.reward, 0.9816326530612245);
        assert!(r.terminated && !r.truncated);
    }

    #[test]
    fn strict_wrong_pickup_fails() {
        let mut env = room_with_key();
        env.strict = true;
        env.step(Action::Left);
        let r = env.step(Action::Pickup);
        assert_eq!(env.carrying(), Some(Obj::new(Kind::Ball, Color::Red)));
        assert!(r.terminated);
        assert_eq!(r.reward, 0.0);
    }
}
