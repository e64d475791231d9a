//! `ether sweep` at the smoke size (configs/smoke.toml, about a second a
//! run): the plan's names; `--local` runs every run, skips finished ones,
//! moves a folder without a checkpoint aside and starts it again; SIGTERM
//! stops the children and the sweep names the unfinished runs, and the same
//! command resumes them; the `--slurm` script, run by bash as an array task
//! would run it, starts a run and, once the folder has a checkpoint,
//! resumes it. `tools/slurm-check.sh` runs the script on a real Slurm.

use crate::common::{ether, stderr, TmpDir};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::{Duration, Instant};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn tmp(name: &str) -> TmpDir {
    TmpDir::new("ether-sweep-cli", name)
}

/// `ether sweep <args>` run from the repository, with the smoke config
/// (given relatively, so the run names are the same in every checkout).
fn sweep(args: &[&str], out: &Path) -> Command {
    let mut c = ether();
    c.current_dir(root())
        .arg("sweep")
        .args(args)
        .args(["--config", "configs/smoke.toml", "--out"])
        .arg(out)
        .env("RAYON_NUM_THREADS", "2");
    c
}

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// The smoke config's hash suffix: FNV-1a of `config=configs/smoke.toml`.
const SMOKE: &str = "8c87025f";

fn last_step(dir: &Path) -> u64 {
    let text = std::fs::read_to_string(dir.join("metrics.jsonl")).unwrap_or_default();
    let last = text.lines().last().unwrap_or("{}");
    let v: serde_json::Value = serde_json::from_str(last).unwrap();
    v["step"].as_u64().unwrap_or(0)
}

#[test]
fn dry_run_prints_every_run_with_a_stable_name() {
    let d = tmp("dry");
    let o = sweep(
        &[
            "--dry-run",
            "--agents",
            "r2d2,higher++",
            "--preset",
            "repro",
            "--n-neg",
            "4",
            "--seeds",
            "10,20",
        ],
        &d,
    )
    .output()
    .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let out = stdout(&o);
    for name in [
        format!("r2d2-repro-s10-{SMOKE}"),
        format!("r2d2-repro-s20-{SMOKE}"),
        format!("higher++-n4-repro-s10-{SMOKE}"),
        format!("higher++-n4-repro-s20-{SMOKE}"),
    ] {
        assert!(out.contains(&format!("{name} ")), "{name} missing:\n{out}");
    }
    assert!(out.starts_with("sweep: 4 runs"), "{out}");
    assert!(out.contains("--n-neg 4"), "{out}");
    assert!(!d.exists(), "a dry run writes nothing");
    // a bad key in the plan is refused before anything runs, naming the run and key
    let o = sweep(
        &["--dry-run", "--agents", "r2d2", "--set", "r2d2.batchsize=2"],
        &d,
    )
    .output()
    .unwrap();
    assert!(!o.status.success());
    let err = stderr(&o);
    assert!(
        err.contains("r2d2.batchsize") && err.contains("r2d2.batch_size"),
        "{err}"
    );
}

#[test]
fn local_sweep_runs_skips_finished_and_restarts_a_folder_without_checkpoint() {
    let d = tmp("local");
    let plan = [
        "--local", "--jobs", "2", "--agents", "r2d2", "--preset", "repro",
    ];
    let o = sweep(&[&plan[..], &["--seeds", "10"]].concat(), &d)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let s10 = d.join(format!("r2d2-repro-s10-{SMOKE}"));
    assert_eq!(last_step(&s10), 480);
    let metrics_before = std::fs::read(s10.join("metrics.jsonl")).unwrap();
    // seed 20: a folder a crash left before its first checkpoint
    let s20 = d.join(format!("r2d2-repro-s20-{SMOKE}"));
    std::fs::create_dir_all(&s20).unwrap();
    std::fs::write(s20.join("metrics.jsonl"), "{\"step\":8}\n").unwrap();
    let o = sweep(&[&plan[..], &["--seeds", "10,20,30"]].concat(), &d)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let out = stdout(&o);
    assert!(out.contains("skipped: already finished"), "{out}");
    assert_eq!(
        std::fs::read(s10.join("metrics.jsonl")).unwrap(),
        metrics_before
    );
    let aside = d.join(format!("r2d2-repro-s20-{SMOKE}.partial-1"));
    assert_eq!(
        std::fs::read_to_string(aside.join("metrics.jsonl")).unwrap(),
        "{\"step\":8}\n",
        "the partial folder is kept"
    );
    for seed in [10, 20, 30] {
        let name = format!("r2d2-repro-s{seed}-{SMOKE}");
        assert_eq!(last_step(&d.join(&name)), 480, "{name}");
        assert!(
            out.lines()
                .any(|l| l.starts_with(&name) && l.contains("finished")),
            "no summary line for {name}:\n{out}"
        );
        assert!(d.join(format!("logs/{name}.log")).is_file());
    }
    // threads split between the jobs
    let log = std::fs::read_to_string(d.join(format!("logs/r2d2-repro-s30-{SMOKE}.log"))).unwrap();
    assert!(log.contains("RAYON_NUM_THREADS=1 "), "{log}");
}

#[test]
fn a_folder_another_process_writes_is_left_alone() {
    let d = tmp("busy");
    let dir = d.join(format!("r2d2-repro-s40-{SMOKE}"));
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join("metrics.jsonl"), "{\"step\":8}\n").unwrap();
    let held = ether::run_folder::lock_folder(&dir).unwrap();
    let plan = [
        "--local", "--agents", "r2d2", "--preset", "repro", "--seeds", "40",
    ];
    let o = sweep(&plan, &d).output().unwrap();
    assert!(!o.status.success(), "an untouched run is unfinished");
    let out = stdout(&o);
    assert!(out.contains("skipped: in use by pid"), "{out}");
    assert!(stderr(&o).contains("runs unfinished"), "{}", stderr(&o));
    assert_eq!(
        std::fs::read_to_string(dir.join("metrics.jsonl")).unwrap(),
        "{\"step\":8}\n",
        "neither moved aside nor restarted"
    );
    assert!(!d.join(format!("r2d2-repro-s40-{SMOKE}.partial-1")).exists());
    drop(held);
}

#[test]
fn sigterm_stops_the_runs_names_them_and_the_same_command_resumes() {
    let d = tmp("signal");
    let args = [
        "--local", "--jobs", "2", "--agents", "r2d2", "--preset", "repro", "--seeds", "10,20",
        "--budget", "4800",
    ];
    let child = sweep(&args, &d)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let dirs: Vec<PathBuf> = [10, 20]
        .iter()
        .map(|s| d.join(format!("r2d2-repro-s{s}-{SMOKE}")))
        .collect();
    let t0 = Instant::now();
    while !dirs
        .iter()
        .all(|p| p.join("checkpoint/state.json").exists())
        && t0.elapsed() < Duration::from_secs(120)
    {
        std::thread::sleep(Duration::from_millis(20));
    }
    // SAFETY: kill(2) on our own child.
    unsafe {
        libc::kill(child.id() as libc::pid_t, libc::SIGTERM);
    }
    let o = child.wait_with_output().unwrap();
    let err = stderr(&o);
    let stopped: Vec<&PathBuf> = dirs.iter().filter(|p| last_step(p) < 4800).collect();
    assert!(
        !stopped.is_empty(),
        "both runs finished before the signal; raise the budget\n{err}"
    );
    assert!(!o.status.success(), "an interrupted sweep fails");
    for p in &stopped {
        let name = p.file_name().unwrap().to_string_lossy();
        assert!(err.contains("unfinished") && err.contains(&*name), "{err}");
    }
    // the children are gone: their logs end with the signal, no process
    // writes on (a second look at the metrics finds the same length)
    let lens: Vec<u64> = dirs
        .iter()
        .map(|p| std::fs::metadata(p.join("metrics.jsonl")).unwrap().len())
        .collect();
    std::thread::sleep(Duration::from_millis(500));
    for (p, l) in dirs.iter().zip(&lens) {
        assert_eq!(
            std::fs::metadata(p.join("metrics.jsonl")).unwrap().len(),
            *l
        );
    }
    let o = sweep(&args, &d).output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    for p in &dirs {
        assert_eq!(last_step(p), 4800);
    }
    let log = std::fs::read_to_string(d.join(format!(
        "logs/{}.log",
        stopped[0].file_name().unwrap().to_string_lossy()
    )))
    .unwrap();
    assert!(log.contains("ether train --resume "), "{log}");
}

#[test]
fn slurm_script_starts_then_resumes_its_run_folder() {
    let d = tmp("slurm");
    let o = sweep(
        &[
            "--slurm",
            "--agents",
            "r2d2",
            "--preset",
            "repro",
            "--seeds",
            "10",
            "--budget",
            "240",
            "--cpus",
            "2",
            "--partition",
            "short",
            "--time",
            "01:00:00",
        ],
        &d,
    )
    .output()
    .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let script = d.join("slurm/sweep.sbatch");
    assert!(
        stdout(&o).contains(&format!("sbatch {}", script.display())),
        "{}",
        stdout(&o)
    );
    let text = std::fs::read_to_string(&script).unwrap();
    for line in [
        "#SBATCH --array=0-0",
        "#SBATCH --requeue",
        "#SBATCH --signal=B:TERM@120",
        "#SBATCH --cpus-per-task=2",
        "#SBATCH --partition=short",
        "#SBATCH --time=01:00:00",
    ] {
        assert!(text.lines().any(|l| l == line), "{line} missing:\n{text}");
    }
    let name = format!("r2d2-repro-s10-{SMOKE}");
    let task = || {
        Command::new("bash")
            .arg(&script)
            .current_dir(root())
            .env("SLURM_ARRAY_TASK_ID", "0")
            .env("SLURM_ARRAY_JOB_ID", "1")
            .env("SLURM_CPUS_PER_TASK", "2")
            .output()
            .unwrap()
    };
    let o = task();
    assert!(o.status.success(), "{}", stderr(&o));
    let run = d.join(&name);
    assert_eq!(last_step(&run), 240);
    // the same task again (a requeue) with a larger budget in its plan
    // line resumes the folder instead of starting a new one
    let plan = d.join("slurm/plan.tsv");
    let tsv = std::fs::read_to_string(&plan).unwrap();
    std::fs::write(&plan, tsv.replace("--budget 240", "--budget 480")).unwrap();
    let o = task();
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(last_step(&run), 480);
    let log = std::fs::read_to_string(d.join(format!("logs/{name}.log"))).unwrap();
    assert!(log.contains("sweep: ether train --agent r2d2"), "{log}");
    assert!(log.contains("sweep: ether train --resume"), "{log}");
    // once finished, a plan written again leaves the run out
    let o = sweep(
        &[
            "--slurm", "--agents", "r2d2", "--preset", "repro", "--seeds", "10", "--budget", "480",
        ],
        &d,
    )
    .output()
    .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(stdout(&o).contains("nothing to submit"), "{}", stdout(&o));
}

#[test]
fn config_list_shows_every_section_and_known_keys_with_meaning() {
    let o = ether().args(["config", "--list"]).output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let out = stdout(&o);
    for s in [
        "[env]",
        "[r2d2]",
        "[net]",
        "[feedback]",
        "[log]",
        "[rg]",
        "[her]",
    ] {
        assert!(out.lines().any(|l| l.starts_with(s)), "{s} missing");
    }
    let line = out
        .lines()
        .find(|l| l.starts_with("r2d2.batch_size = 64 "))
        .unwrap_or_else(|| panic!("no r2d2.batch_size line:\n{out}"));
    assert!(line.contains("Sequences per learner update"), "{line}");
    // with an agent and preset, that preset's values
    let o = ether()
        .args(["config", "--list", "--agent", "ether+", "--preset", "repro"])
        .output()
        .unwrap();
    assert!(stdout(&o).contains("rg.cooccurrence = \"positives_only\""));
}

#[test]
fn agent_and_preset_values_are_listed_and_checked_by_clap() {
    let o = ether().args(["train", "--help"]).output().unwrap();
    let help = stdout(&o);
    for v in ["r2d2", "higher++", "ether+", "paper", "repro"] {
        assert!(help.contains(&format!("- {v}:")), "{v} missing:\n{help}");
    }
    assert!(help.contains("bare `ether`"), "{help}");
    let o = ether()
        .args(["train", "--agent", "ether++"])
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(stderr(&o).contains("possible values"), "{}", stderr(&o));
    let o = ether()
        .args(["train", "--set", "r2d2.batch_size=abc"])
        .output()
        .unwrap();
    let err = stderr(&o);
    assert!(
        err.contains("`r2d2.batch_size`") && err.contains("expected usize"),
        "{err}"
    );
}
