//! Helpers shared by the CLI integration tests (`use crate::common::...`).

use std::ffi::OsStr;
use std::ops::Deref;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// A fresh path `<tmp>/<prefix>-<pid>/<name>` (emptied first) that is deleted
/// again when dropped (a folder or a file): the smoke runs write checkpoints with replay buffers
/// (hundreds of MB per test file), which must not pile up in /tmp over runs.
/// Derefs to `Path`, so it goes wherever a path does.
pub struct TmpDir(PathBuf);

impl TmpDir {
    pub fn new(prefix: &str, name: &str) -> Self {
        let base = std::env::temp_dir().join(format!("{prefix}-{}", std::process::id()));
        std::fs::create_dir_all(&base).expect("temp dir");
        let p = base.join(name);
        let _ = std::fs::remove_dir_all(&p);
        TmpDir(p)
    }
}

impl Drop for TmpDir {
    fn drop(&mut self) {
        if self.0.is_dir() {
            let _ = std::fs::remove_dir_all(&self.0);
        } else {
            let _ = std::fs::remove_file(&self.0);
        }
        // The per-process parent goes too once its last child is gone.
        if let Some(base) = self.0.parent() {
            let _ = std::fs::remove_dir(base);
        }
    }
}

impl Deref for TmpDir {
    type Target = Path;
    fn deref(&self) -> &Path {
        &self.0
    }
}

impl AsRef<Path> for TmpDir {
    fn as_ref(&self) -> &Path {
        &self.0
    }
}

impl AsRef<OsStr> for TmpDir {
    fn as_ref(&self) -> &OsStr {
        self.0.as_os_str()
    }
}

/// The `ether` binary of this package.
pub fn ether() -> Command {
    Command::new(env!("CARGO_BIN_EXE_ether"))
}

/// `ether train --agent <agent> --quiet --config configs/smoke.toml --out
/// <out> <extra>...`, run to completion.
pub fn smoke_train(agent: &str, out: &Path, extra: &[&str]) -> Output {
    let cfg = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("configs/smoke.toml");
    ether()
        .args(["train", "--agent", agent, "--quiet", "--config"])
        .arg(cfg)
        .arg("--out")
        .arg(out)
        .args(extra)
        .output()
        .expect("runs")
}

/// `ether train --quiet <extra>... --resume <out>`, run to completion.
pub fn resume_train(out: &Path, extra: &[&str]) -> Output {
    ether()
        .args(["train", "--quiet"])
        .args(extra)
        .arg("--resume")
        .arg(out)
        .output()
        .expect("runs")
}

/// A finished command's stderr as text.
pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// Runs `ether train --agent <agent> --quiet --budget <budget> --config <cfg>
/// --out <out>`, waits (at most `wait_s` seconds) for its first checkpoint,
/// SIGKILLs it `delay_ms` later and, unless it had already finished, resumes
/// it with `ether train --resume <out>` (which must succeed). Returns whether
/// the run finished before the kill.
pub fn kill_after_first_checkpoint_and_resume(
    agent: &str,
    budget: u32,
    cfg: &Path,
    out: &Path,
    delay_ms: u64,
    wait_s: u64,
) -> bool {
    let mut child = ether()
        .args(["train", "--agent", agent, "--quiet", "--budget"])
        .arg(budget.to_string())
        .arg("--config")
        .arg(cfg)
        .arg("--out")
        .arg(out)
        .spawn()
        .expect("ether starts");
    let state = out.join("checkpoint/state.json");
    let t0 = std::time::Instant::now();
    while !state.exists() && t0.elapsed().as_secs() < wait_s {
        std::thread::sleep(std::time::Duration::from_millis(1));
    }
    std::thread::sleep(std::time::Duration::from_millis(delay_ms));
    child.kill().expect("kill");
    let finished = child.wait().expect("wait").success();
    eprintln!("{agent}: SIGKILL {delay_ms} ms after the first checkpoint; finished before the kill: {finished}");
    // The curve so far is written (whole) before each checkpoint.
    let svg = std::fs::read_to_string(out.join("learning_curve.svg"))
        .expect("learning_curve.svg written before the first checkpoint");
    assert!(
        svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>"),
        "{agent}: learning_curve.svg is not a whole SVG: {svg}"
    );
    if !finished {
        let o = resume_train(out, &[]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    }
    finished
}
