//! `ether` — the research system on top of the numerical core: the BabyAI
//! PickupDist environment (`env`), and (as they land) the R2D2 agent, the
//! referential game, hindsight relabelling and the ETHER agents.

pub mod alloc;
pub mod config;
pub mod env;
pub mod eval;
pub mod her;
pub mod kernels;
pub mod logging;
pub mod nets;
pub mod r2d2;
pub mod report;
pub mod rg;
pub mod run_folder;
pub mod run_summary;
pub mod signals;
pub mod sweep;
