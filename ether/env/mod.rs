//! BabyAI `PickupDist` in Rust, byte-exact with minigrid 3.2.0
//! (`shared/spec/babyai-pickupdist.md`), plus the ETHER paper's wrappers
//! and a vectorised, deterministic batch of envs for the actor loop.
//!
//! Layers, bottom up (each file's doc says how to extend it):
//! - [`world`]: kinds, colours, actions, the 7 x 7 grid and the dynamics.
//! - [`mission`]: descriptions, matching sets, mission strings.
//! - [`level`]: [`PickupDist`] — step counter, verifier, reward, layouts.
//! - [`view`]: egocentric 7 x 7 view with occlusion, symbolic encodings.
//! - [`render`]: tiles, the tile atlas, RGB views and full frames.
//! - [`generate`]: seeded random level generation (spec §4).
//! - [`tokenizer`]: the 64-id goal vocabulary (ether-algorithms §2).
//! - [`wrappers`]: the paper's wrappers ([`PaperEnv`]): 40-step limit,
//!   one pickup, outcomes, frame stack, goal ids.
//! - [`vec_env`]: [`VecEnv`], N wrapped envs in parallel with auto-reset.
//! - [`expert`]: the privileged BFS expert (spec §10.2).
//! - [`fixtures`]: the golden-fixture format and the replay checker.
//! - [`cli`]: the `ether env ...` subcommands (replay, show, bench).
pub mod cli;
pub mod expert;
pub mod fixtures;
pub mod generate;
pub mod level;
pub mod mission;
pub mod render;
pub mod tokenizer;
pub mod vec_env;
pub mod view;
pub mod world;
pub mod wrappers;

pub use level::{Layout, PickupDist, StepResult, MAX_STEPS};
pub use mission::{Description, Mission, SelectBy};
pub use render::TileAtlas;
pub use vec_env::{VecEnv, VecStep};
pub use view::View;
pub use world::{Action, Color, Kind, Obj, Pos, World};
pub use wrappers::{Outcome, PaperConfig, PaperEnv, Transition};
