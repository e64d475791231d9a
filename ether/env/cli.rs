//! The `ether env ...` subcommands: `replay` checks a fixture directory.
//!
//! `main.rs` holds the top-level command enum and routes `ether env` here;
//! to add an env subcommand, add a variant to [`EnvCmd`] and a function
//! called from [`run`].

use super::fixtures::FixtureSet;
use anyhow::{bail, Result};
use clap::Subcommand;
use std::path::PathBuf;

/// Subcommands of `ether env`.
#[derive(Debug, Subcommand)]
pub enum EnvCmd {
    /// Replay every fixture episode and compare with what was recorded.
    Replay {
        /// Fixture directory (holds meta.json, episodes.jsonl, rgb.bin, tiles.*).
        #[arg(long)]
        fixtures: PathBuf,
    },
}

/// Runs one `ether env` subcommand.
///
/// # Errors
/// Unreadable or malformed input, or (replay) any failing case.
pub fn run(cmd: EnvCmd) -> Result<()> {
    match cmd {
        EnvCmd::Replay { fixtures } => replay(&fixtures),
    }
}

fn replay(dir: &std::path::Path) -> Result<()> {
    let set = FixtureSet::load(dir)?;
    let rep = set.replay();
    for (case, diffs) in &rep.failures {
        println!("FAIL {case}");
        for d in diffs {
            println!("    {d}");
        }
    }
    println!(
        "episodes: {} passed, {} failed ({} steps, {} RGB images at tile size {}, full frames at {})",
        rep.episodes_passed,
        rep.episodes_failed,
        rep.steps,
        rep.images,
        set.rgb_tile_size,
        set.full_frame_tile_size
    );
    println!(
        "tiles: {} passed, {} failed",
        rep.tiles_passed, rep.tiles_failed
    );
    println!("{} passed, {} failed", rep.passed(), rep.failed());
    if rep.failed() > 0 {
        bail!("{} fixture cases failed", rep.failed());
    }
    Ok(())
}
