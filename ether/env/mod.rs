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
//! - [`fixtures`]: the golden-fixture format and the replay checker.
//! - [`cli`]: the `ether env ...` subcommands.
pub mod cli;
pub mod fixtures;
pub mod level;
pub mod mission;
pub mod render;
pub mod view;
pub mod world;

pub use level::{Layout, PickupDist, StepResult, MAX_STEPS};
pub use mission::{Description, Mission, SelectBy};
pub use render::TileAtlas;
pub use view::View;
pub use world::{Action, Color, Kind, Obj, Pos, World};
