//! `summary.json` of a run folder (issue 28 part 1): what a run is (agent,
//! preset, seed, overrides, commit, machine) and how far it got (counters,
//! wall time by phase, the last 256-episode block, the final greedy
//! evaluation, the hindsight statistics). `ether train` writes it at every
//! checkpoint and at the end; `ether report` reads it.
//!
//! To add a field: add it with `#[serde(default)]` so older files still
//! read, and bump [`SCHEMA`] only for a change that older readers would
//! misread.

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// The schema number this module writes and reads.
pub const SCHEMA: u32 = 1;

/// File name inside a run folder.
pub const FILE: &str = "summary.json";

/// One run's summary (`summary.json`).
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct RunSummary {
    /// [`SCHEMA`].
    pub schema: u32,
    /// The run folder's file name.
    pub name: String,
    pub agent: String,
    pub preset: String,
    /// HIGhER++'s number of negatives (null for the other agents).
    pub n_neg: Option<usize>,
    pub seed: u64,
    /// `--set` values as given, in order, plus `config=<file>` if `--config`.
    pub overrides: Vec<String>,
    pub commit: String,
    pub cpu: String,
    /// One-line description of the kernels chosen.
    pub kernels: String,
    pub threads: usize,
    /// `observations >= budget_obs`.
    pub finished: bool,
    pub budget_obs: u64,
    pub observations: u64,
    pub updates: u64,
    pub episodes: u64,
    pub wall_seconds: WallSeconds,
    /// The last complete block of training episodes.
    pub last_block: Option<BlockSummary>,
    /// The last greedy evaluation.
    pub final_eval: Option<EvalSummary>,
    /// Hindsight agents only.
    pub hindsight: Option<HindsightSummary>,
}

/// Wall-clock seconds by phase.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct WallSeconds {
    pub total: f64,
    pub learner: f64,
    pub acting: f64,
    pub supervised: f64,
    pub rg: f64,
    /// Observations at which the clock began (0 but for a run resumed from
    /// a binary that kept no wall times): per-1 000 figures divide by the
    /// observations since.
    #[serde(default)]
    pub from_obs: u64,
}

/// Outcome ratios of a block of training episodes.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct BlockSummary {
    pub observations: u64,
    pub episodes: u64,
    pub success: f64,
    pub wrong_pickup: f64,
    pub timeout: f64,
}

/// Outcome ratios of a greedy evaluation.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct EvalSummary {
    pub observations: u64,
    pub episodes: u64,
    pub success: f64,
    pub wrong_pickup: f64,
    pub timeout: f64,
    pub mean_length: f64,
}

/// The hindsight agents' statistics (each null when not measured yet).
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct HindsightSummary {
    /// Training blocks the figures average over.
    #[serde(default)]
    pub blocks: u64,
    pub relabelled_frac: Option<f64>,
    /// Eligible failures per episode, and the relabelled share of them.
    #[serde(default)]
    pub eligible_frac: Option<f64>,
    #[serde(default)]
    pub relabelled_of_eligible: Option<f64>,
    pub gate_open_frac: Option<f64>,
    pub relabel_correct: Option<f64>,
    pub rg_val_acc: Option<f64>,
    pub any_colour: Option<f64>,
    pub any_shape: Option<f64>,
    /// The language of the last RG round (`rg_lang/*`; absent in older files).
    #[serde(default)]
    pub language: Option<LanguageSummary>,
}

/// The language metrics of one RG round (`rg::language`), as logged under
/// `rg_lang/` in `metrics.jsonl`; each null when that round could not
/// measure it.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
#[serde(default)]
pub struct LanguageSummary {
    /// The step of the row (observations of a training run, the epoch of `ether rg`).
    pub step: u64,
    pub sample: Option<f64>,
    pub accuracy: Option<f64>,
    pub topsim_cells: Option<f64>,
    pub topsim_objects: Option<f64>,
    pub posdis: Option<f64>,
    pub bosdis: Option<f64>,
    pub msg_entropy: Option<f64>,
    pub distinct_messages: Option<f64>,
    pub tokens_used: Option<f64>,
    pub mean_length: Option<f64>,
}

impl LanguageSummary {
    /// From one `metrics.jsonl` row; None unless it holds `rg_lang/sample`.
    pub fn from_row(row: &serde_json::Value) -> Option<LanguageSummary> {
        let num = |k: &str| {
            row.get(format!("rg_lang/{k}"))
                .and_then(serde_json::Value::as_f64)
        };
        num("sample")?;
        Some(LanguageSummary {
            step: row
                .get("step")
                .and_then(serde_json::Value::as_u64)
                .unwrap_or(0),
            sample: num("sample"),
            accuracy: num("accuracy"),
            topsim_cells: num("topsim_cells"),
            topsim_objects: num("topsim_objects"),
            posdis: num("posdis"),
            bosdis: num("bosdis"),
            msg_entropy: num("msg_entropy"),
            distinct_messages: num("distinct_messages"),
            tokens_used: num("tokens_used"),
            mean_length: num("mean_length"),
        })
    }
}

impl RunSummary {
    /// `dir/summary.json`, or `None` if the folder has none (an older or
    /// just-started run).
    ///
    /// # Errors
    /// The file exists but cannot be read, is not this schema's JSON, or has
    /// a newer schema number (each message names the file).
    pub fn read(dir: &Path) -> Result<Option<RunSummary>> {
        let p = dir.join(FILE);
        if !p.exists() {
            return Ok(None);
        }
        let text =
            std::fs::read_to_string(&p).with_context(|| format!("cannot read {}", p.display()))?;
        let s: RunSummary = serde_json::from_str(&text)
            .map_err(|e| anyhow::anyhow!("{}:{}: not a run summary: {e}", p.display(), e.line()))?;
        if s.schema > SCHEMA {
            bail!(
                "{}: schema {} is newer than this binary's {SCHEMA}; rebuild ether",
                p.display(),
                s.schema
            );
        }
        Ok(Some(s))
    }

    /// Write `dir/summary.json` (pretty JSON, through a temporary file).
    ///
    /// # Errors
    /// The file cannot be written.
    pub fn write(&self, dir: &Path) -> Result<()> {
        let text = serde_json::to_string_pretty(self).expect("a summary always serialises");
        crate::run_folder::write_atomic(&dir.join(FILE), text.as_bytes())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The example of the issue (comments dropped) reads, and round-trips.
    #[test]
    fn issue_example_reads_and_round_trips() {
        let text = r#"{
  "schema": 1, "name": "r2d2-repro-s10",
  "agent": "r2d2", "preset": "repro", "n_neg": null, "seed": 10,
  "overrides": ["log.checkpoint_every_obs=10000"],
  "commit": "51518c3", "cpu": "AMD EPYC", "kernels": "faer", "threads": 2,
  "finished": false,
  "budget_obs": 200000, "observations": 40000, "updates": 4400, "episodes": 2600,
  "wall_seconds": {"total": 0.0, "learner": 0.0, "acting": 0.0, "supervised": 0.0, "rg": 0.0},
  "last_block": {"observations": 39800, "episodes": 256, "success": 0.2, "wrong_pickup": 0.5, "timeout": 0.3},
  "final_eval": {"observations": 50016, "episodes": 256, "success": 0.25, "wrong_pickup": 0.5, "timeout": 0.25, "mean_length": 17.0},
  "hindsight": {"relabelled_frac": 0.5, "gate_open_frac": null, "relabel_correct": null, "rg_val_acc": 0.9, "any_colour": 9.1, "any_shape": 0.0}
}"#;
        let dir = std::env::temp_dir().join(format!("ether-summary-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        assert!(RunSummary::read(&dir).unwrap().is_none());
        std::fs::write(dir.join(FILE), text).unwrap();
        let s = RunSummary::read(&dir).unwrap().unwrap();
        assert_eq!((s.seed, s.observations, s.n_neg), (10, 40000, None));
        assert_eq!(s.final_eval.as_ref().unwrap().mean_length, 17.0);
        assert_eq!(s.hindsight.as_ref().unwrap().any_colour, Some(9.1));
        // a file from before the language metrics reads, without them
        assert_eq!(s.hindsight.as_ref().unwrap().language, None);
        s.write(&dir).unwrap();
        assert_eq!(RunSummary::read(&dir).unwrap().unwrap(), s);
        std::fs::write(dir.join(FILE), "{\"schema\": 1, \"seed\": \"ten\"}").unwrap();
        let e = RunSummary::read(&dir).unwrap_err().to_string();
        assert!(e.contains("summary.json:1") && e.contains("ten"), "{e}");
        std::fs::remove_dir_all(&dir).ok();
    }
}
