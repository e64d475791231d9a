//! The `[her]` section of the run config (spec §3.3, §3.6, §7.3–7.9) and the
//! per-agent presets.
//!
//! Field defaults are the ETHER `paper` values; [`preset_sets`] lists, per
//! agent and preset, the `key=value` overrides applied between the defaults
//! and the user's `--config` file, so every difference between agents and
//! between `paper` and `repro` is a named config key that ends up in the
//! run folder's `config.toml`. To add a knob: a documented field and default
//! here, its range in [`HerConfig::validate`], and (if an agent or preset
//! changes it) a line in [`preset_sets`].

use anyhow::{bail, Result};
use serde::{Deserialize, Serialize};

/// Which agent `ether train` runs (`--agent`: a clap `ValueEnum`, so
/// `--help` lists the values with these doc lines).
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq, Eq, clap::ValueEnum)]
pub enum AgentKind {
    /// The R2D2 baseline, no relabelling (§7.2).
    #[serde(rename = "r2d2")]
    #[value(name = "r2d2")]
    R2d2,
    /// Instruction generator trained on successes, oracle predicate (§7.3).
    #[serde(rename = "higher")]
    #[value(name = "higher")]
    Higher,
    /// HIGhER with the derived predicate (§7.4).
    #[serde(rename = "higher+")]
    #[value(name = "higher+")]
    HigherPlus,
    /// HIGhER+ with n contrastive all-EoS negatives (§7.5).
    #[serde(rename = "higher++")]
    #[value(name = "higher++")]
    HigherPlusPlus,
    /// Referential-game speaker as instruction generator, listener predicate (§7.6).
    #[serde(rename = "ether")]
    #[value(name = "ether")]
    Ether,
    /// ETHER with the semantic co-occurrence loss (§7.7).
    #[serde(rename = "ether+")]
    #[value(name = "ether+")]
    EtherPlus,
}

impl AgentKind {
    /// Every agent, in the order of the paper's Table 1.
    pub const ALL: [AgentKind; 6] = [
        AgentKind::R2d2,
        AgentKind::Higher,
        AgentKind::HigherPlus,
        AgentKind::HigherPlusPlus,
        AgentKind::Ether,
        AgentKind::EtherPlus,
    ];

    /// The `--agent` spelling.
    pub fn name(self) -> &'static str {
        match self {
            AgentKind::R2d2 => "r2d2",
            AgentKind::Higher => "higher",
            AgentKind::HigherPlus => "higher+",
            AgentKind::HigherPlusPlus => "higher++",
            AgentKind::Ether => "ether",
            AgentKind::EtherPlus => "ether+",
        }
    }

    /// Parse an `--agent` value.
    ///
    /// # Errors
    /// An unknown name, listing the valid ones.
    pub fn parse(s: &str) -> Result<Self> {
        match AgentKind::ALL.iter().find(|a| a.name() == s) {
            Some(a) => Ok(*a),
            None => bail!(
                "--agent {s}: unknown agent; expected one of {}",
                AgentKind::ALL.map(|a| a.name()).join(", ")
            ),
        }
    }

    /// Relabels failed episodes (everything but R2D2).
    pub fn hindsight(self) -> bool {
        self != AgentKind::R2d2
    }

    /// Trains a referential game (ETHER family).
    pub fn ether_family(self) -> bool {
        matches!(self, AgentKind::Ether | AgentKind::EtherPlus)
    }
}

/// `paper`: the algorithm as the paper describes it; `repro`: what the
/// original code ran (spec §3.6).
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq, Eq, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Preset {
    /// The algorithm as the paper's text describes it (goal bug fixed; [O] where silent).
    Paper,
    /// What the original code ran, its bugs included.
    Repro,
}

impl Preset {
    /// The `--preset` value naming this preset.
    pub fn name(self) -> &'static str {
        match self {
            Preset::Paper => "paper",
            Preset::Repro => "repro",
        }
    }

    /// Parse a `--preset` value.
    ///
    /// # Errors
    /// Anything but `paper` or `repro`.
    pub fn parse(s: &str) -> Result<Self> {
        match s {
            "paper" => Ok(Preset::Paper),
            "repro" => Ok(Preset::Repro),
            _ => bail!("--preset {s}: expected `paper` or `repro`"),
        }
    }
}

/// Relabelling strategy (spec §7.9).
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum Strategy {
    /// One copy, goal from the last successor observation, whole episode.
    Final,
    /// Up to `future_k` distinct cut points, the first the last step.
    Future,
}

/// How the rewards of a relabelled copy are decided (spec §3.6).
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum Predicate {
    /// Success on the copy's last step only (what the original runs did).
    FinalOnly,
    /// The env's ground truth: the object picked at t fits the relabelled goal.
    Oracle,
    /// HIGhER+: greedy_decode(s_{t+1}) equals the relabelled goal token for token.
    Derived,
    /// ETHER: the listener's score of s_{t+1} under the goal exceeds the
    /// last step's score minus `listener_margin`.
    Listener,
}

/// When failed episodes may be relabelled.
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum Gate {
    Always,
    /// Instruction generator's validation accuracy ≥ `gate_threshold`.
    SupValAcc,
    /// Referential game's validation accuracy ≥ `gate_threshold`.
    RgValAcc,
}

/// Hindsight relabelling, D_sup, the instruction-generator schedule and the
/// RG schedule.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct HerConfig {
    /// `final` or `future` (spec §7.9).
    pub strategy: Strategy,
    /// Cut points per episode with `strategy = "future"`.
    pub future_k: usize,
    /// Also relabel timed-out episodes (the original relabels wrong pickups only).
    pub relabel_timeouts: bool,
    /// Reward predicate of relabelled copies.
    pub predicate: Predicate,
    /// Listener predicate: success iff score_t > score_last − margin.
    pub listener_margin: f64,
    /// future-k: mark the cut step terminal in the copy [O] (the post-paper
    /// code kept the original flag, which bootstraps into unrelated data).
    pub terminal_at_cut: bool,
    /// Relabel gate.
    pub gate: Gate,
    /// Accuracy the gate needs.
    pub gate_threshold: f64,
    /// HIGhER++: contrastive (s_{T−i}, all-EoS) pairs per success, i = 1..n.
    pub n_neg: usize,
    /// HIGhER++: average the positive and the negative (all-EoS) CE terms
    /// of a batch separately and sum them, instead of one mean.
    pub rectify_contrastive: bool,
    /// The instruction generator reads observations through the RL agent's
    /// encoder (ETHER) instead of its own (HIGhER).
    pub share_encoder: bool,
    /// D_sup training-split capacity (FIFO).
    pub sup_train_capacity: usize,
    /// D_sup validation-split capacity.
    pub sup_val_capacity: usize,
    /// Every n-th positive pair goes to validation.
    pub sup_val_every: usize,
    /// The validation split stops changing once full (ETHER); else FIFO (HIGhER).
    pub sup_val_frozen: bool,
    /// Supervised training starts once D_sup holds this many pairs (both splits).
    pub sup_min_pairs: usize,
    /// Env transitions between supervised training calls (0 = never).
    pub sup_period: u64,
    /// Updates per training call (stops early at `sup_stop_acc`).
    pub sup_max_updates: usize,
    /// Samples per gradient pass.
    pub sup_batch: usize,
    /// Gradient passes accumulated into one optimiser step.
    pub sup_accum: usize,
    /// Stop a training call once validation accuracy reaches this.
    pub sup_stop_acc: f64,
    pub sup_learning_rate: f64,
    pub sup_adam_eps: f64,
    /// Global gradient-norm clip of the supervised step.
    pub sup_grad_clip: f64,
    /// Validation accuracy counts only when the split holds more than this many pairs (else 0).
    pub sup_val_min: usize,
    /// Prioritised sampling exponent α (priority = per-item loss).
    pub sup_priority_exponent: f64,
    /// Importance-sampling exponent β.
    pub sup_is_exponent: f64,
    /// After each update compare with the best snapshot on the validation
    /// split and restore weights and optimiser state if worse.
    pub keep_best: bool,
    /// Env transitions between RG updates once D_RG is full (ETHER family).
    pub rg_period: u64,
    /// Run a supervised training call inside every RG epoch
    /// (ETHER_use_supervised_training, [C]; `paper` ETHER / ETHER+: off, [P]).
    pub rg_supervised_in_epoch: bool,
    /// D_RG capacity for training runs (0 = `rg.capacity`; smoke runs use a
    /// small one without changing `ether rg`'s).
    pub rg_capacity: usize,
    /// Epochs per RG update for training runs (0 = `rg.epochs`).
    pub rg_epochs: usize,
}

impl Default for HerConfig {
    fn default() -> Self {
        Self {
            strategy: Strategy::Final,
            future_k: 4,
            relabel_timeouts: false,
            predicate: Predicate::Listener,
            listener_margin: 1e-4,
            terminal_at_cut: true,
            gate: Gate::RgValAcc,
            // [O]: twice chance at K_val = 7; the paper's game was measured
            // to plateau near 0.61, so 0.75 would keep the gate shut
            gate_threshold: 0.25,
            n_neg: 0,
            rectify_contrastive: false,
            share_encoder: true,
            sup_train_capacity: 100,
            sup_val_capacity: 100,
            sup_val_every: 5,
            sup_val_frozen: true,
            sup_min_pairs: 12,
            sup_period: 1024,
            sup_max_updates: 128,
            sup_batch: 32,
            sup_accum: 1,
            sup_stop_acc: 0.95,
            sup_learning_rate: 3e-4,
            sup_adam_eps: 1e-12,
            sup_grad_clip: 10.0,
            sup_val_min: 4,
            sup_priority_exponent: 0.7,
            sup_is_exponent: 0.4,
            keep_best: true,
            rg_period: 4096,
            rg_supervised_in_epoch: true,
            rg_capacity: 0,
            rg_epochs: 0,
        }
    }
}

impl HerConfig {
    /// Check ranges.
    ///
    /// # Errors
    /// The first violated rule, naming the `her.` key.
    pub fn validate(&self) -> Result<()> {
        let checks: Vec<(bool, String)> = vec![
            (self.future_k > 0, "her.future_k must be > 0".into()),
            (
                self.listener_margin >= 0.0,
                "her.listener_margin must be >= 0".into(),
            ),
            (
                (0.0..=1.0).contains(&self.gate_threshold),
                format!(
                    "her.gate_threshold must be in [0, 1], got {}",
                    self.gate_threshold
                ),
            ),
            (
                self.sup_train_capacity > 0 && self.sup_val_capacity > 0,
                "her.sup_train_capacity and her.sup_val_capacity must be > 0".into(),
            ),
            (
                self.sup_val_every > 0,
                "her.sup_val_every must be > 0".into(),
            ),
            (
                self.sup_batch > 1,
                "her.sup_batch must be > 1 (batch norm)".into(),
            ),
            (self.sup_accum > 0, "her.sup_accum must be > 0".into()),
            (
                self.sup_min_pairs > 0,
                "her.sup_min_pairs must be > 0".into(),
            ),
            (
                (0.0..=1.0).contains(&self.sup_stop_acc),
                "her.sup_stop_acc must be in [0, 1]".into(),
            ),
            (
                self.sup_learning_rate > 0.0 && self.sup_learning_rate.is_finite(),
                "her.sup_learning_rate must be > 0".into(),
            ),
            (
                self.sup_adam_eps > 0.0,
                "her.sup_adam_eps must be > 0".into(),
            ),
            (
                self.sup_grad_clip > 0.0,
                "her.sup_grad_clip must be > 0".into(),
            ),
            (
                self.sup_priority_exponent >= 0.0 && self.sup_is_exponent >= 0.0,
                "her.sup_priority_exponent and her.sup_is_exponent must be >= 0".into(),
            ),
        ];
        for (ok, msg) in checks {
            if !ok {
                bail!("invalid config: {msg}");
            }
        }
        Ok(())
    }
}

/// The `key=value` overrides of `agent` under `preset` (applied after the
/// defaults, before `--config` and `--set`). `n_neg` is HIGhER++'s n
/// (`--n-neg`, default 1); passing it for another agent is an error.
///
/// # Errors
/// `--n-neg` given for an agent other than `higher++`.
pub fn preset_sets(agent: AgentKind, preset: Preset, n_neg: Option<usize>) -> Result<Vec<String>> {
    if n_neg.is_some() && agent != AgentKind::HigherPlusPlus {
        bail!(
            "--n-neg is only for --agent higher++ (got --agent {})",
            agent.name()
        );
    }
    let repro = preset == Preset::Repro;
    let mut s: Vec<String> = vec![
        format!("agent=\"{}\"", agent.name()),
        format!("preset=\"{}\"", if repro { "repro" } else { "paper" }),
    ];
    if repro {
        s.push("env.truncate_last_goal_word=true".into());
    }
    let mut add = |v: &[&str]| s.extend(v.iter().map(|x| x.to_string()));
    match agent {
        AgentKind::R2d2 => {}
        AgentKind::Higher | AgentKind::HigherPlus | AgentKind::HigherPlusPlus => {
            // spec §3.3, HIGhER column
            add(&[
                "rg.semantic_prior=false",
                "her.share_encoder=false",
                "her.sup_train_capacity=1000",
                "her.sup_val_capacity=256",
                "her.sup_val_frozen=false",
                "her.sup_min_pairs=16",
                "her.sup_period=256",
                "her.sup_max_updates=32",
                "her.sup_batch=256",
                "her.sup_accum=8",
                "her.sup_val_min=64",
                "her.gate=\"sup_val_acc\"",
                "her.gate_threshold=0.2",
                "her.rg_period=0",
            ]);
            let pred = match (repro, agent) {
                (true, _) => "final_only",
                (false, AgentKind::Higher) => "oracle",
                _ => "derived",
            };
            add(&[&format!("her.predicate=\"{pred}\"")]);
            if agent == AgentKind::HigherPlusPlus {
                add(&[&format!("her.n_neg={}", n_neg.unwrap_or(1))]);
            }
        }
        AgentKind::Ether | AgentKind::EtherPlus => {
            if repro {
                add(&[
                    "her.predicate=\"final_only\"",
                    "her.gate=\"always\"",
                    "her.gate_threshold=0.0",
                ]);
            } else {
                add(&[
                    // Algorithm 2 relabels every unsuccessful episode [P]
                    "her.relabel_timeouts=true",
                    // the prior is the original code's; the paper's λ_w are
                    // in ETHER+'s co-occurrence loss only [P]
                    "rg.semantic_prior=false",
                    // the batch's other targets as distractors [O]
                    "rg.candidates=\"batch\"",
                    // Algorithm 2: the speaker's supervised updates follow
                    // successful episodes; an RG update plays N_RG epochs of
                    // the game and nothing else [P] (the original code adds a
                    // supervised call to every epoch, ETHER_use_supervised_training)
                    "her.rg_supervised_in_epoch=false",
                    // Algorithm 2 updates the speaker "by sampling
                    // minibatches from D_sup/train", with no guard; the
                    // original code's keep-best guard [C] undoes every
                    // update once an RG round has turned the speaker to its
                    // own code (docs/experiments/campaign-2026-12-24.md) [P]
                    "her.keep_best=false",
                ]);
            }
            if agent == AgentKind::EtherPlus {
                add(&[if repro {
                    "rg.cooccurrence=\"positives_only\""
                } else {
                    "rg.cooccurrence=\"dual\""
                }]);
            }
        }
    }
    Ok(s)
}
