//! `summary.json`: one file per run folder that says what the run is and
//! where it stands, for `ether report`, `ether sweep` and a person.
//!
//! [`write`] is called by the training loop after every checkpoint and at the
//! end (`"finished": true` once the budget is reached). What the loop knows
//! (identity, counters, wall time by phase) comes in [`RunFacts`]; the
//! learning figures are read back from the folder's `metrics.jsonl`, so the
//! summary never disagrees with the curve: the last complete training block,
//! the last greedy evaluation, and for the hindsight agents the relabelling
//! figures over all blocks and the last RG validation pass.

use crate::run_summary::{BlockSummary, EvalSummary, HindsightSummary, RunSummary, WallSeconds};
use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};
use serde_json::Value;
use std::path::Path;

/// Wall-clock seconds by phase, summed over every process of the run
/// (resumes included). `acting` is everything that is not one of the three
/// training phases: acting, env steps, greedy evaluations, logging and
/// checkpoints.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
#[serde(default)]
pub struct WallTimes {
    pub total: f64,
    pub learner: f64,
    pub supervised: f64,
    pub rg: f64,
    /// Observations at which the clock began: 0, or where a run from a
    /// binary that kept no wall times was resumed (per-1 000 figures divide
    /// by the observations since).
    pub from_obs: u64,
}

impl WallTimes {
    /// Everything outside the learner, supervised and RG phases.
    pub fn acting(&self) -> f64 {
        (self.total - self.learner - self.supervised - self.rg).max(0.0)
    }
}

/// What the training loop knows about a run when it writes the summary.
pub struct RunFacts<'a> {
    pub agent: &'a str,
    pub preset: &'a str,
    /// HIGhER++'s n (None for the other agents).
    pub n_neg: Option<usize>,
    pub seed: u64,
    /// `--config F` (as `config=F`) and the `--set` pairs, as given.
    pub overrides: &'a [String],
    pub commit: &'a str,
    pub kernels: String,
    pub budget_obs: u64,
    pub observations: u64,
    pub updates: u64,
    pub episodes: u64,
    pub block_episodes: usize,
    pub eval_episodes: usize,
    pub wall: &'a WallTimes,
}

/// Figures read from `metrics.jsonl`.
#[derive(Default)]
struct Read {
    last_block: Option<BlockSummary>,
    last_eval: Option<EvalSummary>,
    relabelled: Mean,
    eligible: Mean,
    gate_open: Mean,
    correct: Mean,
    rg_val: Option<(f64, Option<f64>, Option<f64>)>,
    language: Option<crate::run_summary::LanguageSummary>,
    her_rows: usize,
}

#[derive(Default)]
struct Mean {
    sum: f64,
    n: usize,
}

impl Mean {
    fn add(&mut self, v: Option<f64>) {
        if let Some(v) = v.filter(|v| v.is_finite()) {
            self.sum += v;
            self.n += 1;
        }
    }
    fn get(&self) -> Option<f64> {
        (self.n > 0).then(|| self.sum / self.n as f64)
    }
}

fn read_metrics(path: &Path, f: &RunFacts) -> Result<Read> {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => String::new(),
        Err(e) => return Err(e).with_context(|| format!("cannot read {}", path.display())),
    };
    let mut r = Read::default();
    for (i, line) in text.lines().enumerate() {
        let v: Value = serde_json::from_str(line)
            .with_context(|| format!("{} line {}: not JSON", path.display(), i + 1))?;
        let num = |k: &str| v.get(k).and_then(Value::as_f64);
        let step = num("step").unwrap_or(0.0);
        // A block's or an evaluation's outcome ratios: (success, wrong
        // pickup, timeout), present when the success ratio is.
        let ratios = |part: &str| {
            let or_nan = |k: &str| num(&format!("{part}/{k}_ratio")).unwrap_or(f64::NAN);
            num(&format!("{part}/success_ratio"))
                .map(|s| (s, or_nan("wrong_pickup"), or_nan("timeout")))
        };
        if let Some((success, wrong_pickup, timeout)) = ratios("train") {
            let episodes = f.block_episodes as u64;
            r.last_block = Some(BlockSummary {
                observations: step as u64,
                episodes,
                success,
                wrong_pickup,
                timeout,
            });
            if num("her/relabelled_frac").is_some() {
                r.her_rows += 1;
                r.relabelled.add(num("her/relabelled_frac"));
                r.eligible.add(num("her/eligible_frac"));
                r.gate_open.add(num("her/gate_open"));
                r.correct.add(num("her/relabel_correct"));
            }
        }
        if let Some((success, wrong_pickup, timeout)) = ratios("eval") {
            r.last_eval = Some(EvalSummary {
                observations: step as u64,
                episodes: f.eval_episodes as u64,
                success,
                wrong_pickup,
                timeout,
                mean_length: num("eval/episode_length").unwrap_or(f64::NAN),
            });
        }
        if let Some(a) = num("rg_val/accuracy") {
            r.rg_val = Some((a, num("rg_val/any_colour"), num("rg_val/any_shape")));
        }
        if let Some(l) = crate::run_summary::LanguageSummary::from_row(&v) {
            r.language = Some(l);
        }
    }
    Ok(r)
}

/// The summary (the `ether::run_summary` schema; see the module doc), from
/// the facts and the folder's `metrics.jsonl`.
///
/// # Errors
/// If `metrics.jsonl` exists but cannot be read or holds a line that is not
/// JSON (named with its line number).
pub fn build(dir: &Path, f: &RunFacts) -> Result<RunSummary> {
    let r = read_metrics(&dir.join("metrics.jsonl"), f)?;
    let hindsight = (f.agent != "r2d2").then(|| HindsightSummary {
        blocks: r.her_rows as u64,
        relabelled_frac: r.relabelled.get(),
        eligible_frac: r.eligible.get(),
        relabelled_of_eligible: match (r.relabelled.get(), r.eligible.get()) {
            (Some(a), Some(b)) if b > 0.0 => Some(a / b),
            _ => None,
        },
        gate_open_frac: r.gate_open.get(),
        relabel_correct: r.correct.get(),
        rg_val_acc: r.rg_val.map(|v| v.0),
        any_colour: r.rg_val.and_then(|v| v.1),
        any_shape: r.rg_val.and_then(|v| v.2),
        language: r.language,
    });
    let name = dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    Ok(RunSummary {
        schema: 1,
        name,
        agent: f.agent.into(),
        preset: f.preset.into(),
        n_neg: f.n_neg,
        seed: f.seed,
        overrides: f.overrides.to_vec(),
        commit: f.commit.into(),
        cpu: tensor::KernelPolicy::current().cpu.model.clone(),
        kernels: f.kernels.clone(),
        threads: rayon::current_num_threads(),
        finished: f.observations >= f.budget_obs,
        budget_obs: f.budget_obs,
        observations: f.observations,
        updates: f.updates,
        episodes: f.episodes,
        wall_seconds: WallSeconds {
            total: f.wall.total,
            learner: f.wall.learner,
            acting: f.wall.acting(),
            supervised: f.wall.supervised,
            rg: f.wall.rg,
            from_obs: f.wall.from_obs,
        },
        last_block: r.last_block,
        final_eval: r.last_eval,
        hindsight,
    })
}

/// Write `summary.json` into `dir` (atomically: a reader never sees half).
///
/// # Errors
/// As [`build`], or if the file cannot be written.
pub fn write(dir: &Path, f: &RunFacts) -> Result<()> {
    build(dir, f)?.write(dir)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn facts<'a>(agent: &'a str, wall: &'a WallTimes, obs: u64) -> RunFacts<'a> {
        RunFacts {
            agent,
            preset: "paper",
            n_neg: None,
            seed: 3,
            overrides: &[],
            commit: "abc",
            kernels: "k".into(),
            budget_obs: 100,
            observations: obs,
            updates: 7,
            episodes: 9,
            block_episodes: 8,
            eval_episodes: 4,
            wall,
        }
    }

    #[test]
    fn reads_the_last_block_eval_and_relabelling_means() {
        let dir = std::env::temp_dir().join(format!("ether-r2d2-summary-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let rows = [
            r#"{"step":10,"train/success_ratio":0.25,"train/wrong_pickup_ratio":0.5,"train/timeout_ratio":0.25,"her/relabelled_frac":0.2,"her/eligible_frac":0.4,"her/gate_open":0.0}"#,
            r#"{"step":15,"rg_val/accuracy":0.5,"rg_val/any_colour":12.5,"rg_val/any_shape":0.0,"rg_lang/sample":8,"rg_lang/posdis":0.25,"rg_lang/msg_entropy":1.5}"#,
            r#"{"step":20,"train/success_ratio":0.5,"train/wrong_pickup_ratio":0.25,"train/timeout_ratio":0.25,"her/relabelled_frac":0.4,"her/eligible_frac":0.4,"her/gate_open":1.0,"her/relabel_correct":0.75}"#,
            r#"{"step":20,"eval/success_ratio":0.75,"eval/wrong_pickup_ratio":0.0,"eval/timeout_ratio":0.25,"eval/episode_length":12.0}"#,
        ];
        std::fs::write(dir.join("metrics.jsonl"), rows.join("\n") + "\n").unwrap();
        let wall = WallTimes {
            total: 10.0,
            learner: 4.0,
            supervised: 1.0,
            rg: 2.0,
            from_obs: 40,
        };
        let v = serde_json::to_value(build(&dir, &facts("ether+", &wall, 100)).unwrap()).unwrap();
        // What `ether report` and `ether sweep` read.
        let typed: crate::run_summary::RunSummary =
            serde_json::from_value(v.clone()).expect("the report's schema");
        assert!(typed.finished && typed.hindsight.is_some());
        assert_eq!(v["finished"], true);
        assert_eq!(v["last_block"]["observations"], 20);
        assert_eq!(v["last_block"]["success"], 0.5);
        assert_eq!(v["final_eval"]["success"], 0.75);
        assert_eq!(v["final_eval"]["mean_length"], 12.0);
        assert_eq!(v["wall_seconds"]["acting"], 3.0);
        assert_eq!(typed.wall_seconds.from_obs, 40);
        let h = &v["hindsight"];
        assert!((h["relabelled_frac"].as_f64().unwrap() - 0.3).abs() < 1e-12);
        assert!((h["relabelled_of_eligible"].as_f64().unwrap() - 0.75).abs() < 1e-12);
        assert_eq!(h["gate_open_frac"], 0.5);
        assert_eq!(h["relabel_correct"], 0.75);
        assert_eq!(h["rg_val_acc"], 0.5);
        assert_eq!(h["any_colour"], 12.5);
        assert_eq!(h["blocks"], 2);
        // the last RG round's language (metrics it did not measure are null)
        assert_eq!(h["language"]["step"], 15);
        assert_eq!(h["language"]["posdis"], 0.25);
        assert_eq!(h["language"]["msg_entropy"], 1.5);
        assert!(h["language"]["topsim_cells"].is_null());
        let r = serde_json::to_value(build(&dir, &facts("r2d2", &wall, 99)).unwrap()).unwrap();
        assert_eq!(r["finished"], false);
        assert!(r["hindsight"].is_null());
        std::fs::write(dir.join("metrics.jsonl"), "{\"step\":1}\nnot json\n").unwrap();
        let e = build(&dir, &facts("r2d2", &wall, 1)).unwrap_err();
        assert!(format!("{e:#}").contains("line 2"), "{e:#}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
