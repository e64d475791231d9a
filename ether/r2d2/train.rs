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
use super::network::{AgentNet, GOAL_LEN, N_ACTIONS};
use super::progress::Progress;
use super::replay::{Replay, SequenceDeque, Transition};
use super::snapshot::{read_snapshot, write_snapshot};
use super::summary::{RunFacts, WallTimes};
use crate::config::{paper_config, Config};
use crate::env::vec_env::{stream_seed, VecEnv};
use crate::env::wrappers::Outcome;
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
        }
    }
}

/// Counters and RNG positions saved with each checkpoint.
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
    /// The open block of training episodes and the loop's accumulators.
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

/// Write a checkpoint into `dir/checkpoint` (a fresh folder swapped in by
/// [`swap_in_checkpoint`]; `state.json` goes last).
fn save_checkpoint(
    dir: &Path,
    learner: &Learner,
    state: &RunState,
    actors: (
        &Replay,
        &[SequenceDeque],
        &[Vec<Transition>],
        &Tensor,
        &Tensor,
    ),
    action_log: &[u8],
    her: Option<&Hindsight>,
) -> Result<()> {
    let (replay, deques, episodes, h, c) = actors;
    swap_in_checkpoint(dir, |ck| {
        write_atomic(&ck.join("actions.bin"), action_log)?;
        write_snapshot(
            &ck.join("snapshot.bin"),
            replay,
            deques,
            episodes,
            h.data(),
            c.data(),
        )?;
        let meta = BTreeMap::from([("observations".to_string(), state.observations.to_string())]);
        nn::checkpoint::save(
            &ck.join("online.safetensors"),
            &learner.online,
            Some(&learner.adam),
            &meta,
        )?;
        nn::checkpoint::save(&ck.join("target.safetensors"), &learner.target, None, &meta)?;
        if let Some(h) = her {
            h.save(ck)?;
        }
        write_atomic(
            &ck.join("state.json"),
            serde_json::to_string_pretty(state)?.as_bytes(),
        )
    })
}

fn load_checkpoint(dir: &Path, learner: &mut Learner) -> Result<RunState> {
    let ck = checkpoint_dir(dir);
    let sp = ck.join("state.json");
    let text = std::fs::read_to_string(&sp)
        .with_context(|| format!("--resume: cannot read {}", sp.display()))?;
    let state: RunState = serde_json::from_str(&text)
        .with_context(|| format!("--resume: {} is corrupt", sp.display()))?;
    nn::checkpoint::load(
        &ck.join("online.safetensors"),
        &mut learner.online,
        Some(&mut learner.adam),
    )
    .context("--resume: cannot load the online parameters")?;
    nn::checkpoint::load(&ck.join("target.safetensors"), &mut learner.target, None)
        .context("--resume: cannot load the target parameters")?;
    learner.updates = state.updates;
    Ok(state)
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
        crate::kernels::resume_run(dir, args.kernels.as_deref(), &mut cfg)?;
        if args.budget.is_some() || !args.sets.is_empty() || args.kernels.is_some() {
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
    let _lock = crate::run_folder::lock_folder(&out)?;
    crate::kernels::start_run(&out, args.kernels.as_deref(), &mut cfg)?;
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
    let r = &cfg.r2d2;
    let n = cfg.env.num_actors;
    let pcfg = paper_config(cfg);
    let in_channels = 3 * pcfg.frame_stack;

    // Setup: params, target ← params, RNG streams per component.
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
    let mut learner = Learner::new(net, params, r);
    let mut her = Hindsight::new(cfg, &learner.online, in_channels, n);
    let mut state = RunState {
        next_eval_obs: cfg.log.eval_every_obs,
        next_checkpoint_obs: cfg.log.checkpoint_every_obs,
        act_rng: rng_state(&ChaCha8Rng::seed_from_u64(stream_seed(cfg.seed, "act", 0))),
        replay_rng: rng_state(&ChaCha8Rng::seed_from_u64(stream_seed(
            cfg.seed, "replay", 0,
        ))),
        overrides: overrides.to_vec(),
        ..RunState::default()
    };
    if resume {
        state = load_checkpoint(dir, &mut learner)?;
        if state.observations >= cfg.budget_obs {
            bail!(
                "--resume: the run in {} already used its budget of {} observations",
                dir.display(),
                cfg.budget_obs
            );
        }
    }
    let mut act_rng = rng_from(&state.act_rng);
    let mut replay_rng = rng_from(&state.replay_rng);
    let mut env = VecEnv::new(pcfg, n, cfg.seed);
    // Every env step's actions, so a resume can rebuild the envs' states by
    // re-stepping them (they are deterministic given seed and actions).
    let mut action_log: Vec<u8> = Vec::new();
    let period = r.unroll - r.overlap;
    let mut replay = Replay::new(
        (r.replay_capacity_obs / period).max(1),
        r.is_exponent,
        r.is_weights,
    );
    let mut deques: Vec<SequenceDeque> = (0..n)
        .map(|_| SequenceDeque::new(r.unroll, r.overlap))
        .collect();
    let mut episodes: Vec<Vec<Transition>> = vec![Vec::new(); n];
    let hsz = cfg.net.lstm_hidden;
    let (mut h, mut c) = (Tensor::zeros(&[n, hsz]), Tensor::zeros(&[n, hsz]));
    let mut tape = Tape::no_grad();
    let mut cache = GoalCache {
        map: HashMap::new(),
        tape: Tape::no_grad(),
    };
    let ol = env.obs_len();
    // Shared with the acting tape, which is cleared before the next write.
    let mut obs = Arc::new(Tensor::zeros(&learner.net.obs_shape(n)));
    let mut final_obs = vec![0.0f32; ol];
    let (mut goals, mut pa, mut pr) = (vec![0u32; n * GOAL_LEN], vec![0u8; n], vec![0.0f32; n]);
    let mut block = Block::default();
    let (mut since_cycle, mut stored) = (0usize, 0usize);
    let (mut loss_sum, mut gn_sum, mut n_upd) = (0.0f64, 0.0f64, 0usize);
    if resume {
        let ck = checkpoint_dir(dir);
        let ap = ck.join("actions.bin");
        action_log = std::fs::read(&ap)
            .with_context(|| format!("--resume: cannot read {}", ap.display()))?;
        if action_log.len() as u64 != state.action_steps * n as u64
            || action_log.iter().any(|&a| a as usize >= N_ACTIONS)
        {
            bail!(
                "--resume: {} does not match state.json (incomplete or corrupt checkpoint)",
                ap.display()
            );
        }
        for step in action_log.chunks_exact(n) {
            let a: Vec<usize> = step.iter().map(|&a| a as usize).collect();
            env.step(&a);
        }
        let snap = read_snapshot(&ck.join("snapshot.bin")).context("--resume")?;
        if snap.deques.len() != n
            || snap.episodes.len() != n
            || snap.replay_slots.len() != replay.capacity()
            || snap.h.len() != n * hsz
            || snap.c.len() != n * hsz
        {
            bail!("--resume: the snapshot does not match the config's sizes");
        }
        replay.restore(
            snap.replay_slots,
            &snap.priorities,
            snap.replay_next,
            snap.max_priority,
        );
        for (d, (buf, since, once)) in deques.iter_mut().zip(snap.deques) {
            d.restore(buf, since, once);
        }
        episodes = snap.episodes;
        h = Tensor::from_vec(&[n, hsz], snap.h);
        c = Tensor::from_vec(&[n, hsz], snap.c);
        if let Some(hs) = &mut her {
            hs.load(&ck)?;
        }
        block = state.block.clone();
        (since_cycle, stored) = (state.since_cycle, state.stored);
        (loss_sum, gn_sum, n_upd) = (state.loss_sum, state.gn_sum, state.n_upd);
        // Drop the rows written after the checkpoint (a killed run's tail).
        cut_back(&dir.join("metrics.jsonl"), state.metrics_bytes)?;
    }
    let mut log = Logger::open(dir, cfg.log.tensorboard)?;
    let mut update_secs = 0.0f64;
    // Per-phase update times summed since the last block (timing.jsonl only).
    let (mut phase_sum, mut phase_n) = ([0.0f64; 9], 0usize);
    let start = Instant::now();
    let start_obs = state.observations;
    let mut last_success = f64::NAN;
    let mut shown = Progress::new(quiet, cfg.budget_obs, state.observations);
    if !quiet {
        shown.say(&preamble(cfg, dir, resume, state.observations));
    }
    // Wall time up to the last checkpoint (earlier processes included), and
    // this process's learner seconds since that checkpoint.
    if resume && state.wall.total == 0.0 && state.observations > 0 {
        // A checkpoint of a binary that kept no wall times: time from here.
        state.wall.from_obs = state.observations;
    }
    let wall_base = state.wall.clone();
    let mut learner_secs = 0.0f64;
    let mut last_checkpoint = Instant::now();
    let mut stopped_by = None;

    while state.observations < cfg.budget_obs {
        // Q ← online net (BN train mode) on the current observations.
        env.write_obs(Arc::make_mut(&mut obs).data_mut());
        env.write_goals(&mut goals);
        env.write_prev_actions(&mut pa);
        env.write_prev_rewards(&mut pr);
        let g: Vec<[u8; GOAL_LEN]> = goals.chunks_exact(GOAL_LEN).map(goal_u8).collect();
        let e = cache.rows(&learner.net, &learner.online, &g);
        let pa_us: Vec<usize> = pa.iter().map(|&a| a as usize).collect();
        let (q, h2, c2) = learner.net.act(
            &mut tape,
            &learner.online,
            &obs,
            &e,
            &pa_us,
            &pr,
            (&h, &c),
            Mode::Train,
        );
        AgentNet::fold_bn(&mut learner.online, &tape);
        tape.clear();

        // a_i ← ε_i-greedy(Q_i).
        let actions: Vec<usize> = q
            .data()
            .chunks_exact(N_ACTIONS)
            .enumerate()
            .map(|(i, qi)| {
                let eps = epsilon(i, n, state.observations, r.epsilon_decay_steps);
                if act_rng.random::<f64>() < eps {
                    act_rng.random_range(0..N_ACTIONS)
                } else {
                    argmax(qi)
                }
            })
            .collect();
        let st = env.step(&actions).clone();
        action_log.extend(actions.iter().map(|&a| a as u8));
        state.action_steps += 1;
        state.observations += n as u64;
        let mut full_blocks = Vec::new();
        for i in 0..n {
            // Append the transition (with the state used and the extra inputs);
            // `reward` holds the env reward until the episode is rewritten.
            episodes[i].push(Transition {
                obs: obs.data()[i * ol..(i + 1) * ol]
                    .iter()
                    .map(|&v| (v * 255.0).round() as u8)
                    .collect(),
                goal: g[i],
                prev_action: pa[i],
                prev_reward: pr[i],
                action: actions[i] as u8,
                reward: st.reward[i] as f32,
                done: st.done[i],
                state_h: h.data()[i * hsz..(i + 1) * hsz].to_vec(),
                state_c: c.data()[i * hsz..(i + 1) * hsz].to_vec(),
            });
            if let Some(hs) = &mut her {
                let view = if st.done[i] {
                    env.final_symbolic(i)
                } else {
                    env.env(i).symbolic().as_slice()
                };
                hs.record_step(i, view, st.picked[i]);
            }
            if st.done[i] {
                // END_OF_EPISODE(i): success, feedbacks, hooks, push to the deque.
                let mut ep = std::mem::take(&mut episodes[i]);
                let success: Vec<bool> = ep.iter().map(|t| t.reward > 0.0).collect();
                let fb = feedbacks(&success, &cfg.feedback, cfg.env.max_steps);
                for (t, f) in ep.iter_mut().zip(fb) {
                    t.reward = f;
                }
                // Hooks: D_RG, D_sup, relabelled copies (pushed after the original).
                let copies = match &mut her {
                    Some(hs) => {
                        env.write_final_obs(i, &mut final_obs);
                        let ok = success.last().copied().unwrap_or(false);
                        hs.end_of_episode(i, &ep, &final_obs, ok, st.outcome[i], &learner.online)
                    }
                    None => Vec::new(),
                };
                for t in ep.into_iter().chain(copies.into_iter().flatten()) {
                    stored += 1;
                    if let Some(seq) = deques[i].push(t) {
                        replay.push(seq);
                    }
                }
                block.add(st.outcome[i], st.episode_len[i]);
                if block.n == cfg.log.block_episodes {
                    // Exactly `block_episodes` per block, in actor order.
                    let her_block = her.as_mut().map(|hs| hs.take_block());
                    full_blocks.push((std::mem::take(&mut block), her_block));
                }
                state.episodes += 1;
                since_cycle += 1;
            }
        }
        // AFTER_TRANSITION: the hindsight agents' supervised / RG schedules
        // (once per loop iteration, on the env transition count).
        if let Some(hs) = &mut her {
            let before = state.observations - n as u64;
            let long = match hs.due(before, state.observations) {
                (_, true) => Some("referential-game round (minutes at paper sizes)"),
                (true, false) => Some("supervised instruction-generator training"),
                _ => None,
            };
            shown.phase(long);
            hs.after_step(before, state.observations, &mut learner.online, &mut log)?;
        }
        h = h2;
        c = c2;
        for i in 0..n {
            if st.done[i] {
                zero_row(&mut h, i);
                zero_row(&mut c, i);
            }
        }

        // Learning cycle.
        // Episodes past the cycle's 16 that ended on the same step count
        // towards the next cycle (one cycle per loop iteration).
        if since_cycle >= r.episodes_per_cycle {
            since_cycle -= r.episodes_per_cycle;
            let warm = state.observations as usize > r.min_replay_obs && stored > r.min_replay_obs;
            if warm && !replay.is_empty() {
                let t0 = Instant::now();
                for _ in 0..r.updates_per_cycle {
                    let batch = learner.sample(&replay, &mut replay_rng);
                    let s = learner.update(&mut replay, &batch);
                    loss_sum += s.loss;
                    gn_sum += s.grad_norm;
                    n_upd += 1;
                    for (acc, (_, ms)) in phase_sum.iter_mut().zip(learner.phases.named()) {
                        *acc += ms;
                    }
                    phase_n += 1;
                }
                cache.map.clear();
                let dt = t0.elapsed().as_secs_f64();
                update_secs += dt;
                learner_secs += dt;
            }
        }

        // A block of finished episodes: the paper's metric and the rest.
        let mut block_done = false;
        for (block, her_block) in full_blocks {
            block_done = true;
            block.record(&mut log, "train");
            if let (Some(hs), Some(hb)) = (&her, &her_block) {
                hs.record_block(hb, &mut log);
            }
            if n_upd > 0 {
                log.record("train/td_loss", loss_sum / n_upd as f64);
                log.record("train/grad_norm", gn_sum / n_upd as f64);
                log.record("time/update_seconds", update_secs / n_upd as f64);
            }
            if phase_n > 0 {
                for (acc, (name, _)) in phase_sum.iter().zip(learner.phases.named()) {
                    log.record(&format!("time/update_{name}_ms"), acc / phase_n as f64);
                }
                (phase_sum, phase_n) = ([0.0; 9], 0);
            }
            log.record(
                "train/epsilon_min",
                epsilon(n - 1, n, state.observations, r.epsilon_decay_steps),
            );
            log.record(
                "train/epsilon_max",
                epsilon(0, n, state.observations, r.epsilon_decay_steps),
            );
            log.record("train/updates", learner.updates as f64);
            log.record("train/episodes", state.episodes as f64);
            let secs = start.elapsed().as_secs_f64().max(1e-9);
            log.record("time/sps", (state.observations - start_obs) as f64 / secs);
            if let Some(mib) = crate::alloc::resident_mib() {
                log.record("time/rss_mib", mib);
            }
            log.dump(state.observations)?;
            // Flushed per block so a killed run keeps its curve.
            log.flush()?;
            last_success = block.success as f64 / block.n as f64;
            loss_sum = 0.0;
            gn_sum = 0.0;
            n_upd = 0;
            update_secs = 0.0;
        }

        shown.update(
            state.observations,
            learner.updates,
            last_success,
            block_done,
        );
        let end = state.observations >= cfg.budget_obs;
        if (cfg.log.eval_every_obs > 0 && state.observations >= state.next_eval_obs) || end {
            let b = evaluate(
                cfg,
                &learner.net,
                &learner.online,
                state.evals,
                cfg.log.eval_episodes,
            );
            state.evals += 1;
            state.next_eval_obs += cfg.log.eval_every_obs.max(1);
            b.record(&mut log, "eval");
            log.dump(state.observations)?;
            log.flush()?;
        }
        let why = if end {
            Some(CheckpointWhy::End)
        } else if cfg.log.checkpoint_every_obs > 0
            && state.observations >= state.next_checkpoint_obs
        {
            Some(CheckpointWhy::Observations)
        } else if let Some(sig) = crate::signals::stop_requested() {
            Some(CheckpointWhy::Signal(sig))
        } else if cfg.log.checkpoint_every_min > 0.0
            && last_checkpoint.elapsed().as_secs_f64() >= cfg.log.checkpoint_every_min * 60.0
        {
            Some(CheckpointWhy::Minutes)
        } else {
            None
        };
        if let Some(why) = why {
            // Only the observation schedule moves its own mark: a checkpoint
            // by the clock or a signal changes nothing the run computes.
            while cfg.log.checkpoint_every_obs > 0
                && state.observations >= state.next_checkpoint_obs
            {
                state.next_checkpoint_obs += cfg.log.checkpoint_every_obs;
            }
            state.updates = learner.updates;
            state.checkpoints += 1;
            state.act_rng = rng_state(&act_rng);
            state.replay_rng = rng_state(&replay_rng);
            log.flush()?;
            state.block = block.clone();
            (state.since_cycle, state.stored) = (since_cycle, stored);
            (state.loss_sum, state.gn_sum, state.n_upd) = (loss_sum, gn_sum, n_upd);
            state.metrics_bytes = std::fs::metadata(dir.join("metrics.jsonl"))
                .map(|m| m.len())
                .unwrap_or(0);
            let (sup, rg) = her
                .as_ref()
                .map_or((0.0, 0.0), |hs| (hs.sup_seconds, hs.rg_seconds));
            state.wall = WallTimes {
                total: wall_base.total + start.elapsed().as_secs_f64(),
                learner: wall_base.learner + learner_secs,
                supervised: wall_base.supervised + sup,
                rg: wall_base.rg + rg,
                from_obs: wall_base.from_obs,
            };
            // The curve so far, so that a long run's folder shows it before
            // the end (and after a kill, from its last checkpoint).
            write_plot(dir, cfg.agent)?;
            save_checkpoint(
                dir,
                &learner,
                &state,
                (&replay, &deques, &episodes, &h, &c),
                &action_log,
                her.as_ref(),
            )?;
            super::summary::write(dir, &run_facts(cfg, &state))?;
            last_checkpoint = Instant::now();
            if let CheckpointWhy::Signal(sig) = why {
                stopped_by = Some(sig);
                break;
            }
        }
    }
    log.flush()?;
    write_plot(dir, cfg.agent)?;
    shown.finish();
    if let Some(sig) = stopped_by {
        // One line, also with --quiet: where the run stopped and how to go on.
        eprintln!(
            "{sig}: stopped at {} of {} observations with a checkpoint; continue with: {}",
            state.observations,
            cfg.budget_obs,
            resume_command(dir)
        );
    } else if !quiet {
        let greedy = last_eval_success(dir).map_or_else(String::new, |(s, at)| {
            format!("final greedy success {s:.3} (at {at} observations); ")
        });
        eprintln!(
            "done: {} observations, {} updates in {}; {greedy}run folder {}",
            state.observations,
            learner.updates,
            super::progress::human(state.wall.total),
            dir.display()
        );
    }
    Ok(())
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
