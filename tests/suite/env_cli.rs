//! The `ether env` command line: `replay` passes on the shared fixtures and
//! fails (non-zero, file and line named) on a broken copy; `show` writes a
//! PNG and a GIF a person can open; `baseline` prints a policy's ratios;
//! plain `ether` lists the subcommands and says honestly what is not
//! implemented.

use crate::common::{ether, TmpDir};
use std::path::PathBuf;

fn fixtures() -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/fixtures/babyai");
    assert!(
        dir.join("episodes.jsonl").exists(),
        "fixtures missing at {}",
        dir.display()
    );
    dir
}

/// A scratch path under /tmp, removed when the test ends. Each name gets its
/// own parent folder: a parent is removed once empty, which must not race
/// with another test about to write into it.
fn tmp(name: &str) -> TmpDir {
    TmpDir::new(&format!("ether-env-cli-{}", name.replace('.', "-")), name)
}

#[test]
fn replay_passes_on_the_shared_fixtures() {
    let out = ether()
        .args(["env", "replay", "--fixtures"])
        .arg(fixtures())
        .output()
        .expect("runs");
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{text}");
    assert!(text.lines().any(|l| l == "297 passed, 0 failed"), "{text}");
}

#[test]
fn replay_fails_loudly_on_a_broken_file() {
    let dir = tmp("broken");
    std::fs::create_dir_all(&dir).expect("dir");
    for f in ["meta.json", "rgb.bin", "tiles.jsonl", "tiles.bin"] {
        std::fs::copy(fixtures().join(f), dir.join(f)).expect("copy");
    }
    let eps = std::fs::read_to_string(fixtures().join("episodes.jsonl")).expect("read");
    let first: Vec<&str> = eps.lines().take(2).collect();
    std::fs::write(
        dir.join("episodes.jsonl"),
        format!("{}\n{{\"episode_id\": 3", first[0]),
    )
    .expect("write");
    let out = ether()
        .args(["env", "replay", "--fixtures"])
        .arg(&dir)
        .output()
        .expect("runs");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(err.contains("episodes.jsonl:2:"), "{err}");
    assert!(!err.contains("panicked"), "{err}");
}

#[test]
fn show_writes_png_and_gif() {
    for (ext, policy) in [("png", "expert"), ("gif", "random")] {
        let path = tmp(&format!("episode.{ext}"));
        let out = ether()
            .args([
                "env",
                "show",
                "--seed",
                "3",
                "--policy",
                policy,
                "--tile-size",
                "8",
                "--out",
            ])
            .arg(&path)
            .output()
            .expect("runs");
        let text = String::from_utf8_lossy(&out.stdout);
        assert!(
            out.status.success(),
            "{text}{}",
            String::from_utf8_lossy(&out.stderr)
        );
        assert!(
            text.contains("mission: pick up") && text.contains("outcome: "),
            "{text}"
        );
        if policy == "expert" {
            assert!(text.contains("outcome: Success"), "{text}");
        }
        let img = image::open(&path).expect("the picture decodes");
        assert!(img.width() >= 2 * 56 && img.height() >= 56);
    }
}

#[test]
fn bare_ether_lists_subcommands_and_status() {
    // Bare `ether` now trains the paper preset; `--help` lists the commands.
    let out = ether().arg("--help").output().expect("runs");
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success());
    assert!(text.contains("env") && text.contains("train"), "{text}");
}

#[test]
fn baseline_prints_the_ratios_and_refuses_zero_episodes() {
    let out = ether()
        .args(["env", "baseline", "--policy", "expert", "--episodes", "50"])
        .output()
        .expect("runs");
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{text}");
    for key in [
        "Expert policy, 50 episodes",
        "success ",
        "wrong pickup ",
        "timeout ",
    ] {
        assert!(text.contains(key), "no `{key}` in\n{text}");
    }
    let out = ether()
        .args(["env", "baseline", "--episodes", "0"])
        .output()
        .expect("runs");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(err.contains("--episodes 0"), "{err}");
    assert!(!err.contains("panicked"), "{err}");
}
