//! `ether eval --run DIR [--layouts FILE | --episodes N --seed S] [--gif N]`
//! (issue 28 part 2): load a run's latest checkpoint, play greedy episodes
//! (ε = 0, BatchNorm eval mode) with the paper's wrappers as the run's
//! `config.toml` sets them, print success / wrong pickup / timeout with 95 %
//! Wilson intervals and the mean episode length, and write
//! `eval-<name>.json` into the run folder (`ether report` reads it).
//!
//! Every agent's policy is its R2D2 network (`r2d2.*` in
//! `checkpoint/online.safetensors`), so one loader serves all six.
//! `greedy.rs` holds the episode loop that training's periodic evaluation
//! uses too. To add an output field, add it to [`EvalFile`] with
//! `#[serde(default)]` so older files still read.

pub mod greedy;

use crate::config::Config;
use crate::env::fixtures::layout_from_json;
use crate::env::level::PickupDist;
use crate::env::render::TileAtlas;
use crate::env::tokenizer::Tokenizer;
use crate::env::vec_env::stream_seed;
use crate::env::wrappers::Outcome;
use crate::r2d2::network::AgentNet;
use crate::run_folder::checkpoint_dir;
use anyhow::{bail, Context, Result};
use autodiff::Params;
use greedy::{play, NetPolicy, Played, Source, GIF_TILE};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// `ether eval` arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct EvalArgs {
    /// Run folder (holds config.toml and checkpoint/).
    #[arg(long)]
    pub run: PathBuf,
    /// JSONL initial states in the fixtures' `layout` format, one episode
    /// each (e.g. ../shared/eval/layouts-60000.jsonl).
    #[arg(long, conflicts_with_all = ["episodes", "seed"])]
    pub layouts: Option<PathBuf>,
    /// Fresh generated episodes (without --layouts).
    #[arg(long, default_value_t = 256)]
    pub episodes: usize,
    /// Seed of the generated episodes (without --layouts).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Write the first N episodes as animated GIFs into `eval-<name>-gif/`.
    #[arg(long, default_value_t = 0)]
    pub gif: usize,
    /// Name of the output (`eval-<name>.json`); default the layouts file's
    /// stem, or `seed<S>-n<N>`.
    #[arg(long)]
    pub name: Option<String>,
}

/// A count, its ratio and its 95 % Wilson score interval.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Rate {
    pub count: usize,
    pub ratio: f64,
    pub wilson95: [f64; 2],
}

impl Rate {
    fn of(count: usize, n: usize) -> Rate {
        Rate {
            count,
            ratio: count as f64 / n.max(1) as f64,
            wilson95: wilson(count, n, Z95).into(),
        }
    }
}

/// One played episode as `eval-<name>.json` lists it.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct EpisodeRow {
    /// Layout index (line order), or generated episode index.
    pub index: usize,
    /// `success`, `wrong_pickup` or `timeout`.
    pub outcome: String,
    pub length: u32,
    pub mission: String,
}

/// `eval-<name>.json`.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct EvalFile {
    pub schema: u32,
    pub name: String,
    /// The run folder's file name, its agent, preset and seed.
    pub run: String,
    pub agent: String,
    pub preset: String,
    pub run_seed: u64,
    /// Observations of the checkpoint evaluated.
    pub checkpoint_observations: u64,
    /// The layouts file as given, or null for generated episodes.
    pub layouts: Option<String>,
    /// Seed of the generated episodes, or null with layouts.
    pub eval_seed: Option<u64>,
    pub episodes: usize,
    pub success: Rate,
    pub wrong_pickup: Rate,
    pub timeout: Rate,
    pub mean_length: f64,
    /// Commit of the binary that evaluated.
    pub commit: String,
    pub per_episode: Vec<EpisodeRow>,
}

/// z of a two-sided 95 % normal interval.
pub const Z95: f64 = 1.959_963_984_540_054;

/// Wilson score interval of `k` successes in `n` trials at normal quantile
/// `z` (Wilson 1927): centre `(p + z²/2n) / (1 + z²/n)`, half-width
/// `z / (1 + z²/n) · sqrt(p(1−p)/n + z²/4n²)`. `(0, 1)` when `n` is 0.
pub fn wilson(k: usize, n: usize, z: f64) -> (f64, f64) {
    if n == 0 {
        return (0.0, 1.0);
    }
    let (n, p) = (n as f64, k as f64 / n as f64);
    let z2 = z * z;
    let d = 1.0 + z2 / n;
    let c = (p + z2 / (2.0 * n)) / d;
    let h = z / d * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt();
    ((c - h).max(0.0), (c + h).min(1.0))
}

pub use crate::config::paper_config;

/// A run's policy network loaded from its latest checkpoint.
pub struct LoadedRun {
    pub cfg: Config,
    pub net: AgentNet,
    pub params: Params,
    /// Observations at the checkpoint.
    pub observations: u64,
}

/// Load `run`'s config and the online network of its latest checkpoint.
///
/// # Errors
/// A missing folder, config or checkpoint, or a checkpoint that does not
/// fit the config (each message names the file).
pub fn load_run(run: &Path) -> Result<LoadedRun> {
    if !run.is_dir() {
        bail!("--run {}: no such run folder", run.display());
    }
    let cp = run.join("config.toml");
    if !cp.exists() {
        bail!(
            "--run {}: not a run folder ({} is missing)",
            run.display(),
            cp.display()
        );
    }
    let cfg = Config::load(Some(&cp), &[])
        .with_context(|| format!("--run {}: cannot use {}", run.display(), cp.display()))?;
    let ck = checkpoint_dir(run).join("online.safetensors");
    if !ck.exists() {
        bail!(
            "--run {}: no checkpoint ({} is missing); a run writes its first one after \
             log.checkpoint_every_obs observations",
            run.display(),
            ck.display()
        );
    }
    let pcfg = paper_config(&cfg);
    let mut params = Params::new();
    // The values are replaced by the checkpoint's; the RNG only shapes them.
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let net = AgentNet::new(
        &cfg.net,
        3 * pcfg.frame_stack,
        cfg.env.obs_size,
        &mut params,
        "r2d2",
        &mut rng,
    );
    let meta = nn::checkpoint::load(&ck, &mut params, None)
        .with_context(|| format!("--run {}: cannot load {}", run.display(), ck.display()))?;
    let observations = meta
        .get("observations")
        .and_then(|v| v.parse().ok())
        .unwrap_or(0);
    Ok(LoadedRun {
        cfg,
        net,
        params,
        observations,
    })
}

/// Read a JSONL layouts file into levels the run's config can play.
///
/// # Errors
/// An unreadable or empty file, or a line that is not a valid layout, whose
/// matching objects disagree with its mission, or whose mission the
/// config's goal vocabulary cannot encode — naming the file and line.
pub fn load_layouts(path: &Path, cfg: &Config) -> Result<Vec<PickupDist>> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("--layouts: cannot read {}", path.display()))?;
    let tok = Tokenizer::new(cfg.env.truncate_last_goal_word);
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let at = || format!("{}:{}", path.display(), i + 1);
        let (layout, matching) = layout_from_json(line).with_context(at)?;
        let level = PickupDist::from_layout(&layout, false).with_context(at)?;
        let mut want = matching.clone();
        let mut got = level.mission.desc.matching_positions(&level.world);
        want.sort_unstable();
        got.sort_unstable();
        if want != got {
            bail!(
                "{}: matching_objects {matching:?} disagree with mission {:?} on this grid ({got:?})",
                at(),
                layout.mission
            );
        }
        if let Err(e) = tok.encode(&layout.mission) {
            bail!(
                "{}: mission {:?} cannot be played by this run's config: {e}",
                at(),
                layout.mission
            );
        }
        out.push(level);
    }
    if out.is_empty() {
        bail!("--layouts {}: no layout in the file", path.display());
    }
    Ok(out)
}

/// Name of an outcome in the JSON.
pub fn outcome_name(o: Outcome) -> &'static str {
    match o {
        Outcome::Success => "success",
        Outcome::WrongPickup => "wrong_pickup",
        Outcome::Timeout => "timeout",
    }
}

/// Evaluate as `args` says; returns the file written.
///
/// # Errors
/// Bad arguments or input files (see [`load_run`], [`load_layouts`]), or an
/// output that cannot be written.
pub fn run(args: &EvalArgs) -> Result<EvalFile> {
    let lr = load_run(&args.run)?;
    if args.layouts.is_none() && args.episodes == 0 {
        bail!("--episodes 0: play at least one episode");
    }
    let name = match (&args.name, &args.layouts) {
        (Some(n), _) => n.clone(),
        (None, Some(l)) => l
            .file_stem()
            .and_then(|s| s.to_str())
            .unwrap_or("layouts")
            .to_string(),
        (None, None) => format!("seed{}-n{}", args.seed, args.episodes),
    };
    if name.is_empty() || name.contains(['/', '\\']) || name.starts_with('.') {
        bail!("--name {name:?}: use a plain file name part (no slash, not starting with a dot)");
    }
    let levels = match &args.layouts {
        Some(p) => load_layouts(p, &lr.cfg)?,
        None => Vec::new(),
    };
    let source = match &args.layouts {
        Some(_) => Source::Layouts(&levels),
        // Not the training envs' stream (`stream_seed(seed, "env", i)`), so
        // `--seed` equal to the run's seed does not replay its training layouts.
        None => Source::Generated {
            seed: stream_seed(args.seed, "eval-cli", 0),
            episodes: args.episodes,
        },
    };
    let pcfg = paper_config(&lr.cfg);
    let total = match &source {
        Source::Layouts(l) => l.len(),
        Source::Generated { episodes, .. } => *episodes,
    };
    // As many envs as training had actors (one batch through the network).
    let n = lr.cfg.env.num_actors.min(total);
    let mut policy = NetPolicy::new(&lr.net, &lr.params, n);
    let played = play(&pcfg, n, &source, &mut policy, args.gif);
    let file = eval_file(args, &lr, &name, &played);
    let out = args.run.join(format!("eval-{name}.json"));
    let text = serde_json::to_string_pretty(&file).expect("an eval file always serialises");
    crate::run_folder::write_atomic(&out, text.as_bytes())?;
    print!("{}", summary_text(&args.run, &file));
    if args.gif > 0 {
        let dir = args.run.join(format!("eval-{name}-gif"));
        std::fs::create_dir_all(&dir)
            .with_context(|| format!("cannot create {}", dir.display()))?;
        let px = TileAtlas::new(GIF_TILE).view_px();
        let lookup = |idx| played.episodes.iter().find(|e| e.index == idx);
        for (idx, frames) in &played.frames {
            let o = lookup(*idx).map_or("unknown", |e| outcome_name(e.outcome));
            let p = dir.join(format!("episode-{idx:03}-{o}.gif"));
            crate::env::cli::write_gif(&p, frames, 2 * px + crate::env::cli::GAP, px)?;
        }
        println!("wrote {} GIFs to {}", played.frames.len(), dir.display());
    }
    println!("wrote {}", out.display());
    Ok(file)
}

fn eval_file(args: &EvalArgs, lr: &LoadedRun, name: &str, played: &Played) -> EvalFile {
    let n = played.episodes.len();
    let c = played.counts();
    let run_name = args
        .run
        .canonicalize()
        .unwrap_or_else(|_| args.run.clone())
        .file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    EvalFile {
        schema: 1,
        name: name.to_string(),
        run: run_name,
        agent: lr.cfg.agent.name().to_string(),
        preset: match lr.cfg.preset {
            crate::her::Preset::Paper => "paper",
            crate::her::Preset::Repro => "repro",
        }
        .to_string(),
        run_seed: lr.cfg.seed,
        checkpoint_observations: lr.observations,
        layouts: args.layouts.as_ref().map(|p| p.display().to_string()),
        eval_seed: args.layouts.is_none().then_some(args.seed),
        episodes: n,
        success: Rate::of(c[0], n),
        wrong_pickup: Rate::of(c[1], n),
        timeout: Rate::of(c[2], n),
        mean_length: played.mean_length(),
        commit: crate::r2d2::train::git_commit().to_string(),
        per_episode: played
            .episodes
            .iter()
            .map(|e| EpisodeRow {
                index: e.index,
                outcome: outcome_name(e.outcome).to_string(),
                length: e.length,
                mission: played.missions[e.mission_index].clone(),
            })
            .collect(),
    }
}

/// The table `ether eval` prints.
pub fn summary_text(run: &Path, f: &EvalFile) -> String {
    let what = match (&f.layouts, f.eval_seed) {
        (Some(l), _) => format!("{} layouts from {l}", f.episodes),
        (None, s) => format!(
            "{} generated episodes (seed {})",
            f.episodes,
            s.unwrap_or(0)
        ),
    };
    let mut s = format!(
        "greedy evaluation of {} ({}, {} preset, checkpoint at {} observations) on {what}\n",
        run.display(),
        f.agent,
        f.preset,
        f.checkpoint_observations
    );
    for (label, r) in [
        ("success", &f.success),
        ("wrong pickup", &f.wrong_pickup),
        ("timeout", &f.timeout),
    ] {
        s += &format!(
            "{label:<13} {:.4}  95% Wilson [{:.4}, {:.4}]  ({}/{})\n",
            r.ratio, r.wilson95[0], r.wilson95[1], r.count, f.episodes
        );
    }
    s += &format!("mean episode length {:.2} steps\n", f.mean_length);
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Against values worked by hand from the formula (and the usual
    /// tables: 3/10 → [0.1078, 0.6032], 0/10 → [0, 0.2775]).
    #[test]
    fn wilson_matches_hand_computed_values() {
        let close = |a: (f64, f64), b: (f64, f64)| {
            assert!(
                (a.0 - b.0).abs() < 5e-5 && (a.1 - b.1).abs() < 5e-5,
                "{a:?} vs {b:?}"
            )
        };
        close(wilson(3, 10, Z95), (0.10779, 0.60322));
        close(wilson(0, 10, Z95), (0.0, 0.27753));
        close(wilson(10, 10, Z95), (0.72247, 1.0));
        // 36/256 = 0.140625: z²/n = 0.0150057, centre 0.14594, half-width 0.04260
        close(wilson(36, 256, Z95), (0.10334, 0.18854));
        assert_eq!(wilson(0, 0, Z95), (0.0, 1.0));
    }
}
