//! `ether report RUN_DIRS… [--out results/]` (issue 28 part 4): the paper's
//! tables from our run folders, beside the paper's values ([`paper`]).
//!
//! Each folder is read from its `summary.json` ([`RunSummary`]) where it
//! has one, else from `config.toml` (commit line, `agent`, `preset`, `seed`,
//! `budget_obs`) and `metrics.jsonl`; plus its `eval-*.json` files. Runs are
//! grouped by agent, preset, HIGhER++'s n and the config keys that change
//! the algorithm (every key that differs from the preset's defaults except
//! the seed, the budget and `log.*`). Written into `--out`: `README.md`
//! (success ratio, greedy evaluation, alignment, cost, figure),
//! `summary.csv` (one row per run) and `success.svg` / `success.png`.
//!
//! A run that has not reached its budget is listed on its own and never
//! averaged with finished ones. To add a table: collect its numbers in
//! [`Run`], then add a `section_*` function and call it in [`render`].

pub mod paper;

use crate::config::Config;
use crate::eval::EvalFile;
use crate::her::{preset_sets, AgentKind, Preset};
use crate::logging::plot::{fmt_tick, write_chart, Chart, RefLine, Series};
use crate::run_summary::{LanguageSummary, RunSummary, WallSeconds};
use anyhow::{anyhow, bail, Context, Result};
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// `ether report` arguments.
#[derive(Debug, Clone, clap::Args)]
pub struct ReportArgs {
    /// Run folders (each holds config.toml).
    #[arg(required = true)]
    pub runs: Vec<PathBuf>,
    /// Output folder.
    #[arg(long, default_value = "results")]
    pub out: PathBuf,
}

/// What the report knows of one run folder.
#[derive(Clone, Debug)]
pub struct Run {
    pub dir: PathBuf,
    pub name: String,
    pub agent: String,
    pub preset: String,
    pub n_neg: Option<usize>,
    pub seed: u64,
    /// Algorithm-changing keys that differ from the preset: `key=value`, sorted.
    pub algo: Vec<String>,
    pub burn_in: bool,
    pub budget_obs: u64,
    pub observations: u64,
    pub finished: bool,
    /// Training success ratio per block: (observations, ratio).
    pub curve: Vec<(f64, f64)>,
    /// The last complete block's success ratio.
    pub final_train: Option<f64>,
    pub evals: Vec<EvalFile>,
    pub wall: Option<WallSeconds>,
    /// Observations per second of the last timing row (when no summary).
    pub sps: Option<f64>,
    pub machine: String,
    pub commit: String,
    /// Alignment of the last RG validation pass, %.
    pub any_colour: Option<f64>,
    pub any_shape: Option<f64>,
    /// The language of the last RG round (`summary.json`, else the last
    /// `rg_lang/*` row of `metrics.jsonl`).
    pub language: Option<LanguageSummary>,
}

/// Keys that never define a group.
fn ignored(key: &str) -> bool {
    matches!(
        key,
        "seed" | "budget_obs" | "agent" | "preset" | "her.n_neg"
    ) || key.starts_with("log.")
}

fn flatten(t: &toml::Table, prefix: &str, out: &mut BTreeMap<String, String>) {
    for (k, v) in t {
        let key = if prefix.is_empty() {
            k.clone()
        } else {
            format!("{prefix}.{k}")
        };
        match v {
            toml::Value::Table(s) => flatten(s, &key, out),
            v => {
                out.insert(key, v.to_string());
            }
        }
    }
}

/// The rows of a JSONL file; where it is missing, those of its gzipped copy
/// `<path>.gz` (how `tools/collect-run.sh` stores a large `metrics.jsonl`);
/// neither: none.
fn read_jsonl(path: &Path) -> Result<Vec<serde_json::Value>> {
    let gz = path.with_extension("jsonl.gz");
    let (path, text) = if path.exists() {
        let t = std::fs::read_to_string(path)
            .with_context(|| format!("cannot read {}", path.display()))?;
        (path.to_path_buf(), t)
    } else if gz.exists() {
        use std::io::Read;
        let f =
            std::fs::File::open(&gz).with_context(|| format!("cannot read {}", gz.display()))?;
        let mut t = String::new();
        flate2::read::GzDecoder::new(f)
            .read_to_string(&mut t)
            .with_context(|| format!("{} is not a readable gzip of JSON lines", gz.display()))?;
        (gz, t)
    } else {
        return Ok(Vec::new());
    };
    let path = path.as_path();
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            serde_json::from_str(l)
                .map_err(|e| anyhow!("{}:{}: not JSON: {e}", path.display(), i + 1))
        })
        .collect()
}

/// Read one run folder.
///
/// # Errors
/// No `config.toml`, or a malformed `config.toml`, `summary.json`,
/// `metrics.jsonl` or `eval-*.json` (the message names the file).
pub fn read_run(dir: &Path) -> Result<Run> {
    let cp = dir.join("config.toml");
    let text = std::fs::read_to_string(&cp).with_context(|| {
        format!(
            "{} is not a run folder: cannot read {}",
            dir.display(),
            cp.display()
        )
    })?;
    let raw: toml::Table = text
        .parse()
        .map_err(|e| anyhow!("{}: not TOML: {e}", cp.display()))?;
    let mut flat = BTreeMap::new();
    flatten(&raw, "", &mut flat);
    let summary = RunSummary::read(dir)?;
    let s = summary.as_ref();
    let unq = |k: &str| flat.get(k).map(|v| v.trim_matches('"').to_string());
    let agent = s.map_or_else(
        || unq("agent").unwrap_or_else(|| "r2d2".into()),
        |s| s.agent.clone(),
    );
    let preset = s.map_or_else(
        || unq("preset").unwrap_or_else(|| "paper".into()),
        |s| s.preset.clone(),
    );
    let kind = AgentKind::parse(&agent).with_context(|| format!("{}: agent", cp.display()))?;
    let n_neg = match s {
        Some(s) => s.n_neg,
        None => (kind == AgentKind::HigherPlusPlus)
            .then(|| unq("her.n_neg").and_then(|v| v.parse().ok()))
            .flatten(),
    };
    let num = |k: &str| unq(k).and_then(|v| v.parse::<u64>().ok());
    let seed = s.map_or_else(|| num("seed").unwrap_or(0), |s| s.seed);
    let budget_obs = s.map_or_else(|| num("budget_obs").unwrap_or(0), |s| s.budget_obs);
    let commit = s.map_or_else(
        || {
            text.lines()
                .next()
                .and_then(|l| l.strip_prefix("# git commit "))
                .unwrap_or("unknown")
                .trim()
                .to_string()
        },
        |s| s.commit.clone(),
    );
    // The preset's own values, to find what this run changed.
    let pre = preset_sets(
        kind,
        Preset::parse(&preset)?,
        n_neg.filter(|_| kind == AgentKind::HigherPlusPlus),
    )?;
    let base: toml::Table = Config::load_with_preset(&pre, None, &[])?
        .to_toml()
        .parse()
        .expect("our own TOML parses");
    let mut base_flat = BTreeMap::new();
    flatten(&base, "", &mut base_flat);
    // R2D2 reads neither the hindsight nor the RG keys.
    let unused =
        |k: &str| kind == AgentKind::R2d2 && (k.starts_with("her.") || k.starts_with("rg."));
    let algo: Vec<String> = flat
        .iter()
        .filter(|(k, v)| !ignored(k) && !unused(k) && base_flat.get(*k) != Some(*v))
        .map(|(k, v)| format!("{k}={v}"))
        .collect();
    let burn_in = unq("r2d2.burn_in").is_none_or(|v| v != "0");

    let metrics = read_jsonl(&dir.join("metrics.jsonl"))?;
    let mut curve = Vec::new();
    let (mut last_step, mut any_colour, mut any_shape) = (0u64, None, None);
    let mut language = None;
    for row in &metrics {
        if let Some(l) = LanguageSummary::from_row(row) {
            language = Some(l);
        }
        let step = row["step"].as_u64().unwrap_or(0);
        last_step = last_step.max(step);
        if let Some(v) = row["train/success_ratio"].as_f64() {
            curve.push((step as f64, v));
        }
        if let Some(v) = row["rg_val/any_colour"].as_f64() {
            any_colour = Some(v);
        }
        if let Some(v) = row["rg_val/any_shape"].as_f64() {
            any_shape = Some(v);
        }
    }
    let timing = read_jsonl(&dir.join("timing.jsonl"))?;
    let sps = timing.iter().rev().find_map(|r| r["time/sps"].as_f64());
    // Without a summary: the later of the last metrics row and the checkpoint.
    let ck_obs = std::fs::read_to_string(crate::run_folder::checkpoint_dir(dir).join("state.json"))
        .ok()
        .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
        .and_then(|v| v["observations"].as_u64());
    let observations = s.map_or(last_step.max(ck_obs.unwrap_or(0)), |s| s.observations);
    let finished = s.map_or(observations >= budget_obs, |s| s.finished);
    let final_train = s
        .and_then(|s| s.last_block.as_ref().map(|b| b.success))
        .or_else(|| curve.last().map(|p| p.1));
    if let Some(h) = s.and_then(|s| s.hindsight.as_ref()) {
        any_colour = h.any_colour.or(any_colour);
        any_shape = h.any_shape.or(any_shape);
        language = h.language.clone().or(language);
    }
    let mut evals = Vec::new();
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("cannot list {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("eval-") && n.ends_with(".json"))
        })
        .collect();
    files.sort();
    for p in files {
        let t =
            std::fs::read_to_string(&p).with_context(|| format!("cannot read {}", p.display()))?;
        let f: EvalFile = serde_json::from_str(&t)
            .map_err(|e| anyhow!("{}:{}: not an eval file: {e}", p.display(), e.line()))?;
        evals.push(f);
    }
    let name = s.map_or_else(
        || {
            dir.canonicalize()
                .unwrap_or_else(|_| dir.to_path_buf())
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default()
        },
        |s| s.name.clone(),
    );
    let machine = s.map_or_else(String::new, |s| format!("{}, {} threads", s.cpu, s.threads));
    Ok(Run {
        dir: dir.to_path_buf(),
        name,
        agent,
        preset,
        n_neg,
        seed,
        algo,
        burn_in,
        budget_obs,
        observations,
        finished,
        curve,
        final_train,
        evals,
        wall: s.map(|s| s.wall_seconds.clone()),
        sps,
        machine,
        commit,
        any_colour,
        any_shape,
        language,
    })
}

/// Runs of one (agent, preset, n, algorithm overrides).
pub struct Group<'a> {
    /// `G1`, `G2`, ... in order of first appearance.
    pub id: String,
    pub runs: Vec<&'a Run>,
}

impl Group<'_> {
    fn first(&self) -> &Run {
        self.runs[0]
    }

    /// `ether+ repro`, `higher++ (n=4) paper`.
    pub fn label(&self) -> String {
        let r = self.first();
        let n = r.n_neg.map_or(String::new(), |n| format!(" (n={n})"));
        format!("{}{n} {}", r.agent, r.preset)
    }

    fn overrides(&self) -> String {
        let a = &self.first().algo;
        match a.len() {
            0 => "—".into(),
            1..=2 => a.join(", ").replace('|', "\\|"),
            k => format!("{k} keys (see [{}](#overrides))", self.id),
        }
    }

    fn finished(&self) -> Vec<&Run> {
        self.runs.iter().copied().filter(|r| r.finished).collect()
    }

    fn unfinished(&self) -> Vec<&Run> {
        self.runs.iter().copied().filter(|r| !r.finished).collect()
    }

    /// The runs the figure and the averages use: the finished ones, or (if
    /// none has finished) the unfinished ones.
    fn shown(&self) -> (Vec<&Run>, bool) {
        let f = self.finished();
        if f.is_empty() {
            (self.unfinished(), false)
        } else {
            (f, true)
        }
    }

    fn paper_success(&self) -> Option<&'static paper::SuccessRow> {
        let r = self.first();
        paper::success(&r.agent, r.n_neg, r.burn_in)
    }
}

/// Group runs by (agent, preset, n, algorithm overrides), in input order.
pub fn group(runs: &[Run]) -> Vec<Group<'_>> {
    let mut keys: Vec<(String, String, Option<usize>, Vec<String>)> = Vec::new();
    let mut groups: Vec<Group> = Vec::new();
    for r in runs {
        let k = (r.agent.clone(), r.preset.clone(), r.n_neg, r.algo.clone());
        match keys.iter().position(|x| *x == k) {
            Some(i) => groups[i].runs.push(r),
            None => {
                keys.push(k);
                groups.push(Group {
                    id: format!("G{}", groups.len() + 1),
                    runs: vec![r],
                });
            }
        }
    }
    for g in &mut groups {
        g.runs.sort_by_key(|r| r.seed);
    }
    groups
}

/// Mean and sample standard deviation (0 for one value).
pub fn mean_std(v: &[f64]) -> (f64, f64) {
    let n = v.len() as f64;
    let m = v.iter().sum::<f64>() / n.max(1.0);
    if v.len() < 2 {
        return (m, 0.0);
    }
    let var = v.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / (n - 1.0);
    (m, var.sqrt())
}

fn pm(v: &[f64]) -> String {
    match v.len() {
        0 => "—".into(),
        1 => format!("{:.2}", v[0]),
        _ => {
            let (m, s) = mean_std(v);
            format!("{m:.2} ± {s:.2}")
        }
    }
}

fn obs(n: u64) -> String {
    // 200000 → "200 000"
    let s = n.to_string();
    let mut out = String::new();
    for (i, c) in s.chars().enumerate() {
        if i > 0 && (s.len() - i).is_multiple_of(3) {
            out.push('\u{202f}');
        }
        out.push(c);
    }
    out
}

fn seeds(runs: &[&Run]) -> String {
    runs.iter()
        .map(|r| r.seed.to_string())
        .collect::<Vec<_>>()
        .join(", ")
}

fn section_success(s: &mut String, groups: &[Group]) {
    s.push_str("## Success ratio\n\nTraining success ratio (%) of the last complete block of 256 ε-greedy episodes \
        (the paper's metric, spec §8), mean ± sample std over seeds. A run that has not reached its budget \
        has a row of its own and is never averaged with finished runs. Paper: Table 1 (with burn-in) or \
        Table 3 (without), 200 000 observations.\n\n");
    s.push_str("| group | agent | overrides | runs (seeds) | ours % | budget reached | paper % |\n|---|---|---|---|---|---|---|\n");
    for g in groups {
        let p = g.paper_success().map_or("—".into(), |r| {
            let t = if r.burn_in { "T1" } else { "T3" };
            format!("{:.2} ± {:.2} ({t})", r.mean, r.std)
        });
        let f = g.finished();
        if !f.is_empty() {
            let v: Vec<f64> = f
                .iter()
                .filter_map(|r| r.final_train.map(|x| 100.0 * x))
                .collect();
            let budgets: Vec<u64> = f.iter().map(|r| r.budget_obs).collect();
            let b = if budgets.iter().all(|&b| b == budgets[0]) {
                obs(budgets[0])
            } else {
                "mixed".into()
            };
            let _ = writeln!(
                s,
                "| {} | {} | {} | {} ({}) | {} | {b} of {b}{} | {p} |",
                g.id,
                g.label(),
                g.overrides(),
                f.len(),
                seeds(&f),
                pm(&v),
                if budgets[0] == paper::PAPER_BUDGET {
                    ""
                } else {
                    " (not the paper's 200 000)"
                },
            );
        }
        for r in g.unfinished() {
            let v = r
                .final_train
                .map_or("—".into(), |x| format!("{:.2}", 100.0 * x));
            let _ = writeln!(
                s,
                "| {} | {} | {} | unfinished (seed {}) | {v} so far | {} of {} | {p} |",
                g.id,
                g.label(),
                g.overrides(),
                r.seed,
                obs(r.observations),
                obs(r.budget_obs)
            );
        }
    }
    let _ = writeln!(
        s,
        "\nRandom policy: {:.1} % (the floor in the figure).\n",
        paper::RANDOM_FLOOR
    );
}

fn section_eval(s: &mut String, groups: &[Group]) {
    s.push_str("## Greedy evaluation\n\n`ether eval` (ε = 0, BatchNorm eval mode) of each run's latest checkpoint, \
        from its `eval-<name>.json`: `layouts-60000` is the 256 shared minigrid layouts. Ratios in %, mean ± std \
        over seeds (with one run: its 95 % Wilson interval).\n\n");
    let mut rows = 0;
    let mut t = String::from("| group | agent | evaluation | runs (seeds) | checkpoint obs | success % | wrong pickup % | timeout % | mean length |\n|---|---|---|---|---|---|---|---|---|\n");
    for g in groups {
        for finished in [true, false] {
            let runs: Vec<&Run> = g
                .runs
                .iter()
                .copied()
                .filter(|r| r.finished == finished)
                .collect();
            let mut names: Vec<&str> = runs
                .iter()
                .flat_map(|r| r.evals.iter().map(|e| e.name.as_str()))
                .collect();
            names.sort_unstable();
            names.dedup();
            for name in names {
                let es: Vec<(&Run, &EvalFile)> = runs
                    .iter()
                    .filter_map(|r| r.evals.iter().find(|e| e.name == name).map(|e| (*r, e)))
                    .collect();
                let col = |f: &dyn Fn(&EvalFile) -> &crate::eval::Rate| -> String {
                    if es.len() == 1 {
                        let r = f(es[0].1);
                        format!(
                            "{:.1} [{:.1}, {:.1}]",
                            100.0 * r.ratio,
                            100.0 * r.wilson95[0],
                            100.0 * r.wilson95[1]
                        )
                    } else {
                        pm(&es.iter().map(|e| 100.0 * f(e.1).ratio).collect::<Vec<_>>())
                    }
                };
                let ck: Vec<u64> = es.iter().map(|e| e.1.checkpoint_observations).collect();
                let ck = if ck.iter().all(|&c| c == ck[0]) {
                    obs(ck[0])
                } else {
                    format!(
                        "{}–{}",
                        obs(*ck.iter().min().expect("nonempty")),
                        obs(*ck.iter().max().expect("nonempty"))
                    )
                };
                let rs: Vec<&Run> = es.iter().map(|e| e.0).collect();
                let lens: Vec<f64> = es.iter().map(|e| e.1.mean_length).collect();
                let _ = writeln!(
                    t,
                    "| {} | {} | {name} ({} episodes) | {}{} ({}) | {ck} | {} | {} | {} | {:.1} |",
                    g.id,
                    g.label(),
                    es[0].1.episodes,
                    es.len(),
                    if finished { "" } else { " unfinished" },
                    seeds(&rs),
                    col(&|e| &e.success),
                    col(&|e| &e.wrong_pickup),
                    col(&|e| &e.timeout),
                    mean_std(&lens).0
                );
                rows += 1;
            }
        }
    }
    if rows == 0 {
        s.push_str("No run has an `eval-*.json` yet (`ether eval --run DIR --layouts ../shared/eval/layouts-60000.jsonl`).\n\n");
    } else {
        s.push_str(&t);
        s.push('\n');
    }
}

fn section_alignment(s: &mut String, groups: &[Group]) {
    s.push_str("## Alignment\n\nAny-Colour and Any-Shape (%) of the last RG validation pass (spec §8), mean ± std over \
        seeds, beside Table 2.\n\n| group | agent | runs (seeds) | Any-Colour % | Any-Shape % | paper Any-Colour % | paper Any-Shape % |\n|---|---|---|---|---|---|---|\n");
    for g in groups {
        let r0 = g.first();
        let paper = paper::alignment(&r0.agent);
        let (runs, fin) = g.shown();
        let c: Vec<f64> = runs.iter().filter_map(|r| r.any_colour).collect();
        let a: Vec<f64> = runs.iter().filter_map(|r| r.any_shape).collect();
        if paper.is_none() && c.is_empty() && a.is_empty() {
            continue;
        }
        let (pc, pa) = paper.map_or(("—".into(), "—".into()), |(cm, cs, am, as_)| {
            (format!("{cm} ± {cs}"), format!("{am} ± {as_}"))
        });
        let _ = writeln!(
            s,
            "| {} | {} | {}{} ({}) | {} | {} | {pc} | {pa} |",
            g.id,
            g.label(),
            runs.len(),
            if fin { "" } else { " unfinished" },
            seeds(&runs),
            pm(&c),
            pm(&a)
        );
    }
    s.push('\n');
}

/// The emergent language of the last RG round (`rg::language`), for the
/// groups whose runs measured it; left out when none did.
fn section_language(s: &mut String, groups: &[Group]) {
    let rows: Vec<(&Group, Vec<&Run>, bool)> = groups
        .iter()
        .map(|g| {
            let (runs, fin) = g.shown();
            (g, runs, fin)
        })
        .filter(|(_, runs, _)| runs.iter().any(|r| r.language.is_some()))
        .collect();
    if rows.is_empty() {
        return;
    }
    s.push_str("## Language\n\nThe speaker's greedy messages on the first `rg.language_sample` validation stimuli of \
        the last RG round (`rg::language`; the paper has no such table): topographic similarity against the view's \
        cells and against its set of visible objects, positional and bag-of-symbols disentanglement over the \
        goal-relevant object's colour and shape, message entropy (nats), distinct messages and mean length; \
        mean ± std over the runs shown that measured it.\n\n\
        | group | agent | runs (seeds) | topsim cells | topsim objects | posdis | bosdis | entropy | distinct | length |\n\
        |---|---|---|---|---|---|---|---|---|---|\n");
    for (g, runs, fin) in rows {
        let with: Vec<&LanguageSummary> = runs.iter().filter_map(|r| r.language.as_ref()).collect();
        let col = |f: &dyn Fn(&LanguageSummary) -> Option<f64>| {
            let v: Vec<f64> = with.iter().filter_map(|l| f(l)).collect();
            pm(&v)
        };
        let _ = writeln!(
            s,
            "| {} | {} | {}{} ({}) | {} | {} | {} | {} | {} | {} | {} |",
            g.id,
            g.label(),
            with.len(),
            if fin { "" } else { " unfinished" },
            seeds(&runs),
            col(&|l| l.topsim_cells),
            col(&|l| l.topsim_objects),
            col(&|l| l.posdis),
            col(&|l| l.bosdis),
            col(&|l| l.msg_entropy),
            col(&|l| l.distinct_messages),
            col(&|l| l.mean_length),
        );
    }
    s.push('\n');
}

fn section_cost(s: &mut String, groups: &[Group]) {
    s.push_str("## Cost\n\nWall seconds per 1 000 observations by phase (from `summary.json`; a run without one \
        has only its total from the last `time/sps`), mean over the runs shown, and the machine.\n\n\
        | group | agent | runs | total | learner | acting | supervised | RG | machine |\n|---|---|---|---|---|---|---|---|---|\n");
    for g in groups {
        let (runs, _) = g.shown();
        let per = |f: &dyn Fn(&WallSeconds) -> f64| -> String {
            let v: Vec<f64> = runs
                .iter()
                .filter_map(|r| {
                    r.wall
                        .as_ref()
                        .filter(|_| r.observations > 0)
                        .filter(|w| r.observations > w.from_obs)
                        .map(|w| 1000.0 * f(w) / (r.observations - w.from_obs) as f64)
                })
                .collect();
            if v.is_empty() {
                "—".into()
            } else {
                format!("{:.1}", mean_std(&v).0)
            }
        };
        let mut total = per(&|w| w.total);
        if total == "—" {
            let v: Vec<f64> = runs
                .iter()
                .filter_map(|r| r.sps.map(|x| 1000.0 / x.max(1e-9)))
                .collect();
            if !v.is_empty() {
                total = format!("≈ {:.1}", mean_std(&v).0);
            }
        }
        let mut machines: Vec<&str> = runs
            .iter()
            .map(|r| r.machine.as_str())
            .filter(|m| !m.is_empty())
            .collect();
        machines.sort_unstable();
        machines.dedup();
        let _ = writeln!(
            s,
            "| {} | {} | {} | {total} | {} | {} | {} | {} | {} |",
            g.id,
            g.label(),
            runs.len(),
            per(&|w| w.learner),
            per(&|w| w.acting),
            per(&|w| w.supervised),
            per(&|w| w.rg),
            if machines.is_empty() {
                "—".into()
            } else {
                machines.join("; ")
            }
        );
    }
    s.push('\n');
}

fn section_overrides(s: &mut String, groups: &[Group]) {
    s.push_str("## Overrides\n\nConfig keys that differ from each group's preset (seed, budget and `log.*` ignored), \
        and its runs.\n\n");
    for g in groups {
        let _ = writeln!(
            s,
            "- **{}** {}: runs {}",
            g.id,
            g.label(),
            g.runs
                .iter()
                .map(|r| format!("`{}`", r.name))
                .collect::<Vec<_>>()
                .join(", ")
        );
        for a in &g.first().algo {
            let _ = writeln!(s, "  - `{a}`");
        }
    }
    s.push('\n');
}

/// `(x, low, high)` points of a band.
pub type Band = Vec<(f64, f64, f64)>;

/// Mean and min–max band over the runs' curves on a common grid of 61
/// points: at each grid point, the runs whose curve spans it, each
/// interpolated linearly between its block points. One run: its own points
/// and no band. Ratios in %.
pub fn mean_band(curves: &[&[(f64, f64)]]) -> (Vec<(f64, f64)>, Band) {
    let spans: Vec<(f64, f64)> = curves
        .iter()
        .filter(|c| !c.is_empty())
        .map(|c| (c[0].0, c[c.len() - 1].0))
        .collect();
    if spans.is_empty() {
        return (Vec::new(), Vec::new());
    }
    if curves.len() == 1 {
        let m: Vec<(f64, f64)> = curves[0].iter().map(|p| (p.0, 100.0 * p.1)).collect();
        return (m, Vec::new());
    }
    let lo = spans.iter().map(|s| s.0).fold(f64::MAX, f64::min);
    let hi = spans.iter().map(|s| s.1).fold(f64::MIN, f64::max);
    let k = 60;
    let (mut mean, mut band) = (Vec::new(), Vec::new());
    for i in 0..=k {
        let x = if hi > lo {
            lo + (hi - lo) * i as f64 / k as f64
        } else {
            lo
        };
        let ys: Vec<f64> = curves
            .iter()
            .filter_map(|c| interp(c, x))
            .map(|y| 100.0 * y)
            .collect();
        if ys.is_empty() {
            continue;
        }
        let (m, _) = mean_std(&ys);
        mean.push((x, m));
        band.push((
            x,
            ys.iter().copied().fold(f64::MAX, f64::min),
            ys.iter().copied().fold(f64::MIN, f64::max),
        ));
        if hi <= lo {
            break;
        }
    }
    (mean, band)
}

fn interp(c: &[(f64, f64)], x: f64) -> Option<f64> {
    let (first, last) = (c.first()?, c.last()?);
    if x < first.0 || x > last.0 {
        return None;
    }
    let j = c.partition_point(|p| p.0 < x);
    if j == 0 {
        return Some(c[0].1);
    }
    let (a, b) = (c[j - 1], c[j.min(c.len() - 1)]);
    if b.0 <= a.0 {
        return Some(b.1);
    }
    Some(a.1 + (b.1 - a.1) * (x - a.0) / (b.0 - a.0))
}

fn figure(out: &Path, groups: &[Group]) -> Result<()> {
    let mut names = Vec::new();
    let mut data = Vec::new();
    for g in groups {
        let (runs, fin) = g.shown();
        let curves: Vec<&[(f64, f64)]> = runs.iter().map(|r| r.curve.as_slice()).collect();
        data.push(mean_band(&curves));
        names.push(format!(
            "{} {} ({} seed{}{})",
            g.id,
            g.label(),
            runs.len(),
            if runs.len() == 1 { "" } else { "s" },
            if fin { "" } else { ", unfinished" }
        ));
    }
    let series: Vec<Series> = data
        .iter()
        .zip(&names)
        .enumerate()
        .map(|(i, ((m, b), name))| Series {
            name,
            points: m,
            band: (!b.is_empty()).then_some(b.as_slice()),
            colour: Some(i),
            // The mean of several runs is on a grid: no dots there.
            markers: b.is_empty(),
        })
        .collect();
    let mut refs = vec![RefLine {
        name: format!("random policy {:.1} %", paper::RANDOM_FLOOR),
        y: paper::RANDOM_FLOOR,
        colour: None,
    }];
    for (i, g) in groups.iter().enumerate() {
        if let Some(p) = g.paper_success() {
            let n = p.n_neg.map_or(String::new(), |n| format!(" (n={n})"));
            let t = if p.burn_in { "" } else { " w/o burn-in" };
            let name = format!("paper {}{n}{t}: {:.2} %", p.agent, p.mean);
            if !refs.iter().any(|r| r.name == name) {
                refs.push(RefLine {
                    name,
                    y: p.mean,
                    colour: Some(i),
                });
            }
        }
    }
    write_chart(
        &out.join("success"),
        &Chart {
            title: "Training success ratio (mean and min–max over seeds)",
            x_label: "observations",
            y_label: "success ratio (%)",
            series: &series,
            refs: &refs,
        },
    )
}

fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

/// `summary.csv`: one row per run.
pub fn csv(runs: &[Run], groups: &[Group]) -> String {
    let mut eval_names: Vec<&str> = runs
        .iter()
        .flat_map(|r| r.evals.iter().map(|e| e.name.as_str()))
        .collect();
    eval_names.sort_unstable();
    eval_names.dedup();
    let mut s = String::from("run,group,agent,preset,n_neg,seed,overrides,finished,budget_obs,observations,train_success_pct");
    for n in &eval_names {
        let _ = write!(
            s,
            ",eval_{n}_success_pct,eval_{n}_wrong_pickup_pct,eval_{n}_timeout_pct"
        );
    }
    s.push_str(",any_colour_pct,any_shape_pct,s_per_1k_total,s_per_1k_learner,s_per_1k_acting,s_per_1k_supervised,s_per_1k_rg,machine,commit,\
        lang_topsim_cells,lang_topsim_objects,lang_posdis,lang_bosdis,lang_msg_entropy,lang_distinct_messages,lang_mean_length\n");
    let f = |v: Option<f64>| v.map_or(String::new(), |x| format!("{x:.4}"));
    for g in groups {
        for r in &g.runs {
            let mut row = vec![
                csv_field(&r.name),
                g.id.clone(),
                csv_field(&r.agent),
                r.preset.clone(),
                r.n_neg.map_or(String::new(), |n| n.to_string()),
                r.seed.to_string(),
                csv_field(&r.algo.join(" ")),
                r.finished.to_string(),
                r.budget_obs.to_string(),
                r.observations.to_string(),
                f(r.final_train.map(|x| 100.0 * x)),
            ];
            for n in &eval_names {
                let e = r.evals.iter().find(|e| e.name == *n);
                for k in 0..3 {
                    row.push(f(e.map(|e| {
                        100.0 * [&e.success, &e.wrong_pickup, &e.timeout][k].ratio
                    })));
                }
            }
            row.push(f(r.any_colour));
            row.push(f(r.any_shape));
            match &r.wall {
                Some(w) => {
                    let timed = r.observations.saturating_sub(w.from_obs);
                    let per = |x: f64| (timed > 0).then(|| 1000.0 * x / timed as f64);
                    for x in [w.total, w.learner, w.acting, w.supervised, w.rg] {
                        row.push(f(per(x)));
                    }
                }
                None => {
                    row.push(f(r.sps.map(|x| 1000.0 / x.max(1e-9))));
                    row.extend(std::iter::repeat_n(String::new(), 4));
                }
            }
            row.push(csv_field(&r.machine));
            row.push(csv_field(&r.commit));
            // the language of the last RG round, after the older columns
            let l = r.language.as_ref();
            for v in [
                l.and_then(|l| l.topsim_cells),
                l.and_then(|l| l.topsim_objects),
                l.and_then(|l| l.posdis),
                l.and_then(|l| l.bosdis),
                l.and_then(|l| l.msg_entropy),
                l.and_then(|l| l.distinct_messages),
                l.and_then(|l| l.mean_length),
            ] {
                row.push(f(v));
            }
            s.push_str(&row.join(","));
            s.push('\n');
        }
    }
    s
}

/// `README.md` of the results folder.
pub fn render(groups: &[Group]) -> String {
    let mut s = String::from("# Results\n\nWritten by `ether report`; do not edit by hand. Our runs beside the \
        paper's numbers (spec §9, embedded in `ether/report/paper.rs`). Per-run numbers: `summary.csv`.\n\n\
        ![training success ratio](success.png)\n\n([SVG](success.svg)) Training success ratio against observations: \
        mean over the seeds of each group (band: min to max), the random policy's floor and the paper's final \
        values as dashed lines.\n\n");
    section_success(&mut s, groups);
    section_eval(&mut s, groups);
    section_alignment(&mut s, groups);
    section_language(&mut s, groups);
    section_cost(&mut s, groups);
    section_overrides(&mut s, groups);
    s
}

/// Read the runs, write the report.
///
/// # Errors
/// A folder that cannot be read (see [`read_run`]) or an output that cannot
/// be written.
pub fn run(args: &ReportArgs) -> Result<()> {
    let runs: Vec<Run> = args
        .runs
        .iter()
        .map(|d| read_run(d))
        .collect::<Result<_>>()?;
    if runs.is_empty() {
        bail!("ether report: give at least one run folder");
    }
    let groups = group(&runs);
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    let readme = args.out.join("README.md");
    crate::run_folder::write_atomic(&readme, render(&groups).as_bytes())?;
    crate::run_folder::write_atomic(
        &args.out.join("summary.csv"),
        csv(&runs, &groups).as_bytes(),
    )?;
    figure(&args.out, &groups)?;
    println!(
        "{} runs in {} groups: wrote {}, summary.csv, success.svg, success.png",
        runs.len(),
        groups.len(),
        readme.display()
    );
    Ok(())
}

/// The learning curve of one run folder (training and greedy success
/// ratios against observations, from `metrics.jsonl`) as
/// `learning_curve.svg` and `.png`, with the random floor and the paper's
/// final value for the run's agent as reference lines.
///
/// # Errors
/// An unreadable or malformed `metrics.jsonl`, or a file that cannot be written.
pub fn write_learning_curve(dir: &Path, agent: AgentKind) -> Result<()> {
    let rows = read_jsonl(&dir.join("metrics.jsonl"))?;
    let (mut train, mut eval) = (Vec::new(), Vec::new());
    for v in &rows {
        let step = v["step"].as_f64().unwrap_or(0.0);
        if let Some(s) = v["train/success_ratio"].as_f64() {
            train.push((step, 100.0 * s));
        }
        if let Some(s) = v["eval/success_ratio"].as_f64() {
            eval.push((step, 100.0 * s));
        }
    }
    // HIGhER++'s n and the burn-in pick the paper's row (config.toml as written).
    let cfg: Option<toml::Table> = std::fs::read_to_string(dir.join("config.toml"))
        .ok()
        .and_then(|t| t.parse().ok());
    let get = |sec: &str, k: &str| {
        cfg.as_ref()
            .and_then(|c| c.get(sec))
            .and_then(|s| s.get(k))
            .and_then(|v| v.as_integer())
    };
    let n_neg = get("her", "n_neg").map(|n| n as usize);
    let burn_in = get("r2d2", "burn_in").is_none_or(|b| b != 0);
    let mut refs = vec![RefLine {
        name: format!("random policy {:.1} %", paper::RANDOM_FLOOR),
        y: paper::RANDOM_FLOOR,
        colour: None,
    }];
    if let Some(p) = paper::success(agent.name(), n_neg, burn_in) {
        refs.push(RefLine {
            name: format!(
                "paper {} at {}: {:.2} %",
                agent.name(),
                fmt_tick(paper::PAPER_BUDGET as f64),
                p.mean
            ),
            y: p.mean,
            colour: Some(0),
        });
    }
    let title = format!("{} success ratio", agent.name());
    write_chart(
        &dir.join("learning_curve"),
        &Chart {
            title: &title,
            x_label: "observations",
            y_label: "success ratio (%)",
            series: &[
                Series::new("train (ε-greedy, blocks of episodes)", &train),
                Series::new("greedy eval", &eval),
            ],
            refs: &refs,
        },
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_gzipped_metrics_file_reads_as_the_plain_one() {
        use std::io::Write;
        let dir = std::env::temp_dir().join(format!("ether-report-gz-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let plain = dir.join("metrics.jsonl");
        std::fs::write(&plain, "{\"step\":1,\"x\":0.5}\n\n{\"step\":2}\n").unwrap();
        let want = read_jsonl(&plain).unwrap();
        assert_eq!(want.len(), 2);
        let mut z = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::default());
        z.write_all(&std::fs::read(&plain).unwrap()).unwrap();
        std::fs::write(dir.join("metrics.jsonl.gz"), z.finish().unwrap()).unwrap();
        std::fs::remove_file(&plain).unwrap();
        assert_eq!(read_jsonl(&plain).unwrap(), want);
        std::fs::write(dir.join("metrics.jsonl.gz"), b"not gzip").unwrap();
        let e = format!("{:#}", read_jsonl(&plain).unwrap_err());
        assert!(e.contains("metrics.jsonl.gz is not a readable gzip"), "{e}");
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn mean_band_interpolates_within_each_curve() {
        let a = [(0.0, 0.1), (100.0, 0.3)];
        let b = [(50.0, 0.2), (100.0, 0.2)];
        let (m, band) = mean_band(&[&a, &b]);
        // x = 0: only a (10 %); x = 50: a 20 %, b 20 %; x = 100: 30 and 20.
        assert!((m[0].1 - 10.0).abs() < 1e-9);
        let at = |x: f64| m.iter().find(|p| (p.0 - x).abs() < 1e-9).unwrap().1;
        assert!((at(50.0) - 20.0).abs() < 1e-9);
        assert!((at(100.0) - 25.0).abs() < 1e-9);
        let last = band.last().unwrap();
        assert!((last.1 - 20.0).abs() < 1e-9 && (last.2 - 30.0).abs() < 1e-9);
        assert_eq!(mean_std(&[1.0, 3.0]), (2.0, 2f64.sqrt()));
    }

    #[test]
    fn paper_rows_are_found_by_agent_n_and_burn_in() {
        assert_eq!(
            paper::success("higher++", Some(4), true).unwrap().mean,
            18.10
        );
        assert_eq!(paper::success("higher++", None, false).unwrap().mean, 14.97);
        assert_eq!(paper::success("ether+", None, true).unwrap().mean, 27.16);
        assert!(paper::success("higher", None, true).is_none());
        assert_eq!(paper::alignment("ether+").unwrap().0, 32.75);
    }
}
