//! The `ether` command line. Each area owns its subcommand enum and handler
//! (`ether::env::cli` for `ether env ...`); this file only routes. To add a
//! subcommand (`train`, `rg`, `cooccurrence`), add a [`Command`] variant and
//! a line in `main`'s match.

use anyhow::Result;
use clap::{Parser, Subcommand};
use ether::env::cli::EnvCmd;

/// ETHER (Emergent Textual Hindsight Experience Replay), from scratch in Rust.
///
/// Without a subcommand, `ether` trains ETHER+ with the paper preset into a
/// new folder under runs/ (as `ether train --agent ether+ --preset paper`).
#[derive(Debug, Parser)]
#[command(name = "ether", version)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
}

/// Top-level subcommands.
#[derive(Debug, Subcommand)]
enum Command {
    /// The BabyAI PickupDist environment: fixture replay, episode pictures, speed.
    #[command(subcommand)]
    Env(EnvCmd),
    /// Train the referential game on frames collected under a policy.
    Rg(ether::rg::cli::RgArgs),
    /// Train an agent (r2d2, higher, higher+, higher++, ether, ether+):
    /// `ether train --agent ether+ --config configs/smoke.toml`.
    Train(ether::r2d2::train::TrainArgs),
    /// Colours and shapes seen per goal over whole trajectories (paper §3.3).
    Cooccurrence(ether::rg::cli::CooccurrenceArgs),
    /// A plan of training runs (agents × presets × n × seeds): print it
    /// (--dry-run), run it here (--local --jobs N) or as a Slurm array (--slurm).
    Sweep(ether::sweep::SweepArgs),
    /// The run config: every key with its default and meaning (--list), or
    /// the TOML `ether train` would write for an agent and preset.
    Config(ether::config::ConfigArgs),
    /// Greedy evaluation of a run's latest checkpoint (success, wrong
    /// pickup, timeout with 95 % Wilson intervals) into `eval-<name>.json`.
    Eval(ether::eval::EvalArgs),
    /// Tables and a figure from run folders, beside the paper's values:
    /// `results/README.md`, `results/summary.csv`.
    Report(ether::report::ReportArgs),
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    // `train` and `rg` set their run's kernel policy (`--kernels`,
    // `compute.kernels`) and its allocator setting; the rest run on the
    // detected policy.
    match cli.command {
        Some(Command::Env(cmd)) => {
            ether::alloc::keep_freed_memory();
            ether::env::cli::run(cmd)
        }
        Some(Command::Rg(args)) => ether::rg::cli::run(args),
        Some(Command::Train(args)) => ether::r2d2::train::run(&args),
        Some(Command::Cooccurrence(args)) => {
            ether::alloc::keep_freed_memory();
            ether::rg::cli::run_cooccurrence(args)
        }
        Some(Command::Sweep(args)) => ether::sweep::run(&args),
        Some(Command::Config(args)) => ether::config::run_config_cmd(&args),
        Some(Command::Eval(args)) => ether::eval::run(&args).map(|_| ()),
        Some(Command::Report(args)) => ether::report::run(&args),
        None => {
            // The main job: ETHER+ with the paper preset into a fresh run
            // folder under runs/.
            eprintln!(
                "ether: no subcommand, so training ETHER+ (paper preset) into runs/ \
                 (`ether --help` lists the commands: env, rg, cooccurrence, \
                 train --agent r2d2|higher|higher+|higher++|ether|ether+)."
            );
            ether::r2d2::train::run(&ether::r2d2::train::TrainArgs::paper_default())
        }
    }
}
