//! `ether rg` end to end at smoke sizes: collects expert frames, trains one
//! epoch, writes the run folder, resumes bit for bit; bad input is an error
//! naming the problem.
//! The full smoke run (`--episodes 200`, 6 epochs, about 70 s optimised) is
//! `cargo test --test suite rg_cli -- --ignored`.

use crate::common::ether;
use std::path::PathBuf;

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
        "checkpoint/model.safetensors",
        "checkpoint/state.json",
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
    let o = run_rg("5", &["--set", "rg.collision_weight=-0.5"], &out);
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("rg.collision_weight must be >= 0, got -0.5"),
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

fn rg_resume(dir: &PathBuf, extra: &[&str]) -> std::process::Output {
    ether()
        .arg("rg")
        .arg("--resume")
        .arg(dir)
        .args(extra)
        .output()
        .expect("ether runs")
}

fn ok(o: &std::process::Output) {
    assert!(
        o.status.success(),
        "{}\n{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
}

#[test]
fn rg_resume_continues_bit_for_bit() {
    let (a, b) = (tmp("resume-a"), tmp("resume-b"));
    let tiny = ["--set", "rg.capacity=80"];
    ok(&run_rg(
        "30",
        &[&tiny[..], &["--set", "rg.epochs=3"]].concat(),
        &a,
    ));
    ok(&run_rg(
        "30",
        &[&tiny[..], &["--set", "rg.epochs=1"]].concat(),
        &b,
    ));
    // What a kill in the middle of epoch 2 leaves: a row past the checkpoint.
    let mp = b.join("metrics.jsonl");
    let mut m = std::fs::read(&mp).unwrap();
    m.extend_from_slice(b"{\"step\":2,\"rg/accur");
    std::fs::write(&mp, m).unwrap();
    let o = rg_resume(&b, &["--set", "rg.epochs=3"]);
    ok(&o);
    assert!(
        String::from_utf8_lossy(&o.stdout).contains("resuming at epoch 2 of 3"),
        "{}",
        String::from_utf8_lossy(&o.stdout)
    );
    let read = |d: &PathBuf, f: &str| std::fs::read(d.join(f)).unwrap();
    assert_eq!(
        read(&a, "metrics.jsonl"),
        read(&b, "metrics.jsonl"),
        "a resumed run's metrics differ from an uninterrupted run's"
    );
    // The same weights and Adam moments: the data past the safetensors
    // header (whose metadata order differs from process to process).
    let tensor_bytes = |d: &PathBuf| {
        let f = read(d, "checkpoint/model.safetensors");
        let h = u64::from_le_bytes(f[..8].try_into().unwrap()) as usize;
        f[8 + h..].to_vec()
    };
    assert!(
        tensor_bytes(&a) == tensor_bytes(&b),
        "the resumed run's weights differ"
    );
    // The folder's config now says 3 epochs and still names the starting commit.
    let cfg = String::from_utf8(read(&b, "config.toml")).unwrap();
    assert!(
        cfg.starts_with("# git commit ") && cfg.contains("epochs = 3"),
        "{cfg}"
    );
    // Finished: resuming again without more epochs is refused, nothing changes.
    let o = rg_resume(&b, &[]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("already finished its 3 epochs"), "{err}");
    assert_eq!(read(&a, "metrics.jsonl"), read(&b, "metrics.jsonl"));
    std::fs::remove_dir_all(&a).ok();
    std::fs::remove_dir_all(&b).ok();
}

#[test]
fn rg_run_folder_bad_input_is_an_error_and_overwrites_nothing() {
    let out = tmp("folder");
    let tiny = ["--set", "rg.capacity=80", "--set", "rg.epochs=1"];
    ok(&run_rg("30", &tiny, &out));
    let before = std::fs::read(out.join("metrics.jsonl")).unwrap();
    // Refused with a message holding every one of `needles`.
    let refused = |o: std::process::Output, needles: &[&str]| {
        assert!(!o.status.success());
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(needles.iter().all(|n| e.contains(n)), "{e}");
    };
    // a new run into an existing folder
    refused(run_rg("30", &tiny, &out), &["already exists", "--resume"]);
    // a resume that would change the config
    let sets = ["--set", "rg.k_train=3", "--set", "rg.epochs=2"];
    refused(rg_resume(&out, &sets), &["rg.k_train=3", "only rg.epochs"]);
    // an early-stopped run goes on only with a higher threshold
    let sets = ["--set", "rg.epochs=2", "--set", "rg.early_stop_acc=0"];
    refused(rg_resume(&out, &sets), &["rg.early_stop_acc"]);
    assert_eq!(std::fs::read(out.join("metrics.jsonl")).unwrap(), before);
    // a corrupt model: the error names the file, the run folder is left as it was
    let mp = out.join("checkpoint/model.safetensors");
    let mut bytes = std::fs::read(&mp).unwrap();
    let n = bytes.len();
    bytes[n - 3] ^= 0x55;
    std::fs::write(&mp, &bytes).unwrap();
    refused(
        rg_resume(&out, &["--set", "rg.epochs=2"]),
        &["model.safetensors"],
    );
    assert_eq!(std::fs::read(out.join("metrics.jsonl")).unwrap(), before);
    // no checkpoint at all
    std::fs::remove_dir_all(out.join("checkpoint")).unwrap();
    refused(rg_resume(&out, &["--set", "rg.epochs=2"]), &["state.json"]);
    // not a run folder
    refused(rg_resume(&tmp("nowhere"), &[]), &["config.toml"]);
    std::fs::remove_dir_all(&out).ok();
}
