//! `ether train --agent r2d2`: the common actor loop of spec §7.1 with the
//! R2D2 baseline's (empty) hooks (§7.2), logging (§8), checkpoints and
//! `--resume`.
//!
//! The loop reads top to bottom in [`train`]: act with the online net (BN
//! train mode) and per-actor Ape-X ε, step the envs, append to the
//! per-actor episode buffers, at an episode end rewrite the rewards into
//! feedbacks (§3.2) and push the episode into the actor's sequence deque →
//! replay, run `updates_per_cycle` learner updates per `episodes_per_cycle`
//! finished episodes once warm-up is met, log a block every
//! `block_episodes` finished episodes, evaluate greedily and checkpoint
//! every N observations and at the end, then plot the learning curve.
//!
//! Resume is exact: a checkpoint holds the online parameters with Adam's
//! state (`online.safetensors`), the target (`target.safetensors`), the
//! replay buffer, deques, running episodes and recurrent states
//! (`snapshot.bin`), every env step's actions (`actions.bin`: the envs are
//! rebuilt by re-stepping them from the seed), and `state.json` (counters,
//! RNG positions, the open metric block, the length of `metrics.jsonl`,
//! which a resume truncates back to). A run killed at any moment and resumed
//! writes the same `metrics.jsonl` as an uninterrupted one.
//!
//! The hindsight agents (`--agent higher|higher+|higher++|ether|ether+`)
//! run this same loop with a [`Hindsight`] attached: it records each step's
//! successor info, builds the relabelled copies at `END_OF_EPISODE` (pushed
//! after the original into the same deque), runs the supervised and RG
//! schedules at `AFTER_TRANSITION`, adds `her/`, `rg/` and `rg_val/` metrics,
//! and saves its own state into the checkpoint. With `--agent r2d2` there is
//! no `Hindsight` and the loop is exactly the R2D2 baseline.

use super::epsilon::epsilon;
use super::feedback::feedbacks;
use super::learner::Learner;
use super::network::{ActInputs, AgentNet, GOAL_LEN, N_ACTIONS};
use super::progress::Progress;
use super::replay::{Replay, SequenceDeque, Transition};
use super::snapshot::{read_snapshot, write_snapshot};
use super::summary::{RunFacts, WallTimes};
use crate::config::{paper_config, Config};
use crate::env::vec_env::{stream_seed, VecEnv, VecStep};
use crate::env::wrappers::Outcome;
use crate::her::agent::HerBlock;
use crate::her::{preset_sets, AgentKind, Hindsight, Preset};
use crate::logging::Logger;
use crate::run_folder::{
    checkpoint_dir, cut_back, rng_from, rng_state, swap_in_checkpoint, write_atomic, RngState,
};
use anyhow::{bail, Context, Result};
use autodiff::{Params, Tape, Tensor};
use nn::Mode;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

/// `ether train` arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct TrainArgs {
    /// Agent to train [default: r2d2; bare `ether`, without a subcommand,
    /// trains ether+ with the paper preset]. With `--resume` it must match
    /// the run's (or be left out).
    #[arg(long, value_enum)]
    pub agent: Option<AgentKind>,
    /// Agent preset.
    #[arg(long, value_enum, default_value_t = Preset::Paper, conflicts_with = "resume")]
    pub preset: Preset,
    /// HIGhER++'s number of contrastive negatives n (default 1).
    #[arg(long = "n-neg", conflicts_with = "resume")]
    pub n_neg: Option<usize>,
    /// TOML preset merged into the defaults (e.g. configs/r2d2.toml).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Override a config key, e.g. `--set r2d2.batch_size=32` (repeatable).
    /// With `--resume`, only `budget_obs` and `log.*` keys (to extend a run,
    /// or change how often it checkpoints), which are written back to the
    /// run's config.toml.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub sets: Vec<String>,
    /// Master seed (overrides the config's `seed`).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Observation budget (overrides `budget_obs`).
    #[arg(long)]
    pub budget: Option<u64>,
    /// Run folder to create (must not exist); default `runs/<agent>-seed<S>-<unix time>`.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Continue the run in this folder from its last checkpoint.
    #[arg(long, conflicts_with_all = ["config", "seed", "out"])]
    pub resume: Option<PathBuf>,
    /// No progress line on stderr.
    #[arg(long)]
    pub quiet: bool,
    /// Kernel policy (overrides `compute.kernels`): `auto`, or e.g.
    /// `gemm=faer|avx2|avx512,conv=im2col|winograd|direct,cols=N,malloc=keep|system`.
    #[arg(long, value_name = "POLICY")]
    pub kernels: Option<String>,
    /// Operand precision of the big products (overrides `compute.precision`):
    /// `fp32`, `bf16` or `auto`.
    #[arg(long, value_name = "fp32|bf16|auto")]
    pub precision: Option<String>,
}

impl TrainArgs {
    /// What `ether` with no arguments runs: ETHER+ with the paper preset
    /// into `runs/ether+-seed10-<unix time>`.
    pub fn paper_default() -> Self {
        Self {
            agent: Some(AgentKind::EtherPlus),
            preset: Preset::Paper,
            n_neg: None,
            config: None,
            sets: Vec::new(),
            seed: None,
            budget: None,
            out: None,
            resume: None,
            quiet: false,
            kernels: None,
            precision: None,
        }
    }
}

/// Counters, RNG positions and the loop's open accumulators: the loop
/// keeps them here, and each checkpoint saves them as `state.json`.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
#[serde(default)]
struct RunState {
    observations: u64,
    episodes: u64,
    updates: u64,
    /// Checkpoints written so far (also names the resumed env seed stream).
    checkpoints: u64,
    next_eval_obs: u64,
    next_checkpoint_obs: u64,
    evals: u64,
    /// ChaCha8 (seed, stream, word position) of the ε-greedy and replay RNGs.
    act_rng: RngState,
    replay_rng: RngState,
    /// The open block of training episodes; the transitions stored so far
    /// (for warm-up) and the finished episodes towards the next learning
    /// cycle; the learner's loss and gradient-norm sums since the last block.
    block: Block,
    since_cycle: usize,
    stored: usize,
    loss_sum: f64,
    gn_sum: f64,
    n_upd: usize,
    /// Env steps in `actions.bin` and bytes of `metrics.jsonl` at the checkpoint.
    action_steps: u64,
    metrics_bytes: u64,
    /// `config=F` and the `--set` pairs the run was created with (for
    /// summary.json; absent from checkpoints of older binaries).
    overrides: Vec<String>,
    /// Wall-clock seconds by phase, summed over the run's processes up to
    /// the checkpoint.
    wall: WallTimes,
}

/// Keys that `--resume --set` may change: the budget and logging, never the
/// algorithm.
fn resumable_key(key: &str) -> bool {
    key == "budget_obs" || key.starts_with("log.")
}

/// Why the loop writes a checkpoint now.
#[derive(Clone, Copy, Debug, PartialEq)]
enum CheckpointWhy {
    Observations,
    Minutes,
    Signal(&'static str),
    End,
}

/// Success / wrong-pickup / timeout counts and lengths of a block of episodes.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
struct Block {
    n: usize,
    success: usize,
    wrong: usize,
    timeout: usize,
    len_sum: u64,
}

impl Block {
    fn add(&mut self, outcome: Option<Outcome>, len: u32) {
        self.n += 1;
        self.len_sum += len as u64;
        match outcome {
            Some(Outcome::Success) => self.success += 1,
            Some(Outcome::WrongPickup) => self.wrong += 1,
            _ => self.timeout += 1,
        }
    }

    fn record(&self, log: &mut Logger, area: &str) {
        let n = self.n.max(1) as f64;
        log.record(&format!("{area}/success_ratio"), self.success as f64 / n);
        log.record(&format!("{area}/wrong_pickup_ratio"), self.wrong as f64 / n);
        log.record(&format!("{area}/timeout_ratio"), self.timeout as f64 / n);
        log.record(&format!("{area}/episode_length"), self.len_sum as f64 / n);
    }
}

/// The commit this binary was built from (`build.rs`), `-dirty` if tracked
/// files differed from it.
pub fn git_commit() -> &'static str {
    env!("ETHER_GIT_COMMIT")
}

// Moved to crate::eval::greedy (issue 28 part 2, `ether eval`): GoalCache,
// the greedy episode loop, goal_u8, argmax, zero_row. Same episodes, same
// order, same numbers as before.
use crate::eval::greedy::{argmax, goal_u8, play, zero_row, GoalCache, NetPolicy, Source};

/// Greedy evaluation (ε = 0, BN eval mode) on `episodes` fresh episodes.
fn evaluate(cfg: &Config, net: &AgentNet, params: &Params, index: u64, episodes: usize) -> Block {
    let n = cfg.env.num_actors.min(episodes);
    let source = Source::Generated {
        seed: stream_seed(cfg.seed, "eval", index),
        episodes,
    };
    let played = play(
        &paper_config(cfg),
        n,
        &source,
        &mut NetPolicy::new(net, params, n),
        0,
    );
    let mut block = Block::default();
    for e in &played.episodes {
        block.add(Some(e.outcome), e.length);
    }
    block
}

/// Why a resume with this binary may not continue the run bit for bit: the
/// run folder's config (`text`) names another commit than the binary's, or
/// either was built from modified sources. `None` when they match.
pub fn commit_mismatch(text: &str) -> Option<String> {
    let run = text
        .lines()
        .next()
        .and_then(|l| l.strip_prefix("# git commit "))
        .unwrap_or("unknown")
        .trim();
    let ours = git_commit();
    let unsure = |c: &str| c == "unknown" || c.ends_with("-dirty");
    (run != ours || unsure(ours)).then(|| {
        format!(
            "resuming a run started by commit {run} with a binary built from {ours}: \
             the continuation is bit-identical to an uninterrupted run only with the same code"
        )
    })
}

/// Resolve the config and the run folder from the arguments, then train.
///
/// # Errors
/// Bad config or arguments, an existing or unwritable output folder, an
/// unreadable or corrupt checkpoint, or an I/O failure while logging.
pub fn run(args: &TrainArgs) -> Result<()> {
    let given = args.agent;
    let agent = given.unwrap_or(AgentKind::R2d2);
    let preset = args.preset;
    if let Some(dir) = &args.resume {
        let cp = dir.join("config.toml");
        if let Some(bad) = args.sets.iter().find(|kv| {
            let key = kv.split_once('=').map_or(kv.as_str(), |(k, _)| k).trim();
            !resumable_key(key)
        }) {
            bail!(
                "--resume with --set {bad}: only budget_obs and log.* keys may change when a \
                 run is resumed (any other key would change the algorithm mid-run); start a \
                 new run with --out for that"
            );
        }
        let mut cfg = Config::load(Some(&cp), &args.sets)
            .with_context(|| format!("--resume: cannot use {}", cp.display()))?;
        let _lock = crate::run_folder::lock_folder(dir)?;
        if given.is_some_and(|a| a != cfg.agent) {
            bail!(
                "--resume: {} is a run of --agent {}, not {}",
                dir.display(),
                cfg.agent.name(),
                agent.name()
            );
        }
        if let Some(b) = args.budget {
            cfg.budget_obs = b;
        }
        cfg.validate()?;
        let text = std::fs::read_to_string(&cp).unwrap_or_default();
        if let Some(w) = commit_mismatch(&text) {
            eprintln!("warning: {w}");
        }
        crate::kernels::resume_run(dir, kernels_cli(args), &mut cfg)?;
        if args.budget.is_some()
            || !args.sets.is_empty()
            || args.kernels.is_some()
            || args.precision.is_some()
        {
            // Written back, so that a later plain `--resume` keeps the new
            // budget; the first line still names the commit that made the run.
            let first = text
                .lines()
                .next()
                .filter(|l| l.starts_with("# git commit"));
            let head = first.map_or_else(|| format!("# git commit {}", git_commit()), String::from);
            write_atomic(&cp, format!("{head}\n{}", cfg.to_toml()).as_bytes())?;
        }
        return train(&cfg, dir, true, args.quiet, &[]);
    }
    let pre = preset_sets(agent, preset, args.n_neg)?;
    let mut cfg = Config::load_with_preset(&pre, args.config.as_deref(), &args.sets)?;
    if cfg.agent != agent {
        bail!(
            "--agent {} but the config sets agent = \"{}\"; drop one of them",
            agent.name(),
            cfg.agent.name()
        );
    }
    if let Some(s) = args.seed {
        cfg.seed = s;
    }
    if let Some(b) = args.budget {
        cfg.budget_obs = b;
    }
    cfg.validate()?;
    let out = match &args.out {
        Some(o) => o.clone(),
        None => {
            let secs = std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map(|d| d.as_secs())
                .unwrap_or(0);
            PathBuf::from("runs").join(format!("{}-seed{}-{secs}", agent.name(), cfg.seed))
        }
    };
    if out.exists() {
        bail!(
            "output folder {} already exists; pick another --out or continue it with --resume",
            out.display()
        );
    }
    std::fs::create_dir_all(&out)
        .with_context(|| format!("cannot create output folder {}", out.display()))?;
    // (a bad kernel policy removes the still empty folder)
    crate::kernels::start_run(&out, kernels_cli(args), &mut cfg)?;
    let _lock = crate::run_folder::lock_folder(&out)?;
    let text = format!("# git commit {}\n{}", git_commit(), cfg.to_toml());
    std::fs::write(out.join("config.toml"), text)
        .with_context(|| format!("cannot write {}", out.join("config.toml").display()))?;
    let mut overrides: Vec<String> = args
        .config
        .iter()
        .map(|c| format!("config={}", c.display()))
        .collect();
    overrides.extend(args.sets.iter().cloned());
    train(&cfg, &out, false, args.quiet, &overrides)
}

/// The actor loop of spec §7.1 for `cfg.agent`, writing into `dir`;
/// `overrides` (`config=F` and `--set` pairs) go into summary.json.
///
/// Checkpoints every `log.checkpoint_every_obs` observations or
/// `log.checkpoint_every_min` minutes, whichever comes first, and at the end.
/// SIGINT or SIGTERM stops the loop at the end of its current step with a
/// checkpoint (a second signal exits at once, see [`crate::signals`]).
///
/// # Errors
/// A corrupt checkpoint on resume, or an I/O failure.
pub fn train(
    cfg: &Config,
    dir: &Path,
    resume: bool,
    quiet: bool,
    overrides: &[String],
) -> Result<()> {
    crate::signals::install();
    // Setup: params, target ← params, RNG streams per component; or all of
    // it from the checkpoint.
    let mut run = ActorLoop::new(cfg, overrides);
    if resume {
        run.restore(dir)?;
    }
    let mut log = Logger::open(dir, cfg.log.tensorboard)?;
    let mut shown = Progress::new(quiet, cfg.budget_obs, run.state.observations);
    if !quiet {
        shown.say(&preamble(cfg, dir, resume, run.state.observations));
    }
    let mut clock = Clock::start(&mut run.state, resume);
    let mut stopped_by = None;

    while run.state.observations < cfg.budget_obs {
        let step = run.act();
        run.record(&step);
        let blocks = run.end_episodes(&step);
        run.after_transition(&mut log, &shown)?;
        run.carry_state(step);
        if run.cycle_due() {
            run.learn(&mut clock);
        }
        let block_done = !blocks.is_empty();
        for (block, her_block) in blocks {
            run.log_block(&mut log, &mut clock, &block, her_block.as_ref())?;
        }
        shown.update(
            run.state.observations,
            run.learner.updates,
            run.last_success,
            block_done,
        );
        let end = run.state.observations >= cfg.budget_obs;
        if end || run.eval_due() {
            run.evaluate(&mut log)?;
        }
        if let Some(why) = run.checkpoint_due(end, &clock) {
            run.checkpoint(dir, &mut log, &mut clock)?;
            if let CheckpointWhy::Signal(sig) = why {
                stopped_by = Some(sig);
                break;
            }
        }
    }

    log.flush()?;
    write_plot(dir, cfg.agent)?;
    shown.finish();
    run.say_done(dir, quiet, stopped_by);
    Ok(())
}

/// Everything one run's actor loop holds (spec §7.1), with one method per
/// step of the loop; [`train`] calls them in order.
struct ActorLoop<'a> {
    cfg: &'a Config,
    /// Number of actors (envs stepped together).
    n: usize,
    /// Online and target nets, Adam, and the update.
    learner: Learner,
    /// The hindsight agents' hooks (`None` for R2D2).
    her: Option<Hindsight>,
    /// Counters, RNG positions and the open block: what `state.json` saves.
    state: RunState,
    /// ε-greedy draws, and replay sampling.
    act_rng: ChaCha8Rng,
    replay_rng: ChaCha8Rng,
    env: VecEnv,
    /// Every env step's actions (one byte per actor), so a resume can
    /// rebuild the envs by re-stepping them (they are deterministic given
    /// the seed and the actions).
    action_log: Vec<u8>,
    /// Per actor, the running episode, and the deque that cuts finished
    /// episodes into replay sequences.
    episodes: Vec<Vec<Transition>>,
    deques: Vec<SequenceDeque>,
    replay: Replay,
    /// LSTM state `[n, lstm_hidden]` the actors act from.
    h: Tensor,
    c: Tensor,
    /// The current step's inputs, rewritten by the envs each step. `obs` is
    /// shared with the acting tape, which is cleared before the next write.
    obs: Arc<Tensor>,
    goal_ids: Vec<u32>,
    prev_actions: Vec<u8>,
    prev_rewards: Vec<f32>,
    /// Scratch for an ended episode's last observation (hindsight hooks).
    final_obs: Vec<f32>,
    act_tape: Tape,
    /// Goal encodings by goal, emptied after each learning cycle.
    goal_cache: GoalCache,
    /// Success ratio of the last logged block (for the progress line).
    last_success: f64,
}

/// One env step of all actors: the goals the net saw, the actions taken,
/// what the envs returned, and the net's new recurrent state.
struct Step {
    goals: Vec<[u8; GOAL_LEN]>,
    actions: Vec<usize>,
    env: VecStep,
    h: Tensor,
    c: Tensor,
}

/// This process's wall clocks (timing.jsonl, the progress line and
/// summary.json; nothing the run computes depends on them).
struct Clock {
    start: Instant,
    start_obs: u64,
    /// Wall time up to the last checkpoint, earlier processes included.
    base: WallTimes,
    /// Learner seconds of this process.
    learner_secs: f64,
    /// Learner seconds, and per-phase update milliseconds with their count,
    /// since the last logged block.
    block_update_secs: f64,
    phase_sum: [f64; 9],
    phase_n: usize,
    last_checkpoint: Instant,
}

impl Clock {
    fn start(state: &mut RunState, resume: bool) -> Self {
        if resume && state.wall.total == 0.0 && state.observations > 0 {
            // A checkpoint of a binary that kept no wall times: time from here.
            state.wall.from_obs = state.observations;
        }
        Self {
            start: Instant::now(),
            start_obs: state.observations,
            base: state.wall.clone(),
            learner_secs: 0.0,
            block_update_secs: 0.0,
            phase_sum: [0.0; 9],
            phase_n: 0,
            last_checkpoint: Instant::now(),
        }
    }
}

impl<'a> ActorLoop<'a> {
    /// A fresh run of `cfg`: initial parameters, RNG streams, envs, empty
    /// replay. `overrides` go into summary.json.
    fn new(cfg: &'a Config, overrides: &[String]) -> Self {
        let r = &cfg.r2d2;
        let n = cfg.env.num_actors;
        let pcfg = paper_config(cfg);
        let in_channels = 3 * pcfg.frame_stack;
        let mut init_rng = ChaCha8Rng::seed_from_u64(stream_seed(cfg.seed, "init", 0));
        let mut params = Params::new();
        let net = AgentNet::new(
            &cfg.net,
            in_channels,
            cfg.env.obs_size,
            &mut params,
            "r2d2",
            &mut init_rng,
        );
        let learner = Learner::new(net, params, r);
        let her = Hindsight::new(cfg, &learner.online, in_channels, n);
        let state = RunState {
            next_eval_obs: cfg.log.eval_every_obs,
            next_checkpoint_obs: cfg.log.checkpoint_every_obs,
            act_rng: rng_state(&ChaCha8Rng::seed_from_u64(stream_seed(cfg.seed, "act", 0))),
            replay_rng: rng_state(&ChaCha8Rng::seed_from_u64(stream_seed(
                cfg.seed, "replay", 0,
            ))),
            overrides: overrides.to_vec(),
            ..RunState::default()
        };
        let env = VecEnv::new(pcfg, n, cfg.seed);
        let hsz = cfg.net.lstm_hidden;
        let obs = Arc::new(Tensor::zeros(&learner.net.obs_shape(n)));
        Self {
            cfg,
            n,
            her,
            act_rng: rng_from(&state.act_rng),
            replay_rng: rng_from(&state.replay_rng),
            state,
            action_log: Vec::new(),
            episodes: vec![Vec::new(); n],
            deques: (0..n)
                .map(|_| SequenceDeque::new(r.unroll, r.overlap))
                .collect(),
            replay: Replay::new(
                (r.replay_capacity_obs / (r.unroll - r.overlap)).max(1),
                r.is_exponent,
                r.is_weights,
            ),
            h: Tensor::zeros(&[n, hsz]),
            c: Tensor::zeros(&[n, hsz]),
            obs,
            goal_ids: vec![0u32; n * GOAL_LEN],
            prev_actions: vec![0u8; n],
            prev_rewards: vec![0.0f32; n],
            final_obs: vec![0.0f32; env.obs_len()],
            env,
            act_tape: Tape::no_grad(),
            goal_cache: GoalCache {
                map: HashMap::new(),
                tape: Tape::no_grad(),
            },
            learner,
            last_success: f64::NAN,
        }
    }

    /// Continue from `dir`'s checkpoint: parameters, Adam, counters and RNG
    /// positions, the envs (re-stepped through `actions.bin`), replay,
    /// deques, running episodes and recurrent states, the hindsight state;
    /// then cut `metrics.jsonl` back to the checkpoint.
    fn restore(&mut self, dir: &Path) -> Result<()> {
        let ck = checkpoint_dir(dir);
        let sp = ck.join("state.json");
        let text = std::fs::read_to_string(&sp)
            .with_context(|| format!("--resume: cannot read {}", sp.display()))?;
        self.state = serde_json::from_str(&text)
            .with_context(|| format!("--resume: {} is corrupt", sp.display()))?;
        let learner = &mut self.learner;
        nn::checkpoint::load(
            &ck.join("online.safetensors"),
            &mut learner.online,
            Some(&mut learner.adam),
        )
        .context("--resume: cannot load the online parameters")?;
        nn::checkpoint::load(&ck.join("target.safetensors"), &mut learner.target, None)
            .context("--resume: cannot load the target parameters")?;
        learner.updates = self.state.updates;
        if self.state.observations >= self.cfg.budget_obs {
            bail!(
                "--resume: the run in {} already used its budget of {} observations",
                dir.display(),
                self.cfg.budget_obs
            );
        }
        self.act_rng = rng_from(&self.state.act_rng);
        self.replay_rng = rng_from(&self.state.replay_rng);

        let n = self.n;
        let ap = ck.join("actions.bin");
        self.action_log = std::fs::read(&ap)
            .with_context(|| format!("--resume: cannot read {}", ap.display()))?;
        if self.action_log.len() as u64 != self.state.action_steps * n as u64
            || self.action_log.iter().any(|&a| a as usize >= N_ACTIONS)
        {
            bail!(
                "--resume: {} does not match state.json (incomplete or corrupt checkpoint)",
                ap.display()
            );
        }
        for step in self.action_log.chunks_exact(n) {
            let a: Vec<usize> = step.iter().map(|&a| a as usize).collect();
            self.env.step(&a);
        }

        let hsz = self.cfg.net.lstm_hidden;
        let snap = read_snapshot(&ck.join("snapshot.bin")).context("--resume")?;
        if snap.deques.len() != n
            || snap.episodes.len() != n
            || snap.replay_slots.len() != self.replay.capacity()
            || snap.h.len() != n * hsz
            || snap.c.len() != n * hsz
        {
            bail!("--resume: the snapshot does not match the config's sizes");
        }
        self.replay.restore(
            snap.replay_slots,
            &snap.priorities,
            snap.replay_next,
            snap.max_priority,
        );
        for (d, (buf, since, once)) in self.deques.iter_mut().zip(snap.deques) {
            d.restore(buf, since, once);
        }
        self.episodes = snap.episodes;
        self.h = Tensor::from_vec(&[n, hsz], snap.h);
        self.c = Tensor::from_vec(&[n, hsz], snap.c);
        if let Some(her) = &mut self.her {
            her.load(&ck, &self.learner.online)?;
        }
        // Drop the rows written after the checkpoint (a killed run's tail).
        cut_back(&dir.join("metrics.jsonl"), self.state.metrics_bytes)
    }

    /// Q ← online net (BN train mode) on the current observations;
    /// a_i ← ε_i-greedy(Q_i); step the envs.
    fn act(&mut self) -> Step {
        let n = self.n;
        self.env.write_obs(Arc::make_mut(&mut self.obs).data_mut());
        self.env.write_goals(&mut self.goal_ids);
        self.env.write_prev_actions(&mut self.prev_actions);
        self.env.write_prev_rewards(&mut self.prev_rewards);
        let goals: Vec<[u8; GOAL_LEN]> =
            self.goal_ids.chunks_exact(GOAL_LEN).map(goal_u8).collect();
        let learner = &mut self.learner;
        let goal_enc = self.goal_cache.rows(&learner.net, &learner.online, &goals);
        let prev_actions: Vec<usize> = self.prev_actions.iter().map(|&a| a as usize).collect();
        let inputs = ActInputs {
            obs: &self.obs,
            goal_enc: &goal_enc,
            prev_actions: &prev_actions,
            prev_rewards: &self.prev_rewards,
        };
        let state = (&self.h, &self.c);
        let (q, h, c) = learner.net.act(
            &mut self.act_tape,
            &learner.online,
            inputs,
            state,
            Mode::Train,
        );
        AgentNet::fold_bn(&mut learner.online, &self.act_tape);
        self.act_tape.clear();

        let decay = self.cfg.r2d2.epsilon_decay_steps;
        let actions: Vec<usize> = q
            .data()
            .chunks_exact(N_ACTIONS)
            .enumerate()
            .map(|(i, qi)| {
                let eps = epsilon(i, n, self.state.observations, decay);
                if self.act_rng.random::<f64>() < eps {
                    self.act_rng.random_range(0..N_ACTIONS)
                } else {
                    argmax(qi)
                }
            })
            .collect();
        let env = self.env.step(&actions).clone();
        self.action_log.extend(actions.iter().map(|&a| a as u8));
        self.state.action_steps += 1;
        self.state.observations += n as u64;
        Step {
            goals,
            actions,
            env,
            h,
            c,
        }
    }

    /// Append each actor's transition (with the recurrent state it acted
    /// from and the extra inputs) to its running episode; `reward` holds the
    /// env reward until the episode's end rewrites it. The hindsight agents
    /// also record the successor's symbolic view and the picked object.
    fn record(&mut self, step: &Step) {
        let ol = self.final_obs.len();
        let hsz = self.cfg.net.lstm_hidden;
        for i in 0..self.n {
            self.episodes[i].push(Transition {
                obs: self.obs.data()[i * ol..(i + 1) * ol]
                    .iter()
                    .map(|&v| (v * 255.0).round() as u8)
                    .collect(),
                goal: step.goals[i],
                prev_action: self.prev_actions[i],
                prev_reward: self.prev_rewards[i],
                action: step.actions[i] as u8,
                reward: step.env.reward[i] as f32,
                done: step.env.done[i],
                state_h: self.h.data()[i * hsz..(i + 1) * hsz].to_vec(),
                state_c: self.c.data()[i * hsz..(i + 1) * hsz].to_vec(),
            });
            if let Some(her) = &mut self.her {
                let view = if step.env.done[i] {
                    self.env.final_symbolic(i)
                } else {
                    self.env.env(i).symbolic().as_slice()
                };
                her.record_step(i, view, step.env.picked[i]);
            }
        }
    }

    /// END_OF_EPISODE for each actor whose episode ended on this step:
    /// rewrite the rewards into feedbacks (§3.2), let the hindsight hooks
    /// fill D_RG / D_sup and build relabelled copies, push the episode and
    /// then its copies into the actor's deque (full sequences go to replay),
    /// and count it into the open block. Returns the blocks it filled (each
    /// exactly `block_episodes` episodes, in actor order).
    fn end_episodes(&mut self, step: &Step) -> Vec<(Block, Option<HerBlock>)> {
        let cfg = self.cfg;
        let mut full = Vec::new();
        for i in (0..self.n).filter(|&i| step.env.done[i]) {
            let mut ep = std::mem::take(&mut self.episodes[i]);
            let success: Vec<bool> = ep.iter().map(|t| t.reward > 0.0).collect();
            let fb = feedbacks(&success, &cfg.feedback, cfg.env.max_steps);
            for (t, f) in ep.iter_mut().zip(fb) {
                t.reward = f;
            }
            let copies = match &mut self.her {
                Some(her) => {
                    self.env.write_final_obs(i, &mut self.final_obs);
                    let ok = success.last().copied().unwrap_or(false);
                    let outcome = step.env.outcome[i];
                    her.end_of_episode(i, &ep, &self.final_obs, ok, outcome, &self.learner.online)
                }
                None => Vec::new(),
            };
            for t in ep.into_iter().chain(copies.into_iter().flatten()) {
                self.state.stored += 1;
                if let Some(seq) = self.deques[i].push(t) {
                    self.replay.push(seq);
                }
            }
            self.state
                .block
                .add(step.env.outcome[i], step.env.episode_len[i]);
            if self.state.block.n == cfg.log.block_episodes {
                let her_block = self.her.as_mut().map(|her| her.take_block());
                full.push((std::mem::take(&mut self.state.block), her_block));
            }
            self.state.episodes += 1;
            self.state.since_cycle += 1;
        }
        full
    }

    /// AFTER_TRANSITION: the hindsight agents' supervised / RG schedules
    /// (once per loop iteration, on the env transition count).
    fn after_transition(&mut self, log: &mut Logger, shown: &Progress) -> Result<()> {
        let Some(her) = &mut self.her else {
            return Ok(());
        };
        let after = self.state.observations;
        let before = after - self.n as u64;
        let long = match her.due(before, after) {
            (_, true) => Some("referential-game round (minutes at paper sizes)"),
            (true, false) => Some("supervised instruction-generator training"),
            _ => None,
        };
        shown.phase(long);
        her.after_step(before, after, &mut self.learner.online, log)
    }

    /// The actors go on from the net's new recurrent state, zeroed where an
    /// episode ended.
    fn carry_state(&mut self, step: Step) {
        self.h = step.h;
        self.c = step.c;
        for i in 0..self.n {
            if step.env.done[i] {
                zero_row(&mut self.h, i);
                zero_row(&mut self.c, i);
            }
        }
    }

    /// Whether a learning cycle runs now: every `episodes_per_cycle`
    /// finished episodes (this takes them; episodes past the cycle's that
    /// ended on the same step count towards the next one, so at most one
    /// cycle per loop iteration), once warm-up is met.
    fn cycle_due(&mut self) -> bool {
        let r = &self.cfg.r2d2;
        if self.state.since_cycle < r.episodes_per_cycle {
            return false;
        }
        self.state.since_cycle -= r.episodes_per_cycle;
        let warm = self.state.observations as usize > r.min_replay_obs
            && self.state.stored > r.min_replay_obs;
        warm && !self.replay.is_empty()
    }

    /// `updates_per_cycle` learner updates on prioritised replay batches.
    fn learn(&mut self, clock: &mut Clock) {
        let t0 = Instant::now();
        for _ in 0..self.cfg.r2d2.updates_per_cycle {
            let batch = self.learner.sample(&self.replay, &mut self.replay_rng);
            let s = self.learner.update(&mut self.replay, &batch);
            self.state.loss_sum += s.loss;
            self.state.gn_sum += s.grad_norm;
            self.state.n_upd += 1;
            for (acc, (_, ms)) in clock.phase_sum.iter_mut().zip(self.learner.phases.named()) {
                *acc += ms;
            }
            clock.phase_n += 1;
        }
        // The goal encoder changed.
        self.goal_cache.map.clear();
        let dt = t0.elapsed().as_secs_f64();
        clock.block_update_secs += dt;
        clock.learner_secs += dt;
    }

    /// Log a full block of training episodes (the paper's metric, the
    /// hindsight metrics) with the learner's means since the last block,
    /// and write the row.
    fn log_block(
        &mut self,
        log: &mut Logger,
        clock: &mut Clock,
        block: &Block,
        her_block: Option<&HerBlock>,
    ) -> Result<()> {
        let (n, decay) = (self.n, self.cfg.r2d2.epsilon_decay_steps);
        let st = &mut self.state;
        block.record(log, "train");
        if let (Some(her), Some(hb)) = (&self.her, her_block) {
            her.record_block(hb, log);
        }
        if st.n_upd > 0 {
            log.record("train/td_loss", st.loss_sum / st.n_upd as f64);
            log.record("train/grad_norm", st.gn_sum / st.n_upd as f64);
            log.record(
                "time/update_seconds",
                clock.block_update_secs / st.n_upd as f64,
            );
        }
        if clock.phase_n > 0 {
            for (acc, (name, _)) in clock.phase_sum.iter().zip(self.learner.phases.named()) {
                log.record(
                    &format!("time/update_{name}_ms"),
                    acc / clock.phase_n as f64,
                );
            }
            (clock.phase_sum, clock.phase_n) = ([0.0; 9], 0);
        }
        log.record(
            "train/epsilon_min",
            epsilon(n - 1, n, st.observations, decay),
        );
        log.record("train/epsilon_max", epsilon(0, n, st.observations, decay));
        log.record("train/updates", self.learner.updates as f64);
        log.record("train/episodes", st.episodes as f64);
        let secs = clock.start.elapsed().as_secs_f64().max(1e-9);
        log.record(
            "time/sps",
            (st.observations - clock.start_obs) as f64 / secs,
        );
        if let Some(mib) = crate::alloc::resident_mib() {
            log.record("time/rss_mib", mib);
        }
        log.dump(st.observations)?;
        // Flushed per block so a killed run keeps its curve.
        log.flush()?;
        self.last_success = block.success as f64 / block.n as f64;
        (st.loss_sum, st.gn_sum, st.n_upd) = (0.0, 0.0, 0);
        clock.block_update_secs = 0.0;
        Ok(())
    }

    /// Is a greedy evaluation due by the observation schedule?
    fn eval_due(&self) -> bool {
        let every = self.cfg.log.eval_every_obs;
        every > 0 && self.state.observations >= self.state.next_eval_obs
    }

    /// Greedy evaluation on `eval_episodes` fresh episodes, logged as `eval/`.
    fn evaluate(&mut self, log: &mut Logger) -> Result<()> {
        let cfg = self.cfg;
        let episodes = cfg.log.eval_episodes;
        let block = evaluate(
            cfg,
            &self.learner.net,
            &self.learner.online,
            self.state.evals,
            episodes,
        );
        self.state.evals += 1;
        self.state.next_eval_obs += cfg.log.eval_every_obs.max(1);
        block.record(log, "eval");
        log.dump(self.state.observations)?;
        log.flush()
    }

    /// Why a checkpoint is due now, if one is: the end of the budget, the
    /// observation schedule, a stop signal, or the clock (in that order).
    fn checkpoint_due(&self, end: bool, clock: &Clock) -> Option<CheckpointWhy> {
        let log = &self.cfg.log;
        if end {
            Some(CheckpointWhy::End)
        } else if log.checkpoint_every_obs > 0
            && self.state.observations >= self.state.next_checkpoint_obs
        {
            Some(CheckpointWhy::Observations)
        } else if let Some(sig) = crate::signals::stop_requested() {
            Some(CheckpointWhy::Signal(sig))
        } else if log.checkpoint_every_min > 0.0
            && clock.last_checkpoint.elapsed().as_secs_f64() >= log.checkpoint_every_min * 60.0
        {
            Some(CheckpointWhy::Minutes)
        } else {
            None
        }
    }

    /// Write a checkpoint into `dir/checkpoint` (a fresh folder swapped in
    /// by [`swap_in_checkpoint`]; `state.json` goes last), the learning
    /// curve so far, and summary.json.
    fn checkpoint(&mut self, dir: &Path, log: &mut Logger, clock: &mut Clock) -> Result<()> {
        let cfg = self.cfg;
        let st = &mut self.state;
        // Only the observation schedule moves its own mark: a checkpoint by
        // the clock or a signal changes nothing the run computes.
        while cfg.log.checkpoint_every_obs > 0 && st.observations >= st.next_checkpoint_obs {
            st.next_checkpoint_obs += cfg.log.checkpoint_every_obs;
        }
        st.updates = self.learner.updates;
        st.checkpoints += 1;
        st.act_rng = rng_state(&self.act_rng);
        st.replay_rng = rng_state(&self.replay_rng);
        log.flush()?;
        st.metrics_bytes = std::fs::metadata(dir.join("metrics.jsonl"))
            .map(|m| m.len())
            .unwrap_or(0);
        let (sup, rg) = self
            .her
            .as_ref()
            .map_or((0.0, 0.0), |her| (her.sup_seconds, her.rg_seconds));
        st.wall = WallTimes {
            total: clock.base.total + clock.start.elapsed().as_secs_f64(),
            learner: clock.base.learner + clock.learner_secs,
            supervised: clock.base.supervised + sup,
            rg: clock.base.rg + rg,
            from_obs: clock.base.from_obs,
        };
        // The curve so far, so that a long run's folder shows it before the
        // end (and after a kill, from its last checkpoint).
        write_plot(dir, cfg.agent)?;
        swap_in_checkpoint(dir, |ck| {
            write_atomic(&ck.join("actions.bin"), &self.action_log)?;
            write_snapshot(
                &ck.join("snapshot.bin"),
                &self.replay,
                &self.deques,
                &self.episodes,
                self.h.data(),
                self.c.data(),
            )?;
            let obs = self.state.observations.to_string();
            let meta = BTreeMap::from([("observations".to_string(), obs)]);
            let learner = &self.learner;
            let online = ck.join("online.safetensors");
            nn::checkpoint::save(&online, &learner.online, Some(&learner.adam), &meta)?;
            nn::checkpoint::save(&ck.join("target.safetensors"), &learner.target, None, &meta)?;
            if let Some(her) = &self.her {
                her.save(ck)?;
            }
            let state = serde_json::to_string_pretty(&self.state)?;
            write_atomic(&ck.join("state.json"), state.as_bytes())
        })?;
        super::summary::write(dir, &run_facts(cfg, &self.state))?;
        clock.last_checkpoint = Instant::now();
        Ok(())
    }

    /// The closing line on stderr: where a stopped run stands and how to go
    /// on (also with --quiet), or what a finished one did.
    fn say_done(&self, dir: &Path, quiet: bool, stopped_by: Option<&str>) {
        let st = &self.state;
        if let Some(sig) = stopped_by {
            eprintln!(
                "{sig}: stopped at {} of {} observations with a checkpoint; continue with: {}",
                st.observations,
                self.cfg.budget_obs,
                resume_command(dir)
            );
        } else if !quiet {
            let greedy = last_eval_success(dir).map_or_else(String::new, |(s, at)| {
                format!("final greedy success {s:.3} (at {at} observations); ")
            });
            eprintln!(
                "done: {} observations, {} updates in {}; {greedy}run folder {}",
                st.observations,
                self.learner.updates,
                super::progress::human(st.wall.total),
                dir.display()
            );
        }
    }
}

/// `<this binary> train --resume DIR`, as the user can paste it.
fn resume_command(dir: &Path) -> String {
    let exe = std::env::args().next().unwrap_or_else(|| "ether".into());
    format!("{exe} train --resume {}", dir.display())
}

/// What the run is about to do, before it starts.
fn preamble(cfg: &Config, dir: &Path, resume: bool, obs: u64) -> String {
    let what = format!(
        "{} ({} preset), seed {}",
        cfg.agent.name(),
        cfg.preset.name(),
        cfg.seed
    );
    let start = if resume {
        format!("resuming {what} at {obs} observations in {}", dir.display())
    } else {
        format!("training {what} into {}", dir.display())
    };
    let mut every = Vec::new();
    if cfg.log.checkpoint_every_obs > 0 {
        every.push(format!("{} observations", cfg.log.checkpoint_every_obs));
    }
    if cfg.log.checkpoint_every_min > 0.0 {
        every.push(format!("{} min", cfg.log.checkpoint_every_min));
    }
    let every = if every.is_empty() {
        "at the end".to_string()
    } else {
        format!("every {}, whichever comes first", every.join(" or "))
    };
    let cost = if cfg.budget_obs >= 20_000 {
        match cfg.agent {
            AgentKind::R2d2 => "a long job: R2D2 has taken 3.5-11 h per 200 000 observations on 2 cores",
            _ => "a long job: the hindsight agents have taken several times R2D2's 3.5-11 h per 200 000 observations on 2 cores",
        }
    } else {
        "a short run"
    };
    format!(
        "ether: {start}\n  budget {} observations; {cost}; the ETA below is measured on this machine once learning starts\n  \
         checkpoints {every}, and on Ctrl-C / SIGTERM (a second one exits at once)\n  \
         continue an interrupted run with: {}\n  \
         to see something in a minute instead: ether train --agent r2d2 --config configs/smoke.toml --out /tmp/smoke",
        cfg.budget_obs,
        resume_command(dir)
    )
}

/// The last greedy evaluation's success ratio and its step, from metrics.jsonl.
fn last_eval_success(dir: &Path) -> Option<(f64, u64)> {
    let text = std::fs::read_to_string(dir.join("metrics.jsonl")).ok()?;
    text.lines().rev().find_map(|l| {
        let v: serde_json::Value = serde_json::from_str(l).ok()?;
        Some((
            v.get("eval/success_ratio")?.as_f64()?,
            v.get("step")?.as_u64()?,
        ))
    })
}

/// The summary's facts from the config and the state at a checkpoint.
fn run_facts<'a>(cfg: &'a Config, state: &'a RunState) -> RunFacts<'a> {
    RunFacts {
        agent: cfg.agent.name(),
        preset: cfg.preset.name(),
        n_neg: (cfg.agent == AgentKind::HigherPlusPlus).then_some(cfg.her.n_neg),
        seed: cfg.seed,
        overrides: &state.overrides,
        commit: git_commit(),
        kernels: kernels_line(),
        budget_obs: cfg.budget_obs,
        observations: state.observations,
        updates: state.updates,
        episodes: state.episodes,
        block_episodes: cfg.log.block_episodes,
        eval_episodes: cfg.log.eval_episodes,
        wall: &state.wall,
    }
}

/// `--kernels` and `--precision`.
fn kernels_cli(args: &TrainArgs) -> crate::kernels::Cli<'_> {
    crate::kernels::Cli {
        kernels: args.kernels.as_deref(),
        precision: args.precision.as_deref(),
    }
}

/// The kernels this process runs, in one line.
fn kernels_line() -> String {
    tensor::KernelPolicy::current().to_string()
}

/// The learning curve (training and greedy success ratios against
/// observations) from `metrics.jsonl`, as `learning_curve.svg` and `.png`:
/// at every checkpoint and at the end, each through a rename, so a viewer
/// never reads half a plot. (Moved to crate::report, issue 30 part 2.)
fn write_plot(dir: &Path, agent: AgentKind) -> Result<()> {
    crate::report::write_learning_curve(dir, agent)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn commit_mismatch_is_silent_only_for_the_same_clean_commit() {
        let ours = git_commit();
        let same = format!("# git commit {ours}\nseed = 1\n");
        // A clean build (CI's fresh clone) resumes its own runs silently.
        assert_eq!(
            commit_mismatch(&same).is_none(),
            ours != "unknown" && !ours.ends_with("-dirty"),
            "{ours}"
        );
        let other = commit_mismatch("# git commit 0123abc\nseed = 1\n").expect("differs");
        assert!(other.contains("0123abc") && other.contains(ours), "{other}");
        assert!(commit_mismatch("seed = 1\n")
            .expect("no commit line")
            .contains("unknown"));
    }
}
