//! `ether sweep`: a plan of training runs, printed (`--dry-run`), run on
//! this machine as child processes of the same binary (`--local --jobs N`),
//! or written as a Slurm array job (`--slurm`).
//!
//! A plan is the product agents × presets × n_neg (HIGhER++ only) × seeds,
//! with one `--config` file, `--set` overrides and `--budget` shared by all
//! its runs, given as flags or as a TOML file (`--plan F`, the same keys; a
//! flag given replaces the file's key). Each run gets a folder
//! `<out>/<name>` with a stable readable name (see [`PlannedRun::name`]), so
//! re-running the same sweep finds its runs again: a finished run is
//! skipped, a run with a checkpoint is resumed (`ether train --resume`), a
//! folder without a checkpoint is moved aside (`<name>.partial-K`, never
//! deleted) and the run starts again.
//!
//! A run is finished when its `summary.json` says `"finished": true` (and it
//! reached the plan's `--budget`, if one is given), or, without a
//! `summary.json`, when the last row of `metrics.jsonl` reached the budget
//! (the plan's, else `budget_obs` of its `config.toml`).
//!
//! To add a plan key: a field in [`PlanFile`] and [`SweepArgs`], merged in
//! [`Plan::from_args`], and (if it changes what a run computes) in
//! [`PlannedRun::overrides`], which names and hashes the run.

use crate::config::Config;
use crate::her::{preset_sets, AgentKind, Preset};
use crate::run_folder::checkpoint_dir;
use anyhow::{bail, Context, Result};
use serde::Deserialize;
use std::fmt::Write as _;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

/// `ether sweep` arguments.
#[derive(Debug, Clone, clap::Args)]
#[command(group(clap::ArgGroup::new("mode").required(true).args(["dry_run", "local", "slurm"])))]
pub struct SweepArgs {
    /// Plan file (TOML) with the keys agents, presets, n_neg, seeds, config,
    /// set, budget, out; a flag given replaces the file's key.
    #[arg(long)]
    pub plan: Option<PathBuf>,
    /// Agents, comma-separated (`--agents r2d2,ether+`).
    #[arg(long, value_enum, value_delimiter = ',')]
    pub agents: Vec<AgentKind>,
    /// Seeds, comma-separated [default: 10].
    #[arg(long, value_delimiter = ',')]
    pub seeds: Vec<u64>,
    /// Presets, comma-separated [default: paper].
    #[arg(long = "preset", value_enum, value_delimiter = ',')]
    pub presets: Vec<Preset>,
    /// HIGhER++'s numbers of negatives, comma-separated (one run per value;
    /// other agents ignore it) [default: the preset's, n = 1].
    #[arg(long = "n-neg", value_delimiter = ',')]
    pub n_neg: Vec<usize>,
    /// TOML config merged into every run's defaults (`ether train --config`).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Config override for every run, `--set r2d2.batch_size=32` (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub sets: Vec<String>,
    /// Observation budget of every run (resumes finished runs of a smaller one).
    #[arg(long)]
    pub budget: Option<u64>,
    /// Sweep folder: run folders `<out>/<name>`, logs `<out>/logs/<name>.log`.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Print the plan (each run's name, state and command) and exit.
    #[arg(long)]
    pub dry_run: bool,
    /// Run the plan here, `--jobs` runs at a time, threads split between them.
    #[arg(long)]
    pub local: bool,
    /// Runs at once with `--local`.
    #[arg(long, default_value_t = 1, requires = "local")]
    pub jobs: usize,
    /// Write a Slurm array job (`<out>/slurm/sweep.sbatch`) and print its `sbatch` line.
    #[arg(long)]
    pub slurm: bool,
    /// Slurm partition (`#SBATCH --partition`).
    #[arg(long, requires = "slurm")]
    pub partition: Option<String>,
    /// Slurm time limit per task (`#SBATCH --time`, e.g. 12:00:00).
    #[arg(long, requires = "slurm")]
    pub time: Option<String>,
    /// CPUs per task (`#SBATCH --cpus-per-task`, also RAYON_NUM_THREADS) [default: 2].
    #[arg(long, requires = "slurm")]
    pub cpus: Option<usize>,
}

/// A plan file: the flags' keys (`ether sweep --plan F`).
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PlanFile {
    pub agents: Vec<AgentKind>,
    pub presets: Vec<Preset>,
    pub n_neg: Vec<usize>,
    pub seeds: Vec<u64>,
    pub config: Option<PathBuf>,
    pub set: Vec<String>,
    pub budget: Option<u64>,
    pub out: Option<PathBuf>,
}

/// One run of a plan.
#[derive(Debug, Clone, PartialEq)]
pub struct PlannedRun {
    pub agent: AgentKind,
    pub preset: Preset,
    /// HIGhER++'s n if the plan gives one.
    pub n_neg: Option<usize>,
    pub seed: u64,
    pub config: Option<PathBuf>,
    pub sets: Vec<String>,
    pub budget: Option<u64>,
}

/// 64-bit FNV-1a: a hash that stays the same across builds and platforms
/// (std's `DefaultHasher` promises neither).
fn fnv1a(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325, |h, &b| {
        (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01b3)
    })
}

impl PlannedRun {
    /// What the run changes beyond agent, preset, n and seed, in the order
    /// `summary.json` lists them: `config=<file>` (as given), then each `--set`.
    pub fn overrides(&self) -> Vec<String> {
        let mut v: Vec<String> = self
            .config
            .iter()
            .map(|c| format!("config={}", c.display()))
            .collect();
        v.extend(self.sets.iter().cloned());
        v
    }

    /// `<agent>[-n<N>]-<preset>-s<seed>[-<hash>]`: `r2d2-repro-s10`,
    /// `higher++-n4-repro-s10`, `ether+-paper-s10-1a2b3c4d`, where the hash
    /// (8 hex digits of FNV-1a over the overrides joined by newlines) is
    /// there only if the run has overrides. The budget is not part of the
    /// name: a larger `--budget` extends the same runs.
    pub fn name(&self) -> String {
        let mut s = self.agent.name().to_string();
        if let Some(n) = self.n_neg {
            let _ = write!(s, "-n{n}");
        }
        let _ = write!(s, "-{}-s{}", self.preset.name(), self.seed);
        let ov = self.overrides();
        if !ov.is_empty() {
            let h = fnv1a(ov.join("\n").as_bytes());
            let _ = write!(s, "-{:08x}", (h ^ (h >> 32)) as u32);
        }
        s
    }

    /// `ether train` arguments that start the run in `dir`.
    pub fn train_args(&self, dir: &Path) -> Vec<String> {
        let mut a: Vec<String> = vec![
            "train".into(),
            "--agent".into(),
            self.agent.name().into(),
            "--preset".into(),
            self.preset.name().into(),
        ];
        if let Some(n) = self.n_neg {
            a.extend(["--n-neg".into(), n.to_string()]);
        }
        if let Some(c) = &self.config {
            a.extend(["--config".into(), c.display().to_string()]);
        }
        for s in &self.sets {
            a.extend(["--set".into(), s.clone()]);
        }
        a.extend(["--seed".into(), self.seed.to_string()]);
        if let Some(b) = self.budget {
            a.extend(["--budget".into(), b.to_string()]);
        }
        a.extend(["--out".into(), dir.display().to_string(), "--quiet".into()]);
        a
    }

    /// `ether train` arguments that continue the run in `dir`.
    pub fn resume_args(&self, dir: &Path) -> Vec<String> {
        let mut a: Vec<String> = vec!["train".into(), "--resume".into(), dir.display().to_string()];
        if let Some(b) = self.budget {
            a.extend(["--budget".into(), b.to_string()]);
        }
        a.push("--quiet".into());
        a
    }

    /// The run's config, to refuse a bad plan before anything starts.
    fn check(&self) -> Result<()> {
        let pre = preset_sets(self.agent, self.preset, self.n_neg)?;
        let mut cfg = Config::load_with_preset(&pre, self.config.as_deref(), &self.sets)?;
        cfg.seed = self.seed;
        if let Some(b) = self.budget {
            cfg.budget_obs = b;
        }
        cfg.validate()
    }
}

/// The runs of a sweep and its folder.
#[derive(Debug, Clone)]
pub struct Plan {
    pub out: PathBuf,
    pub runs: Vec<PlannedRun>,
}

impl Plan {
    /// The plan of `args` (flags over the `--plan` file's keys), each run's
    /// config checked.
    ///
    /// # Errors
    /// An unreadable or malformed plan file (naming it), no agents or no
    /// `--out`, two runs of the same name, or a run whose config is bad.
    pub fn from_args(args: &SweepArgs) -> Result<Self> {
        let file: PlanFile = match &args.plan {
            Some(p) => {
                let text = std::fs::read_to_string(p)
                    .with_context(|| format!("cannot read plan file {}", p.display()))?;
                toml::from_str(&text)
                    .with_context(|| format!("plan file {} is not a valid plan", p.display()))?
            }
            None => PlanFile::default(),
        };
        fn pick<T: Clone>(flag: &[T], file: Vec<T>, default: Vec<T>) -> Vec<T> {
            if !flag.is_empty() {
                flag.to_vec()
            } else if !file.is_empty() {
                file
            } else {
                default
            }
        }
        let agents = pick(&args.agents, file.agents, vec![]);
        if agents.is_empty() {
            bail!("sweep: no agents; give --agents (e.g. --agents r2d2,ether+) or `agents` in the plan file");
        }
        let presets = pick(&args.presets, file.presets, vec![Preset::Paper]);
        let n_negs = pick(&args.n_neg, file.n_neg, vec![]);
        let seeds = pick(&args.seeds, file.seeds, vec![10]);
        let sets = pick(&args.sets, file.set, vec![]);
        let config = args.config.clone().or(file.config);
        let budget = args.budget.or(file.budget);
        let Some(out) = args.out.clone().or(file.out) else {
            bail!("sweep: no sweep folder; give --out DIR or `out` in the plan file");
        };
        let mut runs = Vec::new();
        for &agent in &agents {
            let ns: Vec<Option<usize>> = if agent == AgentKind::HigherPlusPlus && !n_negs.is_empty()
            {
                n_negs.iter().map(|&n| Some(n)).collect()
            } else {
                vec![None]
            };
            for &preset in &presets {
                for &n_neg in &ns {
                    for &seed in &seeds {
                        runs.push(PlannedRun {
                            agent,
                            preset,
                            n_neg,
                            seed,
                            config: config.clone(),
                            sets: sets.clone(),
                            budget,
                        });
                    }
                }
            }
        }
        let mut names: Vec<String> = runs.iter().map(PlannedRun::name).collect();
        names.sort();
        if let Some(w) = names.windows(2).find(|w| w[0] == w[1]) {
            bail!("sweep: the plan has the run {} twice", w[0]);
        }
        for r in &runs {
            r.check()
                .with_context(|| format!("sweep: run {}", r.name()))?;
        }
        Ok(Self { out, runs })
    }

    /// The folder of `run`.
    pub fn dir(&self, run: &PlannedRun) -> PathBuf {
        self.out.join(run.name())
    }
}

/// Where a run folder stands.
#[derive(Debug, Clone, PartialEq)]
pub enum RunState {
    /// No folder yet.
    New,
    /// Reached its budget (observations).
    Finished(u64),
    /// Has a checkpoint; observations logged so far.
    Resumable(u64),
    /// A folder without any checkpoint: moved aside and started again.
    Partial,
}

impl RunState {
    fn label(&self) -> String {
        match self {
            RunState::New => "new".into(),
            RunState::Finished(o) => format!("finished ({o} obs)"),
            RunState::Resumable(o) => format!("resume ({o} obs)"),
            RunState::Partial => "restart (no checkpoint)".into(),
        }
    }
}

fn read_json(path: &Path) -> Option<serde_json::Value> {
    serde_json::from_str(&std::fs::read_to_string(path).ok()?).ok()
}

/// The last row of `dir/metrics.jsonl`, if any.
fn last_metrics_row(dir: &Path) -> Option<serde_json::Value> {
    let text = std::fs::read_to_string(dir.join("metrics.jsonl")).ok()?;
    let line = text.lines().rev().find(|l| !l.trim().is_empty())?;
    serde_json::from_str(line).ok()
}

/// `budget_obs` of `dir/config.toml`.
fn config_budget(dir: &Path) -> Option<u64> {
    let text = std::fs::read_to_string(dir.join("config.toml")).ok()?;
    let t: toml::Table = text.parse().ok()?;
    t.get("budget_obs")?.as_integer().map(|b| b as u64)
}

/// Observations a run reached and whether it counts as finished for a plan
/// budget of `budget` (see the module doc).
fn progress(dir: &Path, budget: Option<u64>) -> (u64, bool) {
    if let Some(s) = read_json(&dir.join("summary.json")) {
        let obs = s["observations"].as_u64().unwrap_or(0);
        let done = s["finished"].as_bool().unwrap_or(false) && budget.is_none_or(|b| obs >= b);
        return (obs, done);
    }
    let obs = last_metrics_row(dir)
        .and_then(|r| r["step"].as_u64())
        .unwrap_or(0);
    let target = budget.or_else(|| config_budget(dir));
    (obs, target.is_some_and(|b| obs >= b))
}

/// Where the run in `dir` stands for a plan budget of `budget`.
pub fn run_state(dir: &Path, budget: Option<u64>) -> RunState {
    if !dir.exists() {
        return RunState::New;
    }
    let (obs, done) = progress(dir, budget);
    if done {
        RunState::Finished(obs)
    } else if checkpoint_dir(dir).join("state.json").is_file() {
        RunState::Resumable(obs)
    } else {
        RunState::Partial
    }
}

/// Move a folder without a checkpoint to `<dir>.partial-K` (the first free K).
///
/// # Errors
/// The rename fails (naming both paths).
fn move_aside(dir: &Path) -> Result<PathBuf> {
    let name = dir.file_name().map(|n| n.to_string_lossy().into_owned());
    let name = name.unwrap_or_default();
    let to = (1..)
        .map(|k| dir.with_file_name(format!("{name}.partial-{k}")))
        .find(|p| !p.exists())
        .expect("some K is free");
    std::fs::rename(dir, &to)
        .with_context(|| format!("cannot move {} to {}", dir.display(), to.display()))?;
    Ok(to)
}

/// A word as the shell reads it back: bare if safe, else single-quoted.
fn shell_word(w: &str) -> String {
    let safe = !w.is_empty()
        && w.chars()
            .all(|c| c.is_ascii_alphanumeric() || "+-_./=:,@%".contains(c));
    if safe {
        w.to_string()
    } else {
        format!("'{}'", w.replace('\'', r"'\''"))
    }
}

fn shell_line(words: &[String]) -> String {
    words
        .iter()
        .map(|w| shell_word(w))
        .collect::<Vec<_>>()
        .join(" ")
}

/// One line per run: name, observations / budget, last block's success
/// ratio, and `note`.
fn summary_line(plan: &Plan, run: &PlannedRun, note: &str) -> String {
    let dir = plan.dir(run);
    let state = run_state(&dir, run.budget);
    let budget = run
        .budget
        .or_else(|| read_json(&dir.join("summary.json")).and_then(|s| s["budget_obs"].as_u64()))
        .or_else(|| config_budget(&dir));
    let (obs, _) = progress(&dir, run.budget);
    let success = read_json(&dir.join("summary.json"))
        .and_then(|s| s["last_block"]["success"].as_f64())
        .or_else(|| {
            let text = std::fs::read_to_string(dir.join("metrics.jsonl")).ok()?;
            text.lines().rev().find_map(|l| {
                serde_json::from_str::<serde_json::Value>(l).ok()?["train/success_ratio"].as_f64()
            })
        });
    let status = match state {
        RunState::Finished(_) => "finished",
        RunState::New => "not started",
        _ => "unfinished",
    };
    format!(
        "{:<32} {:<11} {:>8} / {:<8} obs  success {}  {note}",
        run.name(),
        status,
        obs,
        budget.map_or("?".into(), |b| b.to_string()),
        success.map_or("-".into(), |s| format!("{s:.3}")),
    )
}

/// Route an `ether sweep` command.
///
/// # Errors
/// A bad plan, an unwritable sweep folder, or (with `--local`) unfinished or
/// failed runs, named.
pub fn run(args: &SweepArgs) -> Result<()> {
    let plan = Plan::from_args(args)?;
    if args.dry_run {
        print!("{}", dry_run_text(&plan));
        Ok(())
    } else if args.local {
        run_local(&plan, args.jobs)
    } else {
        let cpus = args.cpus.unwrap_or(2);
        let (script, n) =
            write_slurm(&plan, args.partition.as_deref(), args.time.as_deref(), cpus)?;
        if n == 0 {
            println!("sweep: every run of the plan is finished; nothing to submit");
        } else {
            println!(
                "sweep: {n} runs in the array job {} (one task per run); submit it with:",
                script.display()
            );
            println!("sbatch {}", shell_word(&script.display().to_string()));
        }
        Ok(())
    }
}

/// `--dry-run`: each run's name, state and the command the sweep would run.
pub fn dry_run_text(plan: &Plan) -> String {
    let mut s = format!(
        "sweep: {} runs into {}\n",
        plan.runs.len(),
        plan.out.display()
    );
    for r in &plan.runs {
        let dir = plan.dir(r);
        let st = run_state(&dir, r.budget);
        let cmd = match st {
            RunState::Finished(_) => "(skipped)".to_string(),
            RunState::Resumable(_) => format!("ether {}", shell_line(&r.resume_args(&dir))),
            _ => format!("ether {}", shell_line(&r.train_args(&dir))),
        };
        let _ = writeln!(s, "{:<32} {:<24} {cmd}", r.name(), st.label());
    }
    s
}

/// Signals (SIGINT, SIGTERM) the sweep received.
static SIGNALS: AtomicUsize = AtomicUsize::new(0);

extern "C" fn on_signal(_: libc::c_int) {
    SIGNALS.fetch_add(1, Ordering::SeqCst);
}

fn install_signal_handlers() {
    let handler = on_signal as extern "C" fn(libc::c_int) as libc::sighandler_t;
    // SAFETY: the handler only touches an atomic, which is async-signal-safe.
    unsafe {
        libc::signal(libc::SIGINT, handler);
        libc::signal(libc::SIGTERM, handler);
    }
}

/// Threads per child: the sweep's own thread count (RAYON_NUM_THREADS or
/// the cores) split between `jobs`, at least 1.
fn threads_per_job(jobs: usize) -> usize {
    let total = std::env::var("RAYON_NUM_THREADS")
        .ok()
        .and_then(|v| v.parse::<usize>().ok())
        .filter(|&t| t > 0)
        .unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
    (total / jobs.max(1)).max(1)
}

struct Running {
    run: usize,
    child: Child,
    started: Instant,
}

/// `--local --jobs N`: run the plan's unfinished runs as children of this
/// binary, `jobs` at a time; SIGINT / SIGTERM stop starting runs and are
/// passed to the children (in their own process group, so a terminal's
/// Ctrl-C reaches them once, through the sweep).
///
/// # Errors
/// An unwritable sweep folder, a run that cannot start, or runs that are
/// unfinished at the end (named, with their logs).
fn run_local(plan: &Plan, jobs: usize) -> Result<()> {
    let logs = plan.out.join("logs");
    std::fs::create_dir_all(&logs)
        .with_context(|| format!("cannot create sweep folder {}", logs.display()))?;
    let exe = std::env::current_exe().context("sweep: cannot find its own binary")?;
    let threads = threads_per_job(jobs);
    install_signal_handlers();
    let mut notes: Vec<String> = vec![String::new(); plan.runs.len()];
    let mut queue: Vec<usize> = Vec::new();
    for (i, r) in plan.runs.iter().enumerate() {
        match run_state(&plan.dir(r), r.budget) {
            RunState::Finished(_) => notes[i] = "(skipped: already finished)".into(),
            _ => match crate::run_folder::lock_holder(&plan.dir(r)) {
                // never move aside or resume a folder another process writes
                Some(who) => {
                    eprintln!("sweep: {} is in use ({who}); skipped", r.name());
                    notes[i] = format!("(skipped: in use by {who})");
                }
                None => queue.push(i),
            },
        }
    }
    queue.reverse(); // pop() takes them in plan order
    eprintln!(
        "sweep: {} of {} runs to do into {}, {} at a time, {threads} threads each",
        queue.len(),
        plan.runs.len(),
        plan.out.display(),
        jobs.max(1)
    );
    let mut running: Vec<Running> = Vec::new();
    let mut forwarded = 0usize;
    loop {
        let signals = SIGNALS.load(Ordering::SeqCst);
        while forwarded < signals.min(2) {
            forwarded += 1;
            if forwarded == 1 {
                eprintln!(
                    "sweep: signal received; stopping {} running runs (SIGTERM), starting no more",
                    running.len()
                );
            }
            for r in &running {
                // SAFETY: kill(2) on our own child's pid.
                unsafe {
                    libc::kill(r.child.id() as libc::pid_t, libc::SIGTERM);
                }
            }
        }
        while signals == 0 && running.len() < jobs.max(1) {
            let Some(i) = queue.pop() else { break };
            running.push(start(plan, i, &exe, &logs, threads)?);
        }
        let mut k = 0;
        while k < running.len() {
            if let Some(status) = running[k].child.try_wait()? {
                let r = running.swap_remove(k);
                let secs = r.started.elapsed().as_secs_f64();
                notes[r.run] = format!("(this sweep: {secs:.0} s, {status})");
                eprintln!(
                    "sweep: {} ended after {secs:.0} s: {status}",
                    plan.runs[r.run].name()
                );
            } else {
                k += 1;
            }
        }
        if running.is_empty() && (queue.is_empty() || signals > 0) {
            break;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    let mut unfinished = Vec::new();
    println!("sweep: {} runs in {}", plan.runs.len(), plan.out.display());
    for (i, r) in plan.runs.iter().enumerate() {
        println!("{}", summary_line(plan, r, &notes[i]));
        if !matches!(run_state(&plan.dir(r), r.budget), RunState::Finished(_)) {
            unfinished.push(r.name());
        }
    }
    if !unfinished.is_empty() {
        bail!(
            "sweep: {} of {} runs unfinished: {} (logs in {}; run the same command again to continue)",
            unfinished.len(),
            plan.runs.len(),
            unfinished.join(", "),
            logs.display()
        );
    }
    Ok(())
}

/// Start run `i`: resume it, or (after moving a partial folder aside) start
/// it, as a child writing into `logs/<name>.log`.
fn start(plan: &Plan, i: usize, exe: &Path, logs: &Path, threads: usize) -> Result<Running> {
    let r = &plan.runs[i];
    let dir = plan.dir(r);
    let log_path = logs.join(format!("{}.log", r.name()));
    let mut log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(&log_path)
        .with_context(|| format!("cannot open {}", log_path.display()))?;
    if let Some(who) = crate::run_folder::lock_holder(&dir) {
        bail!("sweep: {} is in use ({who}); not touched", dir.display());
    }
    let args = match run_state(&dir, r.budget) {
        RunState::Resumable(_) => r.resume_args(&dir),
        RunState::Partial => {
            let to = move_aside(&dir)?;
            let _ = writeln!(
                log,
                "sweep: {} had no checkpoint; moved to {}",
                dir.display(),
                to.display()
            );
            eprintln!(
                "sweep: {} had no checkpoint; moved to {}",
                dir.display(),
                to.display()
            );
            r.train_args(&dir)
        }
        _ => r.train_args(&dir),
    };
    let line = format!("ether {}", shell_line(&args));
    let _ = writeln!(log, "sweep: RAYON_NUM_THREADS={threads} {line}");
    eprintln!("sweep: {} started: {line}", r.name());
    let err = log.try_clone().context("cannot share the log file")?;
    let child = {
        use std::os::unix::process::CommandExt;
        Command::new(exe)
            .args(&args)
            .env("RAYON_NUM_THREADS", threads.to_string())
            .stdin(Stdio::null())
            .stdout(log)
            .stderr(err)
            .process_group(0)
            .spawn()
            .with_context(|| format!("sweep: cannot start {line}"))?
    };
    Ok(Running {
        run: i,
        child,
        started: Instant::now(),
    })
}

/// `--slurm`: write `<out>/slurm/plan.tsv` (one line per unfinished run:
/// name, start arguments, resume arguments) and `<out>/slurm/sweep.sbatch`,
/// an array job with one task per line. Returns the script and the number
/// of tasks.
///
/// # Errors
/// An unwritable sweep folder.
pub fn write_slurm(
    plan: &Plan,
    partition: Option<&str>,
    time: Option<&str>,
    cpus: usize,
) -> Result<(PathBuf, usize)> {
    let cwd = std::env::current_dir().context("sweep: no current folder")?;
    let abs = |p: &Path| {
        if p.is_absolute() {
            p.to_path_buf()
        } else {
            cwd.join(p)
        }
    };
    let out = abs(&plan.out);
    let sdir = out.join("slurm");
    let logs = out.join("logs");
    for d in [&sdir, &logs] {
        std::fs::create_dir_all(d).with_context(|| format!("cannot create {}", d.display()))?;
    }
    let exe = std::env::current_exe().context("sweep: cannot find its own binary")?;
    let mut tsv = String::new();
    let mut n = 0usize;
    for r in &plan.runs {
        // Relative paths in the arguments (--config) are read from the
        // folder the sweep was written from (`#SBATCH --chdir`).
        let dir = plan.dir(r);
        if matches!(run_state(&dir, r.budget), RunState::Finished(_)) {
            continue;
        }
        let _ = writeln!(
            tsv,
            "{}\t{}\t{}",
            r.name(),
            shell_line(&r.train_args(&dir)),
            shell_line(&r.resume_args(&dir))
        );
        n += 1;
    }
    let plan_path = sdir.join("plan.tsv");
    std::fs::write(&plan_path, &tsv)
        .with_context(|| format!("cannot write {}", plan_path.display()))?;
    let q = |p: &Path| shell_word(&p.display().to_string());
    let mut s = String::from("#!/bin/bash\n");
    let _ = writeln!(
        s,
        "# Written by `ether sweep --slurm`: one array task per line of {}.",
        plan_path.display()
    );
    let _ = writeln!(
        s,
        "# A task resumes its run folder if it has a checkpoint (a requeued or"
    );
    let _ = writeln!(
        s,
        "# preempted task continues), else starts it, moving a folder without one aside."
    );
    let _ = writeln!(s, "#SBATCH --job-name=ether-sweep");
    let _ = writeln!(s, "#SBATCH --array=0-{}", n.saturating_sub(1));
    let _ = writeln!(s, "#SBATCH --requeue");
    let _ = writeln!(s, "#SBATCH --signal=B:TERM@120");
    let _ = writeln!(s, "#SBATCH --cpus-per-task={cpus}");
    let _ = writeln!(s, "#SBATCH --ntasks=1");
    if let Some(p) = partition {
        let _ = writeln!(s, "#SBATCH --partition={p}");
    }
    if let Some(t) = time {
        let _ = writeln!(s, "#SBATCH --time={t}");
    }
    let _ = writeln!(s, "#SBATCH --chdir={}", cwd.display());
    let _ = writeln!(s, "#SBATCH --output={}/slurm-%A_%a.out", logs.display());
    let _ = writeln!(s, "#SBATCH --open-mode=append");
    s.push_str("set -eu\n");
    let _ = writeln!(s, "ETHER={}", q(&exe));
    let _ = writeln!(s, "PLAN={}", q(&plan_path));
    let _ = writeln!(s, "OUT={}", q(&out));
    let _ = writeln!(s, "LOGS={}", q(&logs));
    s.push_str(
        r#"line=$(sed -n "$((SLURM_ARRAY_TASK_ID + 1))p" "$PLAN")
IFS=$'\t' read -r name start resume <<<"$line"
dir=$OUT/$name
exec >>"$LOGS/$name.log" 2>&1
export RAYON_NUM_THREADS=${SLURM_CPUS_PER_TASK:-1}
echo "sweep: task $SLURM_ARRAY_JOB_ID.$SLURM_ARRAY_TASK_ID (restart ${SLURM_RESTART_COUNT:-0}) on $(hostname) at $(date -u +%FT%TZ)"
# Finished for this plan: summary.json says so and, when the plan gives a
# budget, the run's (top-level, 2-space-indented) observations reach it.
budget=$(printf '%s\n' "$resume" | sed -n 's/.*--budget \([0-9][0-9]*\).*/\1/p')
obs=$(sed -n 's/^  "observations": *\([0-9][0-9]*\).*/\1/p' "$dir/summary.json" 2>/dev/null | head -n 1)
if grep -qs '"finished": *true' "$dir/summary.json" && { [ -z "$budget" ] || [ "${obs:-0}" -ge "$budget" ]; }; then
  echo "sweep: $name is finished"; exit 0
fi
if [ -f "$dir/checkpoint/state.json" ] || [ -f "$dir/checkpoint.old/state.json" ]; then
  echo "sweep: ether $resume"
  eval "exec \"\$ETHER\" $resume"
fi
if [ -e "$dir/.lock" ] && command -v flock >/dev/null && ! flock -n "$dir/.lock" true; then
  echo "sweep: $dir is in use by another process ($(cat "$dir/.lock")); not touched"; exit 1
fi
if [ -e "$dir" ]; then
  k=1; while [ -e "$dir.partial-$k" ]; do k=$((k + 1)); done
  echo "sweep: $dir had no checkpoint; moved to $dir.partial-$k"
  mv "$dir" "$dir.partial-$k"
fi
echo "sweep: ether $start"
eval "exec \"\$ETHER\" $start"
"#,
    );
    let script = sdir.join("sweep.sbatch");
    std::fs::write(&script, s).with_context(|| format!("cannot write {}", script.display()))?;
    Ok((script, n))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(agent: AgentKind, preset: Preset, n_neg: Option<usize>, sets: &[&str]) -> PlannedRun {
        PlannedRun {
            agent,
            preset,
            n_neg,
            seed: 10,
            config: None,
            sets: sets.iter().map(|s| s.to_string()).collect(),
            budget: None,
        }
    }

    #[test]
    fn names_are_the_campaigns_and_stable() {
        assert_eq!(
            run(AgentKind::R2d2, Preset::Repro, None, &[]).name(),
            "r2d2-repro-s10"
        );
        assert_eq!(
            run(AgentKind::EtherPlus, Preset::Paper, None, &[]).name(),
            "ether+-paper-s10"
        );
        assert_eq!(
            run(AgentKind::HigherPlusPlus, Preset::Repro, Some(4), &[]).name(),
            "higher++-n4-repro-s10"
        );
        let a = run(
            AgentKind::EtherPlus,
            Preset::Paper,
            None,
            &["r2d2.batch_size=32"],
        );
        let b = run(
            AgentKind::EtherPlus,
            Preset::Paper,
            None,
            &["r2d2.batch_size=16"],
        );
        // FNV-1a of the overrides, fixed here so a change of the hash (which
        // would orphan every existing run folder) fails this test
        assert_eq!(
            a.name(),
            format!("ether+-paper-s10-{:08x}", {
                let h = fnv1a(b"r2d2.batch_size=32");
                (h ^ (h >> 32)) as u32
            })
        );
        assert_eq!(fnv1a(b"a"), 0xaf63_dc4c_8601_ec8c);
        assert_ne!(a.name(), b.name());
        let mut c = a.clone();
        c.config = Some("configs/smoke.toml".into());
        assert_ne!(a.name(), c.name());
        assert_eq!(c.overrides()[0], "config=configs/smoke.toml");
    }

    #[test]
    fn shell_words_quote_what_the_shell_would_split() {
        assert_eq!(shell_word("r2d2.batch_size=4"), "r2d2.batch_size=4");
        assert_eq!(shell_word("her.gate=\"always\""), "'her.gate=\"always\"'");
        assert_eq!(shell_word("it's"), r"'it'\''s'");
        assert_eq!(shell_word(""), "''");
    }

    #[test]
    fn finished_is_read_from_summary_json_else_from_the_metrics() {
        let d = std::env::temp_dir().join(format!("ether-sweep-state-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        assert_eq!(run_state(&d, None), RunState::New);
        std::fs::create_dir_all(&d).unwrap();
        assert_eq!(run_state(&d, None), RunState::Partial);
        // no summary.json: the last metrics row against config.toml's budget
        std::fs::write(
            d.join("config.toml"),
            "# git commit abc\nbudget_obs = 480\n",
        )
        .unwrap();
        std::fs::write(d.join("metrics.jsonl"), "{\"step\":240}\n").unwrap();
        assert_eq!(run_state(&d, None), RunState::Partial);
        std::fs::create_dir_all(d.join("checkpoint")).unwrap();
        std::fs::write(d.join("checkpoint/state.json"), "{}").unwrap();
        assert_eq!(run_state(&d, None), RunState::Resumable(240));
        std::fs::write(d.join("metrics.jsonl"), "{\"step\":240}\n{\"step\":480}\n").unwrap();
        assert_eq!(run_state(&d, None), RunState::Finished(480));
        // a larger plan budget makes it resumable again
        assert_eq!(run_state(&d, Some(960)), RunState::Resumable(480));
        // summary.json, when there, decides
        let summary = |fin: bool, obs: u64| {
            let text = format!("{{\"schema\": 1, \"finished\": {fin}, \"observations\": {obs}, \"budget_obs\": 480}}");
            std::fs::write(d.join("summary.json"), text).unwrap();
        };
        summary(false, 480);
        assert_eq!(run_state(&d, None), RunState::Resumable(480));
        summary(true, 500);
        assert_eq!(run_state(&d, None), RunState::Finished(500));
        assert_eq!(run_state(&d, Some(960)), RunState::Resumable(500));
        // a finished run whose checkpoint was deleted stays finished
        std::fs::remove_dir_all(d.join("checkpoint")).unwrap();
        assert_eq!(run_state(&d, None), RunState::Finished(500));
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn moving_aside_takes_the_first_free_number() {
        let base = std::env::temp_dir().join(format!("ether-sweep-aside-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&base);
        let d = base.join("r2d2-repro-s10");
        for k in 1..=2 {
            std::fs::create_dir_all(&d).unwrap();
            std::fs::write(d.join("x"), k.to_string()).unwrap();
            let to = move_aside(&d).unwrap();
            assert_eq!(to, base.join(format!("r2d2-repro-s10.partial-{k}")));
            assert_eq!(
                std::fs::read_to_string(to.join("x")).unwrap(),
                k.to_string()
            );
            assert!(!d.exists());
        }
        std::fs::remove_dir_all(&base).unwrap();
    }

    #[test]
    fn a_plan_file_gives_the_keys_and_flags_replace_them() {
        let base = std::env::temp_dir().join(format!("ether-sweep-plan-{}", std::process::id()));
        std::fs::create_dir_all(&base).unwrap();
        let file = base.join("plan.toml");
        std::fs::write(
            &file,
            "agents = [\"r2d2\", \"higher++\"]\npresets = [\"repro\"]\nn_neg = [2, 4]\n\
             seeds = [10, 20]\nset = [\"r2d2.batch_size=8\"]\nbudget = 960\nout = \"sw\"\n",
        )
        .unwrap();
        let mut args = SweepArgs {
            plan: Some(file.clone()),
            agents: vec![],
            seeds: vec![30],
            presets: vec![],
            n_neg: vec![],
            config: None,
            sets: vec![],
            budget: None,
            out: None,
            dry_run: true,
            local: false,
            jobs: 1,
            slurm: false,
            partition: None,
            time: None,
            cpus: None,
        };
        let plan = Plan::from_args(&args).unwrap();
        let h = {
            let h = fnv1a(b"r2d2.batch_size=8");
            (h ^ (h >> 32)) as u32
        };
        let names: Vec<String> = plan.runs.iter().map(PlannedRun::name).collect();
        assert_eq!(
            names,
            [
                format!("r2d2-repro-s30-{h:08x}"),
                format!("higher++-n2-repro-s30-{h:08x}"),
                format!("higher++-n4-repro-s30-{h:08x}"),
            ]
        );
        assert_eq!(plan.out, PathBuf::from("sw"));
        assert!(plan.runs.iter().all(|r| r.budget == Some(960)));
        // an unknown key names the file; a bad --set names the run and key
        std::fs::write(&file, "agent = [\"r2d2\"]\n").unwrap();
        let e = format!("{:#}", Plan::from_args(&args).unwrap_err());
        assert!(e.contains("plan.toml") && e.contains("agent"), "{e}");
        args.plan = None;
        args.agents = vec![AgentKind::R2d2];
        args.out = Some("sw".into());
        args.sets = vec!["r2d2.batch_size=x".into()];
        let e = format!("{:#}", Plan::from_args(&args).unwrap_err());
        assert!(
            e.contains("run r2d2-paper-s30-") && e.contains("`r2d2.batch_size`"),
            "{e}"
        );
        std::fs::remove_dir_all(&base).unwrap();
    }
}
