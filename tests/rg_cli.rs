//! `ether rg` end to end at smoke sizes: collects expert frames, trains one
//! epoch, writes the run folder; bad input is an error naming the problem.
//! The full smoke run (`--episodes 200`, 6 epochs, about 70 s optimised) is
//! `cargo test --test rg_cli -- --ignored`.

use std::path::PathBuf;
use std::process::Command;

fn ether() -> Command {
    Command::new(env!("CARGO_BIN_EXE_ether"))
}

fn smoke() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("configs/smoke.toml")
}

fn tmp(name: &str) -> PathBuf {
    std::env::temp_dir().join(format!("ether-rg-cli-{}-{name}", std::process::id()))
}

fn run_rg(episodes: &str, extra: &[&str], out: &PathBuf) -> std::process::Output {
    let mut c = ether();
    c.args([
        "rg",
        "--stimuli",
        "expert",
        "--episodes",
        episodes,
        "--config",
    ])
    .arg(smoke())
    .args(extra)
    .arg("--out")
    .arg(out);
    c.output().expect("ether runs")
}

#[test]
fn rg_smoke_writes_a_run_folder() {
    let out = tmp("smoke");
    let o = run_rg(
        "40",
        &["--set", "rg.epochs=1", "--set", "rg.capacity=96"],
        &out,
    );
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(stdout.contains("epoch 1: train acc"), "{stdout}");
    assert!(stdout.contains("any_colour"), "{stdout}");
    for f in [
        "config.toml",
        "metrics.jsonl",
        "accuracy.svg",
        "checkpoint.safetensors",
    ] {
        assert!(out.join(f).exists(), "{f} missing");
    }
    let m = std::fs::read_to_string(out.join("metrics.jsonl")).unwrap();
    assert!(
        m.contains("\"rg_val/accuracy\"") && m.contains("\"rg/all_object\""),
        "{m}"
    );
    // "(len L, N distinct messages of G)": 1 ≤ N ≤ G, and the same N logged.
    let tail = stdout.split(" distinct messages of ").collect::<Vec<_>>();
    assert_eq!(tail.len(), 2, "{stdout}");
    let n: usize = tail[0].rsplit(' ').next().unwrap().parse().unwrap();
    let g: usize = tail[1].split(',').next().unwrap().parse().unwrap();
    assert!((1..=g).contains(&n), "{n} of {g}");
    // "…of G, F first tokens)": 1 ≤ F ≤ N, logged too
    let f: usize = tail[1]
        .split(", ")
        .nth(1)
        .and_then(|t| t.split(' ').next())
        .unwrap()
        .parse()
        .unwrap();
    assert!((1..=n).contains(&f), "{f} first tokens, {n} messages");
    assert!(
        m.contains(&format!("\"rg_val/distinct_first_tokens\":{f}.0")),
        "{m}"
    );
    assert!(
        m.contains(&format!("\"rg_val/distinct_messages\":{n}.0")),
        "{m}"
    );
    let cfg = std::fs::read_to_string(out.join("config.toml")).unwrap();
    assert!(cfg.starts_with("# git commit "), "{cfg}");
    std::fs::remove_dir_all(&out).ok();
}

#[test]
fn rg_bad_input_is_an_error() {
    let out = tmp("bad");
    let o = run_rg("2", &[], &out);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("raise --episodes"));
    let o = run_rg("5", &["--set", "rg.k_trian=3"], &out);
    assert!(String::from_utf8_lossy(&o.stderr).contains("rg.k_trian"));
    let o = run_rg("5", &["--set", "rg.info_weight=-1"], &out);
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("rg.info_weight must be >= 0"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    std::fs::remove_dir_all(&out).ok();
}

#[test]
#[ignore = "about 70 s: the issue's smoke command"]
fn rg_smoke_200_episodes() {
    let out = tmp("full");
    let o = run_rg("200", &[], &out);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    println!("{}", String::from_utf8_lossy(&o.stdout));
    std::fs::remove_dir_all(&out).ok();
}

#[test]
fn cooccurrence_writes_csv_svgs_and_the_summary() {
    let out = tmp("co");
    let o = ether()
        .args([
            "cooccurrence",
            "--policy",
            "random",
            "--episodes",
            "30",
            "--out",
        ])
        .arg(&out)
        .output()
        .expect("ether runs");
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(stdout.contains("goal colour most observed in"), "{stdout}");
    let csv = std::fs::read_to_string(out.join("cooccurrence_random.csv")).unwrap();
    assert!(csv.starts_with("policy,goal,frames,attribute,value,count\n"));
    let svgs = std::fs::read_dir(&out)
        .unwrap()
        .filter(|e| {
            e.as_ref()
                .unwrap()
                .path()
                .extension()
                .is_some_and(|x| x == "svg")
        })
        .count();
    assert!(svgs > 5, "{svgs} charts");
    std::fs::remove_dir_all(&out).ok();
}

#[test]
fn rg_same_seed_same_metrics() {
    let (a, b) = (tmp("det-a"), tmp("det-b"));
    for out in [&a, &b] {
        let o = run_rg(
            "30",
            &["--set", "rg.epochs=1", "--set", "rg.capacity=80"],
            out,
        );
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    }
    let read = |d: &PathBuf| std::fs::read(d.join("metrics.jsonl")).unwrap();
    assert_eq!(
        read(&a),
        read(&b),
        "metrics.jsonl differs between identical runs"
    );
    std::fs::remove_dir_all(&a).ok();
    std::fs::remove_dir_all(&b).ok();
}
