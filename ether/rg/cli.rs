//! `ether rg`: collect successor frames (with their goals and the symbolic
//! view of the same frame) from the env under the expert or a random policy,
//! train the referential game on them, print per-epoch train / validation
//! accuracy and the alignment metrics, and write a run folder
//! (`config.toml`, `metrics.jsonl`, TensorBoard events, `accuracy.svg`, and
//! after every epoch `checkpoint/` with the model, Adam and the game's RNG,
//! from which `ether rg --resume DIR` continues bit for bit, and the
//! epoch's language analysis `rg/round-NNNN/` with its `rg_lang/*` keys,
//! see [`crate::rg::language`]). `ether rg show RUN` prints a sample of a
//! round's message dump. [`rollout`] is shared with `ether cooccurrence`.

use crate::config::Config;
use crate::env::cli::Policy;
use crate::env::expert::Expert;
use crate::env::tokenizer::Tokenizer;
use crate::env::vec_env::stream_seed;
use crate::env::wrappers::Shared;
use crate::env::{Action, PaperConfig, PaperEnv};
use crate::logging::plot::{write_chart, Chart, Series};
use crate::logging::Logger;
use crate::rg::cooccurrence::policy_name;
use crate::rg::data::{Split, Stimuli};
use crate::rg::game::RgModel;
use crate::run_folder::{
    checkpoint_dir, cut_back, rng_from, rng_state, swap_in_checkpoint, write_atomic, RngState,
};
use anyhow::{bail, Context, Result};
use clap::Args;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Arguments of `ether rg`.
#[derive(Debug, Args)]
#[command(args_conflicts_with_subcommands = true)]
pub struct RgArgs {
    /// `ether rg show RUN --round N`: a sample of a round's message dump.
    #[command(subcommand)]
    pub action: Option<RgAction>,
    /// Who acts while the stimuli are collected.
    #[arg(long, value_enum, default_value_t = Policy::Expert)]
    pub stimuli: Policy,
    /// Episodes to collect.
    #[arg(long, default_value_t = 1000)]
    pub episodes: usize,
    /// TOML preset merged into the defaults.
    #[arg(long, conflicts_with = "resume")]
    pub config: Option<PathBuf>,
    /// Override a config key, e.g. `--set rg.k_train=15` (repeatable). With
    /// `--resume` only `rg.epochs` and `rg.early_stop_acc` may change.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub sets: Vec<String>,
    /// Run folder (default `runs/rg-<stimuli>-<seed>`); it must not exist yet.
    #[arg(long, conflicts_with = "resume")]
    pub out: Option<PathBuf>,
    /// Continue the run in this folder from its last finished epoch (its
    /// stimuli, episodes and config are the run's own).
    #[arg(long, value_name = "DIR")]
    pub resume: Option<PathBuf>,
    /// Kernel policy (overrides `compute.kernels`): `auto`, or e.g.
    /// `gemm=faer|avx2|avx512,conv=im2col|winograd|direct,cols=N,malloc=keep|system`.
    #[arg(long, value_name = "POLICY")]
    pub kernels: Option<String>,
    /// Operand precision of the big products (overrides `compute.precision`):
    /// `fp32`, `bf16` or `auto`.
    #[arg(long, value_name = "fp32|bf16|auto")]
    pub precision: Option<String>,
}

/// Subcommands of `ether rg`.
#[derive(Debug, clap::Subcommand)]
pub enum RgAction {
    /// Print a sample of an RG round's message dump (stimulus, visible
    /// objects, message words, the listener's choice) and write a PNG strip
    /// of the stimuli; for `ether rg` and ETHER / ETHER+ run folders.
    Show(crate::rg::language::ShowArgs),
}

/// What `checkpoint/state.json` of an `ether rg` run folder holds besides
/// the model (`checkpoint/model.safetensors`: parameters, BN buffers, Adam).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
struct RgState {
    /// `expert` or `random`, and how many episodes the stimuli came from.
    stimuli: String,
    episodes: usize,
    /// Epochs finished.
    epoch: usize,
    /// The game's RNG (distractors, augmentations, dropout, Gumbel noise)
    /// after that epoch.
    rng: RngState,
    /// (epoch, accuracy) so far, for `accuracy.svg`.
    train_curve: Vec<(f64, f64)>,
    val_curve: Vec<(f64, f64)>,
    /// Bytes of `metrics.jsonl` after that epoch (a resume cuts a killed
    /// run's partial tail back to it).
    metrics_bytes: u64,
}

pub use crate::config::paper_config;

/// Play `episodes` episodes under `policy` and call `on_step(env, done)` after
/// every step (the env then shows the successor frame; on `done` it is reset
/// right after the call).
pub fn rollout(
    policy: Policy,
    episodes: usize,
    pc: PaperConfig,
    seed: u64,
    mut on_step: impl FnMut(&PaperEnv, bool),
) {
    let shared = Shared::new(pc);
    let mut env = PaperEnv::new(
        shared,
        ChaCha8Rng::seed_from_u64(stream_seed(seed, "rg_env", 0)),
    );
    let mut rng = ChaCha8Rng::seed_from_u64(stream_seed(seed, "rg_policy", 0));
    let mut expert = Expert::new();
    for _ in 0..episodes {
        expert.reset();
        loop {
            let a = match policy {
                Policy::Expert => expert.act(env.level()),
                Policy::Random => Action::from_id(rng.random_range(0..Action::COUNT))
                    .expect("ids below Action::COUNT are actions"),
            };
            let tr = env.step(a);
            on_step(&env, tr.done);
            if tr.done {
                env.reset();
                break;
            }
        }
    }
}

/// D_RG for `ether rg`: the successor frame of every step of `episodes`
/// episodes under `policy` (with its goal and symbolic view), episodes marked.
pub fn collect_stimuli(policy: Policy, episodes: usize, cfg: &Config) -> Stimuli {
    let pc = paper_config(cfg);
    let mut data = Stimuli::new(pc.obs_len(), cfg.rg.capacity, cfg.rg.train_frac);
    let mut buf = vec![0.0f32; pc.obs_len()];
    rollout(policy, episodes, pc, cfg.seed, |env, done| {
        env.write_obs(&mut buf);
        data.push(&buf, *env.goal(), *env.symbolic());
        if done {
            data.end_episode();
        }
    });
    data
}

/// Runs `ether rg`.
///
/// # Errors
/// Bad config or arguments, too few stimuli for the distractors, an existing
/// or unwritable run folder, or (with `--resume`) a missing or corrupt
/// checkpoint.
pub fn run(args: RgArgs) -> Result<()> {
    if let Some(RgAction::Show(a)) = &args.action {
        return crate::rg::language::show(a);
    }
    if let Some(dir) = &args.resume {
        return resume(dir, &args.sets, kernels_cli(&args));
    }
    let mut cfg = Config::load(args.config.as_deref(), &args.sets)?;
    let kernels = crate::kernels::install(kernels_cli(&args), &mut cfg)?;
    if args.episodes == 0 {
        bail!("--episodes must be > 0");
    }
    if cfg.rg.object_centric && cfg.rg.descriptive && args.episodes < 2 {
        bail!("the object-centric descriptive game needs --episodes >= 2 (its replacement comes from another episode)");
    }
    let name = policy_name(args.stimuli);
    let out = args
        .out
        .clone()
        .unwrap_or_else(|| PathBuf::from(format!("runs/rg-{name}-{}", cfg.seed)));
    // (`prepare_dir` below refuses a path that is a file.)
    let non_empty = std::fs::read_dir(&out).is_ok_and(|mut d| d.next().is_some());
    if non_empty {
        bail!(
            "run folder {} already exists; pick another --out or continue it with `ether rg --resume {}`",
            out.display(),
            out.display()
        );
    }
    // Collect and check the stimuli before anything is written.
    let data = collect_checked(args.stimuli, args.episodes, &cfg)?;
    prepare_dir(&out)?;
    let _lock = crate::run_folder::lock_folder(&out)?;
    crate::kernels::write(&out, &kernels)?;
    write_atomic(
        &out.join("config.toml"),
        format!(
            "# git commit {}\n{}",
            crate::r2d2::train::git_commit(),
            cfg.to_toml()
        )
        .as_bytes(),
    )?;
    train_game(&cfg, &data, (name, args.episodes), &out, None)
}

/// `--kernels` and `--precision`.
fn kernels_cli(args: &RgArgs) -> crate::kernels::Cli<'_> {
    crate::kernels::Cli {
        kernels: args.kernels.as_deref(),
        precision: args.precision.as_deref(),
    }
}

/// `ether rg --resume DIR [--set rg.epochs=N] [--set rg.early_stop_acc=X]`.
fn resume(dir: &Path, sets: &[String], kernels: crate::kernels::Cli) -> Result<()> {
    const MAY_CHANGE: [&str; 2] = ["rg.epochs", "rg.early_stop_acc"];
    for s in sets {
        let key = s.split('=').next().unwrap_or("").trim();
        if !MAY_CHANGE.contains(&key) {
            bail!(
                "--resume: `--set {s}` would change the run's config; only {} may change \
                 when a run continues",
                MAY_CHANGE.join(" and ")
            );
        }
    }
    let cp = dir.join("config.toml");
    let text = std::fs::read_to_string(&cp).with_context(|| {
        format!(
            "--resume: cannot read {} (not an `ether rg` run folder?)",
            cp.display()
        )
    })?;
    let mut cfg = Config::load(Some(&cp), sets)
        .with_context(|| format!("--resume: cannot use {}", cp.display()))?;
    let _lock = crate::run_folder::lock_folder(dir)?;
    crate::kernels::resume_run(dir, kernels, &mut cfg)?;
    let sp = checkpoint_dir(dir).join("state.json");
    let st: RgState = serde_json::from_str(&std::fs::read_to_string(&sp).with_context(|| {
        format!(
            "--resume: cannot read {} (did the run finish an epoch?)",
            sp.display()
        )
    })?)
    .with_context(|| format!("--resume: {} is corrupt", sp.display()))?;
    let policy = match [Policy::Expert, Policy::Random]
        .into_iter()
        .find(|&p| policy_name(p) == st.stimuli)
    {
        Some(p) => p,
        None => bail!(
            "--resume: {} names stimuli `{}` (expected expert or random)",
            sp.display(),
            st.stimuli
        ),
    };
    let last_val = st.val_curve.last().map_or(0.0, |p| p.1);
    if st.epoch > 0 && last_val >= cfg.rg.early_stop_acc {
        bail!(
            "--resume: the run in {} stopped at epoch {} with validation accuracy {last_val:.3} ≥ \
             rg.early_stop_acc = {}; raise it with --set rg.early_stop_acc=X to go on",
            dir.display(),
            st.epoch,
            cfg.rg.early_stop_acc
        );
    }
    if st.epoch >= cfg.rg.epochs {
        bail!(
            "--resume: the run in {} already finished its {} epochs (rg.epochs = {}); \
             continue it with --set rg.epochs=N, N > {}",
            dir.display(),
            st.epoch,
            cfg.rg.epochs,
            st.epoch
        );
    }
    if let Some(w) = crate::r2d2::train::commit_mismatch(&text) {
        eprintln!("warning: {w}");
    }
    let data = collect_checked(policy, st.episodes, &cfg)?;
    if !sets.is_empty() {
        // The folder's config says what the continued run uses; the first
        // line still names the commit that started it.
        let first = text.lines().next().unwrap_or("");
        write_atomic(&cp, format!("{first}\n{}", cfg.to_toml()).as_bytes())?;
    }
    let episodes = st.episodes;
    train_game(&cfg, &data, (policy_name(policy), episodes), dir, Some(st))
}

/// [`collect_stimuli`], then check there are enough for the distractors.
fn collect_checked(policy: Policy, episodes: usize, cfg: &Config) -> Result<Stimuli> {
    let data = collect_stimuli(policy, episodes, cfg);
    let n_train = data.n_train();
    let n_val = data.len() - n_train;
    // the object-centric game also keeps the listener's copy and the
    // descriptive replacement out of the distractors
    let spare = if cfg.rg.object_centric { 2 } else { 0 };
    if n_train <= cfg.rg.k_train + spare
        || n_train < 2
        || n_val < 2
        || data.len() <= cfg.rg.k_val + spare
    {
        bail!(
            "{} stimuli from {episodes} episodes: the train split ({n_train}) must exceed rg.k_train = {} \
             (+ {spare} in the object-centric game) and the validation split ({n_val}) must hold 2; \
             raise --episodes or lower rg.k_train",
            data.len(),
            cfg.rg.k_train
        );
    }
    println!(
        "rg: {} stimuli ({n_train} train, {n_val} validation) from {episodes} {} episodes",
        data.len(),
        policy_name(policy)
    );
    let (tr_distinct, tr_ceiling) = data.duplicates(Split::Train, cfg.rg.k_train);
    let (va_distinct, va_ceiling) = data.duplicates(Split::Validation, cfg.rg.k_val);
    println!(
        "rg: {tr_distinct} distinct frames in the train pool, {va_distinct} in the validation pool \
         (train ∪ validation); a listener that must guess among identical frames is capped at \
         {tr_ceiling:.3} (train, K = {}) and {va_ceiling:.3} (validation, K = {})",
        cfg.rg.k_train,
        cfg.rg.k_val
    );
    Ok(data)
}

/// Train the game on `data` into the run folder `out`, from scratch or from
/// the checkpoint whose state is `from`; a checkpoint after every epoch.
fn train_game(
    cfg: &Config,
    data: &Stimuli,
    (name, episodes): (&str, usize),
    out: &Path,
    from: Option<RgState>,
) -> Result<()> {
    let pc = paper_config(cfg);
    let (channels, side) = (3 * pc.frame_stack, pc.obs_size);
    let mut rng = ChaCha8Rng::seed_from_u64(stream_seed(cfg.seed, "rg_init", 0));
    let mut model = RgModel::new(&cfg.rg, channels, side, cfg.net.encoder_channels, &mut rng);
    let mut rng = ChaCha8Rng::seed_from_u64(stream_seed(cfg.seed, "rg_train", 0));
    let (mut tr_curve, mut va_curve) = (Vec::new(), Vec::new());
    let mut first = 1;
    if let Some(st) = from {
        let mp = checkpoint_dir(out).join("model.safetensors");
        nn::checkpoint::load(&mp, &mut model.params, Some(&mut model.adam))
            .context("--resume: cannot load the model")?;
        rng = rng_from(&st.rng);
        (tr_curve, va_curve) = (st.train_curve, st.val_curve);
        first = st.epoch + 1;
        // Drop the rows a killed run wrote after its last checkpoint.
        cut_back(&out.join("metrics.jsonl"), st.metrics_bytes)?;
        println!("resuming at epoch {first} of {}", cfg.rg.epochs);
    }
    let tok = Tokenizer::new(cfg.env.truncate_last_goal_word);
    let mut log = Logger::open(out, cfg.log.tensorboard)?;
    let run_t0 = std::time::Instant::now();
    for epoch in first..=cfg.rg.epochs {
        let t0 = std::time::Instant::now();
        // A line on stderr every 10 s inside an epoch (a paper-size epoch takes minutes).
        let mut last = std::time::Instant::now();
        let mut tell = |done: usize, total: usize, s: &crate::rg::PassStats| {
            if last.elapsed().as_secs() >= 10 && done < total {
                last = std::time::Instant::now();
                let ms = s.ms_per_batch();
                eprintln!(
                    "epoch {epoch}: {done}/{total} updates, train acc so far {:.3}, {ms:.0} ms/update, \
                     train pass ends in ≈ {:.0} s",
                    s.accuracy(),
                    ms * (total - done) as f64 / 1e3
                );
            }
        };
        let tr = model.pass_with(data, &tok, Split::Train, &mut rng, &mut tell);
        let va = model.pass(data, &tok, Split::Validation, &mut rng);
        for (k, v) in tr.rows("rg").into_iter().chain(va.rows("rg_val")) {
            log.record(&k, v);
        }
        log.record("time/epoch_s", t0.elapsed().as_secs_f64());
        log.record("time/rg_update_ms", tr.ms_per_batch());
        log.record("time/rg_val_batch_ms", va.ms_per_batch());
        // one RG round per epoch: rg_lang/* keys and rg/round-NNNN/
        let lang = crate::rg::language::record_round(
            &mut log,
            epoch as u64,
            data,
            &tok,
            &va,
            cfg.rg.language_sample,
        )?;
        log.dump(epoch as u64)?;
        // Every epoch reaches the disk (an epoch of a paper-size run takes minutes).
        log.flush()?;
        let al = |s: &crate::rg::PassStats| {
            s.alignment
                .percent()
                .iter()
                .map(|(k, v)| format!("{k} {v:.1}"))
                .collect::<Vec<_>>()
                .join(", ")
        };
        println!(
            "epoch {epoch}: train acc {:.3} (loss {:.4}, len {:.2}, τ {:.2}, max p {:.2}, MI {:.2}, {} updates, {:.0} ms/update) | \
             val acc {:.3} (len {:.2}, {} distinct messages of {}, {} first tokens, message ceiling {:.3}) | val alignment %: {} [{:.1}s{}]",
            tr.accuracy(),
            tr.loss / tr.batches.max(1) as f64,
            tr.mean_length(),
            tr.mean_temperature(),
            tr.mean_max_prob(),
            tr.mean_information(),
            tr.batches,
            tr.ms_per_batch(),
            va.accuracy(),
            va.mean_length(),
            va.messages.len(),
            va.games,
            va.distinct_first_tokens(),
            va.message_ceiling(),
            al(&va),
            t0.elapsed().as_secs_f64(),
            eta(epoch, cfg.rg.epochs, run_t0.elapsed().as_secs_f64() / (epoch + 1 - first) as f64)
        );
        if let Some(l) = &lang {
            println!("epoch {epoch}: {}", crate::rg::language::one_line(l));
        }
        tr_curve.push((epoch as f64, tr.accuracy()));
        va_curve.push((epoch as f64, va.accuracy()));
        let state = RgState {
            stimuli: name.to_string(),
            episodes,
            epoch,
            rng: rng_state(&rng),
            train_curve: tr_curve.clone(),
            val_curve: va_curve.clone(),
            metrics_bytes: std::fs::metadata(out.join("metrics.jsonl"))
                .with_context(|| format!("cannot stat {}", out.join("metrics.jsonl").display()))?
                .len(),
        };
        let meta = BTreeMap::from([("epoch".to_string(), epoch.to_string())]);
        swap_in_checkpoint(out, |ck| {
            let mp = ck.join("model.safetensors");
            nn::checkpoint::save(&mp, &model.params, Some(&model.adam), &meta)
                .with_context(|| format!("cannot write {}", mp.display()))?;
            write_atomic(
                &ck.join("state.json"),
                serde_json::to_string_pretty(&state)?.as_bytes(),
            )
        })?;
        write_curves(out, name, &tr_curve, &va_curve)?;
        if va.accuracy() >= cfg.rg.early_stop_acc {
            println!("validation accuracy ≥ {}: stopping", cfg.rg.early_stop_acc);
            break;
        }
    }
    log.flush()?;
    println!("run folder: {}", out.display());
    Ok(())
}

/// `"; epoch 60 in ≈ 1.9 h"`: when the last epoch ends at `per_epoch`
/// seconds an epoch (empty after the last one).
fn eta(epoch: usize, epochs: usize, per_epoch: f64) -> String {
    let left = epochs.saturating_sub(epoch) as f64 * per_epoch;
    match left {
        _ if epoch >= epochs => String::new(),
        l if l < 120.0 => format!("; epoch {epochs} in ≈ {l:.0} s"),
        l if l < 7200.0 => format!("; epoch {epochs} in ≈ {:.0} min", l / 60.0),
        l => format!("; epoch {epochs} in ≈ {:.1} h", l / 3600.0),
    }
}

/// `accuracy.svg` and `accuracy.png`: train and validation accuracy against the epoch.
fn write_curves(out: &Path, name: &str, train: &[(f64, f64)], val: &[(f64, f64)]) -> Result<()> {
    write_chart(
        &out.join("accuracy"),
        &Chart {
            title: &format!("referential game ({name} stimuli)"),
            x_label: "epoch",
            y_label: "accuracy",
            series: &[Series::new("train", train), Series::new("validation", val)],
            refs: &[],
        },
    )
}

/// Create the run folder; refuse a path that is a file.
pub fn prepare_dir(out: &Path) -> Result<()> {
    if out.is_file() {
        bail!("--out {} is a file, not a directory", out.display());
    }
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))
}

/// Arguments of `ether cooccurrence`.
#[derive(Debug, Args)]
pub struct CooccurrenceArgs {
    /// Who acts.
    #[arg(long, value_enum, default_value_t = Policy::Expert)]
    pub policy: Policy,
    /// Episodes to play.
    #[arg(long, default_value_t = 1000)]
    pub episodes: usize,
    /// Master seed.
    #[arg(long, default_value_t = 10)]
    pub seed: u64,
    /// Output folder (CSV, one SVG per goal).
    #[arg(long)]
    pub out: PathBuf,
}

/// Runs `ether cooccurrence`.
///
/// # Errors
/// Zero episodes or an unwritable output folder.
pub fn run_cooccurrence(args: CooccurrenceArgs) -> Result<()> {
    use crate::rg::cooccurrence::{bar_chart_svg, goal_name, Cooccurrence};
    if args.episodes == 0 {
        bail!("--episodes must be > 0");
    }
    prepare_dir(&args.out)?;
    let name = policy_name(args.policy);
    let mut co = Cooccurrence::default();
    rollout(
        args.policy,
        args.episodes,
        PaperConfig::default(),
        args.seed,
        |env, _| {
            co.add(&env.level().mission.desc, env.symbolic());
        },
    );
    let csv = args.out.join(format!("cooccurrence_{name}.csv"));
    std::fs::write(&csv, co.csv(name))
        .with_context(|| format!("cannot write {}", csv.display()))?;
    for (g, h) in co.goals.values() {
        let title = format!("{name}: goal \"{}\" ({} frames)", goal_name(g), h.frames);
        let file = args
            .out
            .join(format!("{name}_{}.svg", goal_name(g).replace(' ', "_")));
        std::fs::write(&file, bar_chart_svg(&title, g, h))
            .with_context(|| format!("cannot write {}", file.display()))?;
    }
    let (ch, cn, sh, sn) = co.summary();
    println!(
        "{name} ({} episodes, {} goals): goal colour most observed in {ch}/{cn} goals, \
         goal shape most observed in {sh}/{sn} goals",
        args.episodes,
        co.goals.len()
    );
    println!("wrote {} and {} SVG charts", csv.display(), co.goals.len());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::eta;

    #[test]
    fn eta_names_the_last_epoch_and_a_readable_unit() {
        assert_eq!(eta(60, 60, 200.0), "");
        assert_eq!(eta(59, 60, 90.0), "; epoch 60 in ≈ 90 s");
        assert_eq!(eta(50, 60, 200.0), "; epoch 60 in ≈ 33 min");
        assert_eq!(eta(6, 60, 200.0), "; epoch 60 in ≈ 3.0 h");
    }
}
