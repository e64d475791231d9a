//! Runs that lose nothing (issue 28 part 1), at the smoke size: SIGTERM and
//! SIGINT stop a run at the end of its step with a checkpoint, exit 0 and
//! print the `--resume` command, and the resumed run writes the same
//! metrics.jsonl as an uninterrupted one; a second signal exits at once;
//! checkpoints by the clock change nothing the run computes; a finished run
//! is extended with `--resume DIR --set budget_obs=N`, and only budget and
//! logging keys may change on a resume; summary.json says where a run stands.

use crate::common::{ether, resume_train, smoke_train, stderr, TmpDir};
use std::path::{Path, PathBuf};
use std::process::{Child, Output};
use std::time::{Duration, Instant};

fn tmp(name: &str) -> TmpDir {
    TmpDir::new("ether-train-stop", name)
}

fn smoke_cfg() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("configs/smoke.toml")
}

fn metrics(dir: &Path) -> String {
    std::fs::read_to_string(dir.join("metrics.jsonl")).expect("metrics.jsonl")
}

fn summary(dir: &Path) -> serde_json::Value {
    let p = dir.join("summary.json");
    let t = std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    serde_json::from_str(&t).expect("summary.json is JSON")
}

/// A smoke run of `budget` observations, started in the background.
fn spawn(agent: &str, out: &Path, budget: u32) -> Child {
    ether()
        .args(["train", "--agent", agent, "--quiet", "--budget"])
        .arg(budget.to_string())
        .arg("--config")
        .arg(smoke_cfg())
        .arg("--out")
        .arg(out)
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("ether starts")
}

fn wait_for(path: &Path, secs: u64) {
    let t0 = Instant::now();
    while !path.exists() {
        assert!(
            t0.elapsed().as_secs() < secs,
            "{} did not appear within {secs} s",
            path.display()
        );
        std::thread::sleep(Duration::from_millis(1));
    }
}

fn send(child: &Child, sig: &str) {
    let ok = std::process::Command::new("kill")
        .arg(format!("-{sig}"))
        .arg(child.id().to_string())
        .status()
        .expect("kill runs");
    assert!(ok.success(), "kill -{sig} {}", child.id());
}

/// Wait until signal `sig` is no longer pending for `child` (neither in the
/// process-wide nor in any thread's pending set of `/proc/PID/task/*/status`).
fn wait_delivered(child: &Child, sig: u32) {
    let bit = 1u64 << (sig - 1);
    let t0 = Instant::now();
    let pending = || -> bool {
        let Ok(tasks) = std::fs::read_dir(format!("/proc/{}/task", child.id())) else {
            return false; // already gone
        };
        tasks.flatten().any(|t| {
            let s = std::fs::read_to_string(t.path().join("status")).unwrap_or_default();
            s.lines()
                .filter(|l| l.starts_with("SigPnd:") || l.starts_with("ShdPnd:"))
                .any(|l| {
                    let hex = l.split_whitespace().nth(1).unwrap_or("0");
                    u64::from_str_radix(hex, 16).unwrap_or(0) & bit != 0
                })
        })
    };
    while pending() {
        assert!(
            t0.elapsed().as_secs() < 60,
            "signal {sig} still pending after 60 s"
        );
        std::thread::sleep(Duration::from_millis(1));
    }
}

const LONG: u32 = 4800;

/// An uninterrupted run of `LONG` observations.
fn reference(agent: &str, name: &str) -> String {
    let r = tmp(name);
    let o = smoke_train(agent, &r, &["--budget", &LONG.to_string()]);
    assert!(o.status.success(), "{}", stderr(&o));
    metrics(&r)
}

fn stop_then_resume(agent: &str, sig: &str) {
    let want = reference(agent, &format!("{agent}-{sig}-reference"));
    let a = tmp(&format!("{agent}-{sig}"));
    let child = spawn(agent, &a, LONG);
    // After the first checkpoint, so the run is well under way.
    wait_for(&a.join("checkpoint/state.json"), 120);
    send(&child, sig);
    let o: Output = child.wait_with_output().expect("wait");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{agent}: {sig} must exit 0: {err}");
    let line = err
        .lines()
        .find(|l| l.starts_with(&format!("SIG{sig}: stopped at ")))
        .unwrap_or_else(|| panic!("{agent}: no stop line in {err:?}"));
    assert!(
        line.contains(&format!("train --resume {}", a.display())),
        "{line}"
    );
    let s = summary(&a);
    let stopped_at = s["observations"].as_u64().unwrap();
    assert!(
        s["finished"] == false && stopped_at < LONG as u64,
        "{agent}: the run finished before the {sig}: the test proved nothing ({s})"
    );
    assert!(
        line.contains(&format!("stopped at {stopped_at} of {LONG}")),
        "{line}"
    );
    let o = resume_train(&a, &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(
        metrics(&a),
        want,
        "{agent}: {sig} + --resume differs from the uninterrupted run"
    );
    let s = summary(&a);
    assert_eq!(s["finished"], true, "{s}");
    assert!(s["observations"].as_u64().unwrap() >= LONG as u64);
}

#[test]
fn sigterm_then_resume_matches_the_uninterrupted_run() {
    stop_then_resume("r2d2", "TERM");
}

#[test]
fn sigint_then_resume_matches_the_uninterrupted_run_for_ether_plus() {
    stop_then_resume("ether+", "INT");
}

#[test]
fn a_second_signal_exits_at_once() {
    let a = tmp("twice");
    let child = spawn("r2d2", &a, 48_000);
    wait_for(&a.join("checkpoint/state.json"), 120);
    send(&child, "TERM");
    // Linux keeps one pending instance of a signal: a second TERM sent
    // before the first is delivered merges with it (a loaded machine may not
    // run the child in between). Wait until the first has left the pending
    // sets, then send the second.
    wait_delivered(&child, 15);
    send(&child, "TERM");
    let o = child.wait_with_output().expect("wait");
    assert_eq!(
        o.status.code(),
        Some(130),
        "two signals must exit at once with 130: {}",
        String::from_utf8_lossy(&o.stderr)
    );
}

#[test]
fn checkpoints_by_the_clock_change_nothing() {
    let want = {
        let r = tmp("clock-off");
        let o = smoke_train(
            "r2d2",
            &r,
            &["--budget", "2400", "--set", "log.checkpoint_every_min=0"],
        );
        assert!(o.status.success(), "{}", stderr(&o));
        metrics(&r)
    };
    let a = tmp("clock-on");
    // Every 3 ms, and none by observations: dozens of extra checkpoints.
    let o = smoke_train(
        "r2d2",
        &a,
        &[
            "--budget",
            "2400",
            "--set",
            "log.checkpoint_every_min=0.00005",
            "--set",
            "log.checkpoint_every_obs=0",
        ],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(metrics(&a), want);
    let st: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(a.join("checkpoint/state.json")).unwrap())
            .unwrap();
    let n = st["checkpoints"].as_u64().unwrap();
    assert!(n >= 3, "only {n} checkpoints: the clock wrote none");
}

#[test]
fn a_finished_run_is_extended_in_its_own_folder() {
    let want = {
        let r = tmp("extend-reference");
        assert!(smoke_train("r2d2", &r, &["--budget", "720"])
            .status
            .success());
        metrics(&r)
    };
    let a = tmp("extend");
    assert!(smoke_train("r2d2", &a, &["--budget", "480"])
        .status
        .success());
    assert_eq!(summary(&a)["finished"], true);
    let o = resume_train(&a, &["--set", "budget_obs=720"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(metrics(&a), want);
    let cfg = std::fs::read_to_string(a.join("config.toml")).unwrap();
    assert!(cfg.starts_with("# git commit "), "{cfg}");
    assert!(cfg.contains("budget_obs = 720"), "{cfg}");
    // While another process holds the folder, a resume touches nothing.
    {
        let _held = ether::run_folder::lock_folder(&a).unwrap();
        let o = resume_train(&a, &["--set", "budget_obs=960"]);
        assert!(!o.status.success());
        assert!(
            stderr(&o).contains("is in use by another ether process")
                && stderr(&o).contains(&format!("pid {}", std::process::id())),
            "{}",
            stderr(&o)
        );
        assert_eq!(std::fs::read_to_string(a.join("config.toml")).unwrap(), cfg);
        assert_eq!(metrics(&a), want);
    }
    // A plain --resume now knows the new budget: nothing is left to do.
    let o = resume_train(&a, &[]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("already used its budget of 720"),
        "{}",
        stderr(&o)
    );
    let o = resume_train(&a, &["--set", "r2d2.batch_size=8"]);
    assert!(!o.status.success());
    let e = stderr(&o);
    assert!(
        e.contains("--set r2d2.batch_size=8") && e.contains("budget_obs and log.*"),
        "{e}"
    );
}

#[test]
fn summary_says_what_the_run_is_and_where_it_stands() {
    let a = tmp("summary");
    let o = smoke_train(
        "higher++",
        &a,
        &["--n-neg", "2", "--set", "r2d2.batch_size=4"],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let s = summary(&a);
    assert_eq!(s["schema"], 1);
    assert_eq!(s["name"], "summary");
    assert_eq!(s["agent"], "higher++");
    assert_eq!(s["preset"], "paper");
    assert_eq!(s["n_neg"], 2);
    assert_eq!(s["finished"], true);
    let ov: Vec<&str> = s["overrides"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap())
        .collect();
    assert_eq!(ov.len(), 2, "{ov:?}");
    assert!(
        ov[0].starts_with("config=") && ov[0].ends_with("smoke.toml"),
        "{ov:?}"
    );
    assert_eq!(ov[1], "r2d2.batch_size=4");
    assert!(s["observations"].as_u64().unwrap() >= s["budget_obs"].as_u64().unwrap());
    assert!(s["updates"].as_u64().unwrap() > 0);
    let w = &s["wall_seconds"];
    let total = w["total"].as_f64().unwrap();
    let parts: f64 = ["learner", "acting", "supervised", "rg"]
        .iter()
        .map(|k| w[*k].as_f64().unwrap())
        .sum();
    assert!(
        total > 0.0 && (parts - total).abs() < 1e-6 * total.max(1.0),
        "{w}"
    );
    assert!(w["supervised"].as_f64().unwrap() > 0.0, "{w}");
    // The figures are those of metrics.jsonl's last rows.
    let rows: Vec<serde_json::Value> = metrics(&a)
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let last_train = rows
        .iter()
        .rev()
        .find(|r| r.get("train/success_ratio").is_some())
        .unwrap();
    assert_eq!(
        s["last_block"]["success"],
        last_train["train/success_ratio"]
    );
    assert_eq!(s["last_block"]["observations"], last_train["step"]);
    let last_eval = rows
        .iter()
        .rev()
        .find(|r| r.get("eval/success_ratio").is_some())
        .unwrap();
    assert_eq!(s["final_eval"]["success"], last_eval["eval/success_ratio"]);
    assert!(s["hindsight"]["relabelled_frac"].is_number(), "{s}");
    assert!(s["hindsight"]["gate_open_frac"].is_number(), "{s}");
    assert!(s["cpu"].as_str().is_some_and(|c| !c.is_empty()));
    let r = tmp("summary-r2d2");
    assert!(smoke_train("r2d2", &r, &[]).status.success());
    let s = summary(&r);
    assert!(s["hindsight"].is_null() && s["n_neg"].is_null(), "{s}");
}
