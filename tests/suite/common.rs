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

/// The files of `<dir>/checkpoint/`, sorted.
fn checkpoint_files(dir: &Path) -> Vec<String> {
    let ck = dir.join("checkpoint");
    let mut names: Vec<String> = std::fs::read_dir(&ck)
        .unwrap_or_else(|e| panic!("cannot list {}: {e}", ck.display()))
        .map(|e| {
            e.expect("dir entry")
                .file_name()
                .to_string_lossy()
                .into_owned()
        })
        .collect();
    names.sort();
    names
}

/// Asserts that two run folders hold the same checkpoint, bit for bit: the
/// same files; in every `.safetensors` file (weights, Adam moments and step,
/// the generator's) the same tensor names, dtypes, shapes and bytes and the
/// same metadata (compared parsed: the header's key order differs from
/// process to process); every other file (replay snapshot, hindsight
/// buffers, RNG and loop state) byte for byte. Panics naming the first
/// file and tensor that differ.
#[track_caller]
pub fn assert_same_checkpoint(a: &Path, b: &Path, what: &str) {
    let names = checkpoint_files(a);
    assert_eq!(
        names,
        checkpoint_files(b),
        "{what}: checkpoint files differ"
    );
    assert!(
        names.iter().any(|n| n.ends_with(".safetensors")),
        "{what}: no weights in {}: {names:?}",
        a.display()
    );
    let mut tensors = 0;
    for n in &names {
        let read = |d: &Path| std::fs::read(d.join("checkpoint").join(n)).expect("checkpoint file");
        let (fa, fb) = (read(a), read(b));
        if n == "state.json" {
            // Everything but the wall clock (seconds by phase, which no two
            // runs share) must be the same.
            let parse = |t: &[u8]| {
                let mut v: serde_json::Value =
                    serde_json::from_slice(t).expect("state.json is JSON");
                let wall = v.as_object_mut().and_then(|o| o.remove("wall"));
                assert!(wall.is_some(), "{what}: state.json has no wall times");
                v
            };
            assert!(
                parse(&fa) == parse(&fb),
                "{what}: checkpoint/state.json differs (beyond its wall times)"
            );
            continue;
        }
        if !n.ends_with(".safetensors") {
            assert!(
                fa == fb,
                "{what}: checkpoint/{n} differs ({} vs {} bytes)",
                fa.len(),
                fb.len()
            );
            continue;
        }
        let (sa, sb) = (
            safetensors::SafeTensors::deserialize(&fa).expect("safetensors"),
            safetensors::SafeTensors::deserialize(&fb).expect("safetensors"),
        );
        let (ma, mb) = (
            safetensors::SafeTensors::read_metadata(&fa)
                .expect("header")
                .1,
            safetensors::SafeTensors::read_metadata(&fb)
                .expect("header")
                .1,
        );
        assert_eq!(
            ma.metadata(),
            mb.metadata(),
            "{what}: checkpoint/{n} metadata"
        );
        let mut ka: Vec<String> = sa.names().into_iter().cloned().collect();
        let mut kb: Vec<String> = sb.names().into_iter().cloned().collect();
        ka.sort();
        kb.sort();
        assert_eq!(ka, kb, "{what}: checkpoint/{n} holds other tensors");
        for k in &ka {
            let (ta, tb) = (sa.tensor(k).expect("tensor"), sb.tensor(k).expect("tensor"));
            assert_eq!(
                (ta.dtype(), ta.shape()),
                (tb.dtype(), tb.shape()),
                "{what}: checkpoint/{n} `{k}`"
            );
            if let Some(i) = ta.data().iter().zip(tb.data()).position(|(x, y)| x != y) {
                panic!(
                    "{what}: checkpoint/{n} tensor `{k}` {:?} differs from byte {i} on",
                    ta.shape()
                );
            }
            tensors += 1;
        }
    }
    eprintln!(
        "{what}: {} checkpoint files, {tensors} tensors identical",
        names.len()
    );
}

/// Gradient check of `f` on `inputs` (no parameters) at the checker's
/// default options, asserting it passes (the op files' shared helper).
pub fn gradcheck<F>(what: &str, inputs: impl Into<Vec<autodiff::Tensor>>, f: F)
where
    F: Fn(&mut autodiff::Tape, &autodiff::Params, &[autodiff::Var]) -> autodiff::Var,
{
    gradcheck_tol(
        what,
        inputs,
        f,
        autodiff::gradcheck::CheckOptions::default().tol,
    );
}

/// [`gradcheck`] at tolerance `tol`.
pub fn gradcheck_tol<F>(what: &str, inputs: impl Into<Vec<autodiff::Tensor>>, f: F, tol: f64)
where
    F: Fn(&mut autodiff::Tape, &autodiff::Params, &[autodiff::Var]) -> autodiff::Var,
{
    let opts = autodiff::gradcheck::CheckOptions {
        tol,
        ..autodiff::gradcheck::CheckOptions::default()
    };
    autodiff::gradcheck::check(&autodiff::Params::new(), &inputs.into(), f, &opts).assert_ok(what);
}
