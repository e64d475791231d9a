//! Run configuration: one serde struct with a doc line per field (cleanrl's
//! `Args`), defaults equal to the paper's R2D2 setup (spec §3.1–3.2), loaded
//! from a TOML preset and overridden by `--set a.b=value`, written back into
//! the run folder.
//!
//! Loading merges the file and the overrides into the TOML tree of the
//! defaults and deserialises it with unknown fields denied, so a misspelt key
//! is an error naming it; [`Config::validate`] then checks ranges and the
//! relations between fields (burn-in < unroll, n-step < training window, ...).
//!
//! To add a field: add it with a doc comment and a default here, check its
//! range in `validate`, and mention it in the preset files under `configs/`.

use anyhow::{anyhow, bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::fmt::Write as _;
use std::path::Path;

/// Everything a training run reads.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// Master seed; every RNG stream is derived from it by name.
    pub seed: u64,
    /// Observation budget summed over actors (the paper: 200 000).
    pub budget_obs: u64,
    pub env: EnvConfig,
    pub r2d2: R2d2Config,
    pub net: NetConfig,
    pub feedback: FeedbackConfig,
    pub log: LogConfig,
    /// The referential game (spec §3.4–3.5, §4.3–4.4).
    pub rg: crate::rg::RgConfig,
    /// Agent this run trains (`ether train --agent`; informs `--resume`).
    pub agent: crate::her::AgentKind,
    /// Preset the agent's values came from (informative; the values are the keys themselves).
    pub preset: crate::her::Preset,
    /// Hindsight relabelling and the instruction generator / RG schedules (spec §3.3, §3.6, §7.3–7.9).
    pub her: crate::her::HerConfig,
    /// Which kernels compute (not the algorithm: results differ in the last bits).
    pub compute: ComputeConfig,
}

/// The kernel policy (`tensor::KernelPolicy`, recorded in `kernels.json`).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct ComputeConfig {
    /// Kernel policy: `auto` (this CPU's fastest) or overrides such as
    /// `gemm=faer|avx2|avx512,conv=im2col|winograd|direct|winograd+direct,cols=N,malloc=keep|system`;
    /// `--kernels` overrides it.
    pub kernels: String,
    /// Operand precision of the big products [O]: `fp32` (default), `bf16`
    /// (bf16 operands rounded to nearest even, f32 accumulation; the portable
    /// kernel with a warning where the CPU lacks AVX512-BF16), or `auto`
    /// (`bf16` where the CPU has AVX512-BF16, else `fp32`); `--precision`
    /// overrides it. Recorded in `kernels.json` with the kernels.
    pub precision: String,
}

impl Default for ComputeConfig {
    fn default() -> Self {
        Self {
            kernels: "auto".into(),
            precision: "fp32".into(),
        }
    }
}

/// Environment and wrappers (spec §1).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct EnvConfig {
    /// Number of synchronous actors / envs.
    pub num_actors: usize,
    /// Episode step limit, treated as terminal.
    pub max_steps: u32,
    /// Observation side in pixels: 56 (the code) or 64 (the paper's text, bilinear resize).
    pub obs_size: usize,
    /// Bug-compat: overwrite the goal's last word with EoS, as the original runs did.
    pub truncate_last_goal_word: bool,
}

/// How the target network follows the online one.
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum TargetUpdate {
    /// θ̄ ← (1 − τ)θ̄ + τθ after every update (the original code).
    Polyak,
    /// Hard copy every `hard_update_interval` updates (the paper's text).
    Hard,
}

/// Importance-sampling weight formula.
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum IsWeights {
    /// `(N · p_i)^(−β)` with the stored priority p_i (the original code).
    Original,
    /// Textbook PER: `(N · P(i))^(−β) / max_j w_j`.
    Normalised,
}

/// R2D2 hyper-parameters (spec §3.1).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct R2d2Config {
    /// Sequence length stored in replay.
    pub unroll: usize,
    /// Overlap between consecutive sequences of one actor.
    pub overlap: usize,
    /// Steps run without gradient to warm the recurrent state (0 = no burn-in ablation).
    pub burn_in: usize,
    /// n of the n-step target.
    pub n_step: usize,
    pub discount: f64,
    /// Replay capacity in observations (sequences = capacity / (unroll − overlap)).
    pub replay_capacity_obs: usize,
    /// Learning starts once this many transitions were handled and stored.
    pub min_replay_obs: usize,
    /// Sequences per learner update.
    pub batch_size: usize,
    /// Learner updates per cycle.
    pub updates_per_cycle: usize,
    /// Finished episodes (all actors) per cycle.
    pub episodes_per_cycle: usize,
    pub learning_rate: f64,
    pub adam_eps: f64,
    pub adam_beta1: f64,
    pub adam_beta2: f64,
    /// Global gradient-norm clip.
    pub grad_clip_norm: f64,
    pub target_update: TargetUpdate,
    /// τ of the Polyak update.
    pub polyak_tau: f64,
    /// Updates between hard copies (`target_update = "hard"`).
    pub hard_update_interval: usize,
    /// α.
    pub priority_exponent: f64,
    /// β (constant).
    pub is_exponent: f64,
    /// η: mix of max and mean |δ|.
    pub priority_eta: f64,
    pub is_weights: IsWeights,
    /// Decay constant (env steps) of the per-actor ε schedule.
    pub epsilon_decay_steps: f64,
}

/// Network sizes (spec §4.2).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct NetConfig {
    /// Goal token embedding width.
    pub goal_embed: usize,
    /// Goal GRU hidden size.
    pub goal_hidden: usize,
    /// Width of the goal encoding fed to FiLM.
    pub goal_out: usize,
    /// Encoder channels of the three stride-2 convs.
    pub encoder_channels: [usize; 3],
    /// Channels inside the FiLM blocks.
    pub film_channels: usize,
    /// Number of FiLM blocks.
    pub film_blocks: usize,
    /// Widths of the MLP after FiLM.
    pub mlp: Vec<usize>,
    /// Previous-action embedding width.
    pub action_embed: usize,
    /// LSTM core hidden size.
    pub lstm_hidden: usize,
}

/// Rewards stored for learning (spec §3.2).
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct FeedbackConfig {
    /// Feedback on every non-success step.
    pub failure: f32,
    /// Feedback on the success step (before shaping).
    pub success: f32,
    /// Multiply the success feedback by (1 − t/max_steps).
    pub length_shaping: bool,
}

/// Logging, evaluation and checkpoints.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct LogConfig {
    /// Finished training episodes per success-ratio block (the paper's metric).
    pub block_episodes: usize,
    /// Observations between greedy evaluations (0 = only at the end).
    pub eval_every_obs: u64,
    /// Fresh episodes per greedy evaluation.
    pub eval_episodes: usize,
    /// Observations between checkpoints (0 = only at the end).
    pub checkpoint_every_obs: u64,
    /// Minutes of wall clock between checkpoints as well (0 = off): whichever
    /// of the two comes first, so a killed run loses at most this much [O].
    pub checkpoint_every_min: f64,
    /// Write a TensorBoard event file.
    pub tensorboard: bool,
}

impl Default for Config {
    fn default() -> Self {
        Self {
            seed: 10,
            budget_obs: 200_000,
            env: EnvConfig::default(),
            r2d2: R2d2Config::default(),
            net: NetConfig::default(),
            feedback: FeedbackConfig::default(),
            log: LogConfig::default(),
            rg: crate::rg::RgConfig::default(),
            agent: crate::her::AgentKind::R2d2,
            preset: crate::her::Preset::Paper,
            her: crate::her::HerConfig::default(),
            compute: ComputeConfig::default(),
        }
    }
}

impl Default for EnvConfig {
    fn default() -> Self {
        Self {
            num_actors: 32,
            max_steps: 40,
            obs_size: 56,
            truncate_last_goal_word: false,
        }
    }
}

impl Default for R2d2Config {
    fn default() -> Self {
        Self {
            unroll: 20,
            overlap: 10,
            burn_in: 10,
            n_step: 3,
            discount: 0.98,
            replay_capacity_obs: 10_000,
            min_replay_obs: 5_000,
            batch_size: 64,
            updates_per_cycle: 40,
            episodes_per_cycle: 16,
            learning_rate: 6.25e-5,
            adam_eps: 1e-12,
            adam_beta1: 0.9,
            adam_beta2: 0.999,
            grad_clip_norm: 0.5,
            target_update: TargetUpdate::Polyak,
            polyak_tau: 4e-4,
            hard_update_interval: 2_500,
            priority_exponent: 0.9,
            is_exponent: 0.6,
            priority_eta: 0.9,
            is_weights: IsWeights::Original,
            epsilon_decay_steps: 10_000.0,
        }
    }
}

impl Default for NetConfig {
    fn default() -> Self {
        Self {
            goal_embed: 256,
            goal_hidden: 1024,
            goal_out: 256,
            encoder_channels: [32, 32, 64],
            film_channels: 64,
            film_blocks: 2,
            mlp: vec![256, 128, 64],
            action_embed: 256,
            lstm_hidden: 1024,
        }
    }
}

impl Default for FeedbackConfig {
    fn default() -> Self {
        Self {
            failure: -1.0,
            success: 1.0,
            length_shaping: true,
        }
    }
}

impl Default for LogConfig {
    fn default() -> Self {
        Self {
            block_episodes: 256,
            eval_every_obs: 50_000,
            eval_episodes: 256,
            checkpoint_every_obs: 50_000,
            checkpoint_every_min: 15.0,
            tensorboard: true,
        }
    }
}

/// Parse the right-hand side of `--set key=value`: a TOML value if it parses
/// as one (`3`, `1e-4`, `true`, `"x"`, `[1, 2]`), else a bare string.
fn parse_value(raw: &str) -> toml::Value {
    let doc = format!("v = {raw}");
    match doc.parse::<toml::Table>() {
        Ok(mut t) => t
            .remove("v")
            .unwrap_or_else(|| toml::Value::String(raw.into())),
        Err(_) => toml::Value::String(raw.to_string()),
    }
}

/// Merge `src` into `dst`; keys absent from `dst` are errors naming the
/// dotted path and, if one is close, the nearest keys of `known` (every
/// dotted key of the defaults). An integer given for a float key becomes a
/// float (`learning_rate=1`).
fn merge(
    dst: &mut toml::Table,
    src: &toml::Table,
    prefix: &str,
    origin: &str,
    known: &[String],
) -> Result<()> {
    for (k, v) in src {
        let path = if prefix.is_empty() {
            k.clone()
        } else {
            format!("{prefix}.{k}")
        };
        match (dst.get_mut(k), v) {
            (None, _) => bail!(
                "{origin}: unknown config key `{path}`{}",
                suggestion(&path, known)
            ),
            (Some(toml::Value::Table(d)), toml::Value::Table(s)) => {
                merge(d, s, &path, origin, known)?
            }
            (Some(toml::Value::Table(_)), _) => {
                bail!("{origin}: `{path}` is a section, not a value")
            }
            (Some(slot @ toml::Value::Float(_)), toml::Value::Integer(i)) => {
                *slot = toml::Value::Float(*i as f64)
            }
            (Some(slot), v) => *slot = v.clone(),
        }
    }
    Ok(())
}

/// Every dotted key (leaves, not sections) of `t`, in the table's order.
fn leaf_keys(t: &toml::Table, prefix: &str, out: &mut Vec<String>) {
    for (k, v) in t {
        let path = if prefix.is_empty() {
            k.clone()
        } else {
            format!("{prefix}.{k}")
        };
        match v {
            toml::Value::Table(inner) => leaf_keys(inner, &path, out),
            _ => out.push(path),
        }
    }
}

/// Edit distance (insertions, deletions, substitutions) between `a` and `b`.
fn levenshtein(a: &str, b: &str) -> usize {
    let b: Vec<char> = b.chars().collect();
    let mut row: Vec<usize> = (0..=b.len()).collect();
    for (i, ca) in a.chars().enumerate() {
        let mut diag = row[0];
        row[0] = i + 1;
        for (j, cb) in b.iter().enumerate() {
            let up = row[j + 1];
            row[j + 1] = (diag + usize::from(ca != *cb)).min(up + 1).min(row[j] + 1);
            diag = up;
        }
    }
    row[b.len()]
}

/// `; did you mean `x`?` for the keys of `known` nearest to `key` (by the
/// whole dotted path, or by the last part alone, which finds a key given
/// without or under the wrong section), or nothing if none is close.
fn suggestion(key: &str, known: &[String]) -> String {
    let leaf = |k: &str| k.rsplit('.').next().unwrap_or(k).to_string();
    let score = |c: &str| {
        let (lk, lc) = (leaf(key), leaf(c));
        // a key cut short (`budget` for `budget_obs`) is as near as a typo
        let prefix = lk.len() >= 4 && lc.starts_with(&lk);
        let d = levenshtein(key, c).min(levenshtein(&lk, &lc) + 1);
        if prefix {
            d.min(2)
        } else {
            d
        }
    };
    let Some(best) = known.iter().map(|c| score(c)).min() else {
        return String::new();
    };
    if best > (leaf(key).chars().count() / 3).max(2) {
        return String::new();
    }
    let near: Vec<String> = known
        .iter()
        .filter(|c| score(c) == best)
        .take(3)
        .map(|c| format!("`{c}`"))
        .collect();
    format!("; did you mean {}?", near.join(" or "))
}

/// Merge one `key=value` (dotted key) into `tree`; `origin` names it in errors.
fn apply_set(tree: &mut toml::Table, s: &str, origin: &str, known: &[String]) -> Result<()> {
    let (key, raw) = s
        .split_once('=')
        .ok_or_else(|| anyhow!("--set `{s}`: expected key=value"))?;
    // Build the nested table {a: {b: value}} for key a.b.
    let parts: Vec<&str> = key.trim().split('.').collect();
    let mut v = parse_value(raw.trim());
    for p in parts[1..].iter().rev() {
        let mut inner = toml::Table::new();
        inner.insert(p.to_string(), v);
        v = toml::Value::Table(inner);
    }
    let mut t = toml::Table::new();
    t.insert(parts[0].to_string(), v);
    merge(tree, &t, "", origin, known)
}

impl Config {
    /// Defaults, then the file (if any), then each `key=value` override; then
    /// [`Config::validate`].
    ///
    /// # Errors
    /// A missing or malformed file, an unknown key, a value of the wrong type
    /// or out of range — each message names the file or key.
    pub fn load(file: Option<&Path>, sets: &[String]) -> Result<Self> {
        Self::load_with_preset(&[], file, sets)
    }

    /// [`Config::load`] with `preset` overrides (`key=value`, e.g. from
    /// [`crate::her::preset_sets`]) applied to the defaults before the file.
    ///
    /// # Errors
    /// As [`Config::load`].
    pub fn load_with_preset(
        preset: &[String],
        file: Option<&Path>,
        sets: &[String],
    ) -> Result<Self> {
        let mut tree = toml::Table::try_from(Config::default()).context("serialising defaults")?;
        let mut known = Vec::new();
        leaf_keys(&tree, "", &mut known);
        for s in preset {
            apply_set(&mut tree, s, &format!("preset {s}"), &known)?;
        }
        if let Some(path) = file {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("cannot read config file {}", path.display()))?;
            let t: toml::Table = text
                .parse()
                .with_context(|| format!("config file {} is not valid TOML", path.display()))?;
            merge(&mut tree, &t, "", &path.display().to_string(), &known)?;
        }
        for s in sets {
            apply_set(&mut tree, s, &format!("--set {s}"), &known)?;
        }
        // serde_path_to_error names the key whose value did not fit.
        let cfg: Config = serde_path_to_error::deserialize(toml::Value::Table(tree)).map_err(
            |e: serde_path_to_error::Error<toml::de::Error>| {
                let key = e.path().to_string();
                let origin = sets
                    .iter()
                    .rev()
                    .find(|s| s.split_once('=').is_some_and(|(k, _)| k.trim() == key))
                    .map(|s| format!("--set {s}"))
                    .or_else(|| file.map(|f| format!("{} or the preset", f.display())))
                    .unwrap_or_else(|| "the preset".into());
                anyhow!(
                    "invalid config: key `{key}` ({origin}): {}",
                    e.inner().message()
                )
            },
        )?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Check ranges and relations between fields.
    ///
    /// # Errors
    /// The first violated rule, naming the key(s).
    pub fn validate(&self) -> Result<()> {
        let r = &self.r2d2;
        let checks: Vec<(bool, String)> = vec![
            (self.budget_obs > 0, "budget_obs must be > 0".into()),
            (self.env.num_actors > 0, "env.num_actors must be > 0".into()),
            (self.env.max_steps > 0, "env.max_steps must be > 0".into()),
            (
                self.env.obs_size == 56 || self.env.obs_size == 64,
                format!("env.obs_size must be 56 or 64, got {}", self.env.obs_size),
            ),
            (r.batch_size > 0, "r2d2.batch_size must be > 0".into()),
            (r.unroll > 0, "r2d2.unroll must be > 0".into()),
            (
                r.overlap < r.unroll,
                format!(
                    "r2d2.overlap ({}) must be < r2d2.unroll ({})",
                    r.overlap, r.unroll
                ),
            ),
            (
                r.burn_in < r.unroll,
                format!(
                    "r2d2.burn_in ({}) must be < r2d2.unroll ({})",
                    r.burn_in, r.unroll
                ),
            ),
            (
                r.n_step >= 1 && r.n_step < r.unroll - r.burn_in.min(r.unroll),
                format!(
                    "r2d2.n_step ({}) must be >= 1 and < the training window unroll - burn_in ({})",
                    r.n_step,
                    r.unroll.saturating_sub(r.burn_in)
                ),
            ),
            (
                (0.0..=1.0).contains(&r.discount),
                format!("r2d2.discount must be in [0, 1], got {}", r.discount),
            ),
            (
                r.replay_capacity_obs >= r.unroll - r.overlap,
                "r2d2.replay_capacity_obs must hold at least one sequence".into(),
            ),
            (
                r.episodes_per_cycle > 0,
                "r2d2.episodes_per_cycle must be > 0".into(),
            ),
            (
                r.learning_rate > 0.0 && r.learning_rate.is_finite(),
                format!("r2d2.learning_rate must be > 0, got {}", r.learning_rate),
            ),
            (r.adam_eps > 0.0, "r2d2.adam_eps must be > 0".into()),
            (
                (0.0..1.0).contains(&r.adam_beta1) && (0.0..1.0).contains(&r.adam_beta2),
                "r2d2.adam_beta1 and adam_beta2 must be in [0, 1)".into(),
            ),
            (
                r.grad_clip_norm > 0.0,
                "r2d2.grad_clip_norm must be > 0".into(),
            ),
            (
                r.polyak_tau > 0.0 && r.polyak_tau <= 1.0,
                format!("r2d2.polyak_tau must be in (0, 1], got {}", r.polyak_tau),
            ),
            (
                r.hard_update_interval > 0,
                "r2d2.hard_update_interval must be > 0".into(),
            ),
            (
                (0.0..=1.0).contains(&r.priority_eta),
                "r2d2.priority_eta must be in [0, 1]".into(),
            ),
            (
                r.priority_exponent >= 0.0,
                "r2d2.priority_exponent must be >= 0".into(),
            ),
            (r.is_exponent >= 0.0, "r2d2.is_exponent must be >= 0".into()),
            (
                r.epsilon_decay_steps > 0.0,
                "r2d2.epsilon_decay_steps must be > 0".into(),
            ),
            (
                self.net.mlp.iter().all(|&w| w > 0) && !self.net.mlp.is_empty(),
                "net.mlp widths must be > 0".into(),
            ),
            (
                self.log.block_episodes > 0,
                "log.block_episodes must be > 0".into(),
            ),
            (
                self.log.eval_episodes > 0,
                "log.eval_episodes must be > 0".into(),
            ),
            (
                self.log.checkpoint_every_min.is_finite() && self.log.checkpoint_every_min >= 0.0,
                "log.checkpoint_every_min must be a number of minutes >= 0 (0 = off)".into(),
            ),
        ];
        for (ok, msg) in checks {
            if !ok {
                bail!("invalid config: {msg}");
            }
        }
        self.rg.validate()?;
        self.her.validate()?;
        if self.her.rg_capacity > 0 && self.her.rg_capacity <= self.rg.k_train + 1 {
            bail!(
                "invalid config: her.rg_capacity ({}) must exceed rg.k_train + 1 = {} (or be 0 for rg.capacity)",
                self.her.rg_capacity,
                self.rg.k_train + 1
            );
        }
        Ok(())
    }

    /// The config as TOML text (written into the run folder).
    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("a Config always serialises")
    }
}

/// `ether config` arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct ConfigArgs {
    /// List every key with its value and meaning (else print the config as TOML).
    #[arg(long)]
    pub list: bool,
    /// Show the values of this agent's preset [default: r2d2].
    #[arg(long, value_enum)]
    pub agent: Option<crate::her::AgentKind>,
    /// Agent preset.
    #[arg(long, value_enum, default_value_t = crate::her::Preset::Paper)]
    pub preset: crate::her::Preset,
    /// HIGhER++'s number of contrastive negatives n.
    #[arg(long = "n-neg")]
    pub n_neg: Option<usize>,
    /// TOML file merged into the defaults.
    #[arg(long)]
    pub config: Option<std::path::PathBuf>,
    /// Override a key, `--set r2d2.batch_size=32` (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub sets: Vec<String>,
}

/// `ether config [--list]`: the config `ether train` would run with these
/// arguments, as TOML or as the key list of [`key_list`].
///
/// # Errors
/// A bad file, key or value (named).
pub fn run_config_cmd(args: &ConfigArgs) -> Result<()> {
    let agent = args.agent.unwrap_or(crate::her::AgentKind::R2d2);
    let pre = crate::her::preset_sets(agent, args.preset, args.n_neg)?;
    let cfg = Config::load_with_preset(&pre, args.config.as_deref(), &args.sets)?;
    if args.list {
        print!("{}", key_list(&cfg));
    } else {
        print!("{}", cfg.to_toml());
    }
    Ok(())
}

/// The doc comments of the config structs' fields, read from this crate's
/// source at compile time: (struct name, field, doc, type) in source order,
/// and (struct name, doc) of each struct.
struct SourceDocs {
    fields: Vec<(String, String, String, String)>,
    structs: Vec<(String, String)>,
}

impl SourceDocs {
    fn read() -> Self {
        let sources = [
            include_str!("config.rs"),
            include_str!("her/config.rs"),
            include_str!("rg/config.rs"),
        ];
        let (mut fields, mut structs) = (Vec::new(), Vec::new());
        for src in sources {
            let (mut doc, mut current): (Vec<&str>, Option<String>) = (Vec::new(), None);
            for line in src.lines() {
                let t = line.trim();
                if let Some(d) = t.strip_prefix("///") {
                    doc.push(d.trim());
                    continue;
                }
                if t.starts_with("#[") {
                    continue;
                }
                if let Some(rest) = t.strip_prefix("pub struct ") {
                    let name: String = rest
                        .chars()
                        .take_while(|c| c.is_alphanumeric() || *c == '_')
                        .collect();
                    structs.push((name.clone(), doc.join(" ")));
                    current = rest.trim_end().ends_with('{').then_some(name);
                } else if line.starts_with('}') {
                    current = None;
                } else if let (Some(st), Some(rest)) = (&current, t.strip_prefix("pub ")) {
                    if let Some((field, ty)) = rest.split_once(':') {
                        let ty = ty.trim().trim_end_matches(',').to_string();
                        fields.push((st.clone(), field.trim().into(), doc.join(" "), ty));
                    }
                }
                doc.clear();
            }
        }
        Self { fields, structs }
    }

    /// The struct a field of type `ty` holds (`crate::rg::RgConfig` → `RgConfig`).
    fn struct_of(ty: &str) -> &str {
        ty.rsplit("::").next().unwrap_or(ty)
    }
}

/// `ether config --list`: every key of `cfg` with its value (the default
/// for [`Config::default`]) and its doc comment, section by section in the
/// structs' field order.
pub fn key_list(cfg: &Config) -> String {
    let tree = toml::Table::try_from(cfg).expect("a Config always serialises");
    let docs = SourceDocs::read();
    let mut out = String::from(
        "# Every config key with its value and meaning: set one with \
         `--set KEY=VALUE` or in a TOML file (`[section]` then `key = value`).\n",
    );
    list_table(&docs, "Config", &tree, "", &mut out);
    out
}

fn list_table(docs: &SourceDocs, st: &str, t: &toml::Table, prefix: &str, out: &mut String) {
    let mut order: Vec<(&str, &str, &str)> = docs
        .fields
        .iter()
        .filter(|f| f.0 == st)
        .map(|f| (f.1.as_str(), f.2.as_str(), f.3.as_str()))
        .collect();
    // keys the source scan missed still get listed, without a doc
    for k in t.keys() {
        if !order.iter().any(|o| o.0 == k) {
            order.push((k.as_str(), "", ""));
        }
    }
    let path = |k: &str| {
        if prefix.is_empty() {
            k.to_string()
        } else {
            format!("{prefix}.{k}")
        }
    };
    // values first, then the sections
    for (k, doc, _) in &order {
        match t.get(*k) {
            Some(toml::Value::Table(_)) => {}
            Some(v) => {
                let line = format!("{} = {v}", path(k));
                let _ = writeln!(out, "{}", format!("{line:<44} {doc}").trim_end());
            }
            None => {
                let _ = writeln!(
                    out,
                    "{}",
                    format!("{:<44} (unset) {doc}", path(k)).trim_end()
                );
            }
        }
    }
    for (k, doc, ty) in &order {
        if let Some(toml::Value::Table(inner)) = t.get(*k) {
            let inner_st = SourceDocs::struct_of(ty);
            let doc = if doc.is_empty() {
                docs.structs
                    .iter()
                    .find(|s| s.0 == inner_st)
                    .map_or("", |s| s.1.as_str())
            } else {
                doc
            };
            let _ = writeln!(out, "\n{}", format!("[{}] {doc}", path(k)).trim_end());
            list_table(docs, inner_st, inner, &path(k), out);
        }
    }
}

/// The paper's wrappers (§2 of the env spec) as a run config sets them: the
/// step limit, the observation size and the original runs' goal bug. One
/// definition for training, evaluation and the referential game's stimuli.
pub fn paper_config(cfg: &Config) -> crate::env::wrappers::PaperConfig {
    crate::env::wrappers::PaperConfig {
        time_limit: Some(cfg.env.max_steps),
        obs_size: cfg.env.obs_size,
        truncate_last_goal_word: cfg.env.truncate_last_goal_word,
        ..crate::env::wrappers::PaperConfig::default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sets(v: &[&str]) -> Vec<String> {
        v.iter().map(|s| s.to_string()).collect()
    }

    #[test]
    fn defaults_are_the_paper_values_and_valid() {
        let c = Config::load(None, &[]).unwrap();
        assert_eq!(c, Config::default());
        assert_eq!(c.r2d2.batch_size, 64);
        assert_eq!(c.r2d2.learning_rate, 6.25e-5);
        assert_eq!(c.budget_obs, 200_000);
    }

    #[test]
    fn overrides_apply_and_round_trip() {
        let c = Config::load(
            None,
            &sets(&["r2d2.batch_size=8", "seed=3", "r2d2.target_update=hard"]),
        )
        .unwrap();
        assert_eq!(c.r2d2.batch_size, 8);
        assert_eq!(c.seed, 3);
        assert_eq!(c.r2d2.target_update, TargetUpdate::Hard);
        let back: Config = toml::from_str(&c.to_toml()).unwrap();
        assert_eq!(back, c);
    }

    #[test]
    fn bad_input_names_the_problem() {
        let err = |s: &[&str]| Config::load(None, &sets(s)).unwrap_err().to_string();
        assert!(err(&["r2d2.batchsize=8"]).contains("unknown config key `r2d2.batchsize`"));
        assert!(err(&["r2d2.batch_size=0"]).contains("r2d2.batch_size must be > 0"));
        assert!(err(&["budget_obs=0"]).contains("budget_obs"));
        assert!(err(&["r2d2.burn_in=20"]).contains("burn_in"));
        assert!(err(&["r2d2.n_step=10"]).contains("n_step"));
        assert!(err(&["r2d2.batch_size=x"]).contains("invalid config"));
        assert!(err(&["r2d2=3"]).contains("is a section"));
        assert!(err(&["seed"]).contains("expected key=value"));
        assert!(err(&["rg.blur_kernel=4"]).contains("rg.blur_kernel"));
        // a value of the wrong type names the key, the --set and the type expected
        let e = err(&["r2d2.batch_size=abc"]);
        assert!(
            e.contains("key `r2d2.batch_size` (--set r2d2.batch_size=abc)"),
            "{e}"
        );
        assert!(e.contains("expected usize"), "{e}");
        let e = err(&["r2d2.target_update=soft"]);
        assert!(
            e.contains("`r2d2.target_update`") && e.contains("`polyak` or `hard`"),
            "{e}"
        );
        // an integer for a float key is taken as the float
        let c = Config::load(None, &sets(&["r2d2.learning_rate=1"])).unwrap();
        assert_eq!(c.r2d2.learning_rate, 1.0);
        let missing = Config::load(Some(Path::new("/nonexistent/x.toml")), &[]).unwrap_err();
        assert!(format!("{missing:#}").contains("/nonexistent/x.toml"));
    }

    #[test]
    fn unknown_keys_suggest_the_nearest() {
        let err = |s: &str| Config::load(None, &sets(&[s])).unwrap_err().to_string();
        assert!(err("r2d2.batchsize=8").ends_with("did you mean `r2d2.batch_size`?"));
        // a key without its section finds the sections that have it
        let e = err("batch_size=8");
        assert!(
            e.ends_with("did you mean `r2d2.batch_size` or `rg.batch_size`?"),
            "{e}"
        );
        assert!(err("budget=8").ends_with("did you mean `budget_obs`?"));
        assert!(err("rg.lerning_rate=1").ends_with("did you mean `rg.learning_rate`?"));
        // nothing near: no suggestion
        assert!(err("zzzzzzzz=1").ends_with("unknown config key `zzzzzzzz`"));
        assert_eq!(levenshtein("kitten", "sitting"), 3);
        assert_eq!(levenshtein("", "abc"), 3);
    }

    #[test]
    fn key_list_has_every_key_with_its_default_and_doc() {
        let text = key_list(&Config::default());
        let tree = toml::Table::try_from(Config::default()).unwrap();
        let mut keys = Vec::new();
        leaf_keys(&tree, "", &mut keys);
        assert!(keys.len() > 100, "{}", keys.len());
        for k in &keys {
            assert!(
                text.lines().any(|l| l.starts_with(&format!("{k} = "))),
                "{k} missing"
            );
        }
        let line = |k: &str| {
            text.lines()
                .find(|l| l.starts_with(&format!("{k} = ")))
                .unwrap()
                .to_string()
        };
        assert!(
            line("r2d2.batch_size").contains("= 64 ")
                && line("r2d2.batch_size").contains("Sequences per learner update")
        );
        assert!(line("seed").contains("Master seed"));
        // docs of the her and rg structs are found too
        let docs = SourceDocs::read();
        for st in ["HerConfig", "RgConfig", "R2d2Config"] {
            assert!(
                docs.fields
                    .iter()
                    .filter(|f| f.0 == st && !f.2.is_empty())
                    .count()
                    > 3,
                "{st}"
            );
        }
        assert!(text.contains("\n[her] "), "sections carry their doc");
        assert!(!text.lines().any(|l| l.ends_with(' ')));
    }
}
