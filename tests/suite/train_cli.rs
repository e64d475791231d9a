//! `ether train --agent r2d2` at the smoke size (configs/smoke.toml, under a
//! second each): a run writes its config, metrics, TensorBoard file,
//! checkpoint and learning curve; the same seed gives a byte-identical
//! metrics.jsonl; `--resume` continues a finished run with a larger budget,
//! and a run killed with SIGKILL after its first checkpoint and resumed ends
//! with the same metrics.jsonl as an uninterrupted one;
//! bad input fails with a message naming the problem and overwrites nothing.

use crate::common::{
    assert_same_checkpoint, ether, kill_after_first_checkpoint_and_resume, resume_train,
    smoke_train, stderr, TmpDir,
};
use std::path::{Path, PathBuf};
use std::process::Output;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn tmp(name: &str) -> TmpDir {
    TmpDir::new("ether-train-cli", name)
}

fn smoke(out: &Path, extra: &[&str]) -> Output {
    smoke_train("r2d2", out, extra)
}

/// The run folder names the commit the binary was built from, also when the
/// binary is started from a folder outside the repository.
#[test]
fn config_names_the_binarys_commit_from_any_folder() {
    let head = std::process::Command::new("git")
        .args(["rev-parse", "HEAD"])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .expect("git runs");
    assert!(head.status.success(), "the tests run from a git checkout");
    let head = String::from_utf8_lossy(&head.stdout).trim().to_string();
    let cwd = tmp("cwd");
    std::fs::create_dir_all(&cwd).unwrap();
    let cfg = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("configs/smoke.toml");
    let o = ether()
        .current_dir(&cwd)
        .args([
            "train", "--agent", "r2d2", "--quiet", "--out", "run", "--config",
        ])
        .arg(cfg)
        .output()
        .expect("runs");
    assert!(o.status.success(), "{}", stderr(&o));
    let text = std::fs::read_to_string(cwd.join("run/config.toml")).unwrap();
    let first = text.lines().next().unwrap_or_default();
    assert!(
        first == format!("# git commit {head}") || first == format!("# git commit {head}-dirty"),
        "{first:?} does not name HEAD {head}"
    );
}

/// Resuming with a binary of another commit than the run's says so.
#[test]
fn resume_warns_when_the_commit_differs() {
    let d = tmp("commit");
    let o = smoke(&d, &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    let cp = d.join("config.toml");
    let text = std::fs::read_to_string(&cp).unwrap();
    let body = text.split_once('\n').unwrap().1;
    std::fs::write(&cp, format!("# git commit 0123abc\n{body}")).unwrap();
    let o = resume_train(&d, &["--budget", "720"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let err = stderr(&o);
    assert!(
        err.contains("warning: resuming a run started by commit 0123abc with a binary built from"),
        "{err}"
    );
}

#[test]
fn smoke_run_writes_the_run_folder_and_is_reproducible() {
    let a = tmp("a");
    let tb = ["--set", "log.tensorboard=true"];
    let o = smoke(&a, &tb);
    assert!(o.status.success(), "{}", stderr(&o));
    for f in [
        "config.toml",
        "metrics.jsonl",
        "timing.jsonl",
        "learning_curve.svg",
        "checkpoint/online.safetensors",
        "checkpoint/target.safetensors",
        "checkpoint/state.json",
    ] {
        assert!(a.join(f).exists(), "{f} missing");
    }
    let metrics = std::fs::read_to_string(a.join("metrics.jsonl")).unwrap();
    assert!(metrics.contains("train/success_ratio"), "{metrics}");
    assert!(
        metrics.contains("train/td_loss"),
        "no learner updates: {metrics}"
    );
    assert!(metrics.contains("eval/success_ratio"), "{metrics}");
    assert!(std::fs::read_dir(&a).unwrap().any(|e| e
        .unwrap()
        .file_name()
        .to_string_lossy()
        .starts_with("events.out.tfevents")));
    let cfg = std::fs::read_to_string(a.join("config.toml")).unwrap();
    assert!(cfg.starts_with("# git commit "), "{cfg}");
    if cfg!(target_os = "linux") {
        let timing = std::fs::read_to_string(a.join("timing.jsonl")).unwrap();
        assert!(timing.contains("\"time/rss_mib\":"), "{timing}");
    }

    let b = tmp("b");
    let o = smoke(&b, &tb);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(
        metrics,
        std::fs::read_to_string(b.join("metrics.jsonl")).unwrap(),
        "same seed, different metrics"
    );
    let c = tmp("c");
    let o = smoke(&c, &["--seed", "2"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_ne!(
        metrics,
        std::fs::read_to_string(c.join("metrics.jsonl")).unwrap()
    );
}

#[test]
fn resume_continues_from_the_checkpoint() {
    let a = tmp("resume");
    let o = smoke(&a, &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    let before = std::fs::read_to_string(a.join("metrics.jsonl")).unwrap();
    let o = resume_train(&a, &["--budget", "720"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let after = std::fs::read_to_string(a.join("metrics.jsonl")).unwrap();
    assert!(after.starts_with(&before) && after.len() > before.len());
    let state = std::fs::read_to_string(a.join("checkpoint/state.json")).unwrap();
    assert!(state.contains("\"observations\": 720"), "{state}");
    // The budget is used up: resuming again is refused.
    let o = ether()
        .args(["train", "--resume"])
        .arg(&a)
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("already used its budget"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn bad_input_names_the_problem_and_overwrites_nothing() {
    let fail = |args: &[&str], out: &Path, want: &str| {
        let o = smoke(out, args);
        assert!(!o.status.success(), "{args:?} succeeded");
        assert!(stderr(&o).contains(want), "{args:?}: {}", stderr(&o));
    };
    let d = tmp("bad");
    fail(
        &["--set", "r2d2.batchsize=3"],
        &d,
        "unknown config key `r2d2.batchsize`",
    );
    fail(
        &["--set", "r2d2.batch_size=0"],
        &d,
        "r2d2.batch_size must be > 0",
    );
    fail(&["--budget", "0"], &d, "budget_obs must be > 0");
    fail(&["--set", "r2d2.burn_in=6"], &d, "burn_in");
    fail(&["--set", "r2d2.n_step=4"], &d, "n_step");
    assert!(!d.exists(), "a failed run created its folder");

    // An existing output folder is refused and left untouched.
    std::fs::create_dir_all(&d).unwrap();
    std::fs::write(d.join("keep.txt"), "x").unwrap();
    fail(&[], &d, "already exists");
    assert_eq!(std::fs::read_dir(&d).unwrap().count(), 1);

    // A corrupt checkpoint is named, and nothing is written.
    let r = tmp("corrupt");
    assert!(smoke(&r, &[]).status.success());
    let ck = r.join("checkpoint/online.safetensors");
    std::fs::write(&ck, b"not a safetensors file").unwrap();
    let metrics = std::fs::read_to_string(r.join("metrics.jsonl")).unwrap();
    let o = ether()
        .args(["train", "--budget", "960", "--resume"])
        .arg(&r)
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(stderr(&o).contains("online"), "{}", stderr(&o));
    assert_eq!(
        metrics,
        std::fs::read_to_string(r.join("metrics.jsonl")).unwrap()
    );
    let o = ether()
        .args(["train", "--resume"])
        .arg(tmp("missing"))
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(stderr(&o).contains("config.toml"), "{}", stderr(&o));
}

/// The uninterrupted smoke run (budget 720): its folder and metrics.
fn reference_run(name: &str) -> (TmpDir, String) {
    let r = tmp(name);
    let o = smoke(&r, &["--budget", "720"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let m = std::fs::read_to_string(r.join("metrics.jsonl")).unwrap();
    (r, m)
}

#[test]
fn resume_is_exact() {
    let (r, want) = reference_run("reference-exact");
    // Stop at a checkpoint (budget 480), continue to 720.
    let a = tmp("exact");
    assert!(smoke(&a, &["--budget", "480"]).status.success());
    let o = resume_train(&a, &["--budget", "720"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let got = std::fs::read_to_string(a.join("metrics.jsonl")).unwrap();
    // The short run's final eval at 480 is also the long run's eval at 480.
    assert_eq!(got, want, "resumed run differs from the uninterrupted one");
    // And the final state: online and target weights, Adam, replay, RNGs.
    assert_same_checkpoint(&r, &a, "r2d2 resumed at 480");
}

#[test]
fn sigkill_then_resume_matches_the_uninterrupted_run() {
    let (r, want) = reference_run("reference-kill");
    let mut interrupted = 0;
    for (k, delay_ms) in [0u64, 7, 23].into_iter().enumerate() {
        let a = tmp(&format!("killed{k}"));
        let cfg = root().join("configs/smoke.toml");
        let finished = kill_after_first_checkpoint_and_resume("r2d2", 720, &cfg, &a, delay_ms, 60);
        interrupted += usize::from(!finished);
        let got = std::fs::read_to_string(a.join("metrics.jsonl")).unwrap();
        assert_eq!(
            got, want,
            "kill after {delay_ms} ms (finished before the kill: {finished})"
        );
        assert_same_checkpoint(&r, &a, &format!("r2d2 killed after {delay_ms} ms"));
    }
    assert!(
        interrupted > 0,
        "every run finished before its kill: the test proved nothing"
    );
}

/// The kernel policy: printed at start, written as kernels.json (the
/// `--kernels` override recorded in config.toml too), a resume on other
/// kernels warns while one on the same does not, and a bad policy is an
/// error naming the token and the valid values.
#[test]
fn kernels_are_printed_recorded_and_checked_on_resume() {
    let a = tmp("kernels");
    let o = smoke(&a, &["--kernels", "gemm=faer,conv=im2col"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let want = tensor::KernelPolicy::parse("gemm=faer,conv=im2col").unwrap();
    assert!(
        stderr(&o).contains(&format!("kernels: {want}")),
        "{}",
        stderr(&o)
    );
    let text = std::fs::read_to_string(a.join("kernels.json")).unwrap();
    let recorded: tensor::KernelPolicy = serde_json::from_str(&text).unwrap();
    assert_eq!(recorded, want);
    let cfg = std::fs::read_to_string(a.join("config.toml")).unwrap();
    assert!(cfg.contains("kernels = \"gemm=faer,conv=im2col\""), "{cfg}");
    // Same kernels (from the recorded config): no warning.
    let o = resume_train(&a, &["--budget", "600"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(!stderr(&o).contains("other kernels"), "{}", stderr(&o));
    // Other kernels: a warning naming both.
    let o = resume_train(&a, &["--budget", "720", "--kernels", "auto"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let e = stderr(&o);
    assert!(
        e.contains("other kernels") && e.contains("gemm=faer") && e.contains("not bit-identical"),
        "{e}"
    );
    let b = tmp("kernels-bad");
    let o = smoke(&b, &["--kernels", "gemm=blas"]);
    assert!(!o.status.success());
    let e = stderr(&o);
    assert!(
        e.contains("gemm=blas") && e.contains("faer, avx2, avx512"),
        "{e}"
    );
    assert!(!b.exists(), "a bad policy leaves no run folder");
}
