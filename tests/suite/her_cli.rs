//! `ether train --agent A --config configs/smoke.toml` for every agent
//! (r2d2, higher, higher+, higher++, ether, ether+): exit 0, metrics with the
//! agent's own keys, a checkpoint with the hindsight state, and `--resume`
//! continuing the run to the same metrics and the same final checkpoint (weights,
//! optimiser state, replay, hindsight state) as an uninterrupted run; for ETHER+ the resumed run's metrics equal an
//! uninterrupted run's (exact resume of D_sup, D_RG, generator, optimisers,
//! gate state and RNGs), also after a SIGKILL at varying moments; bad agent
//! arguments name the problem.

use crate::common::{
    assert_same_checkpoint, ether, kill_after_first_checkpoint_and_resume, resume_train,
    smoke_train, stderr, TmpDir,
};
use std::path::PathBuf;

fn tmp(name: &str) -> TmpDir {
    TmpDir::new("ether-her-cli", name)
}

#[test]
fn every_agent_smoke_runs_and_resumes() {
    for agent in ["r2d2", "higher", "higher+", "higher++", "ether", "ether+"] {
        let d = tmp(&format!("smoke-{agent}"));
        let t0 = std::time::Instant::now();
        let o = smoke_train(agent, &d, &[]);
        assert!(o.status.success(), "{agent}: {}", stderr(&o));
        eprintln!("smoke {agent}: {:.2} s", t0.elapsed().as_secs_f64());
        let m = std::fs::read_to_string(d.join("metrics.jsonl")).unwrap();
        assert!(m.contains("train/success_ratio"), "{agent}");
        let cfg = std::fs::read_to_string(d.join("config.toml")).unwrap();
        assert!(
            cfg.contains(&format!("agent = \"{agent}\"")),
            "{agent}: {cfg}"
        );
        if agent != "r2d2" {
            for k in [
                "her/relabelled_frac",
                "her/predicate_agreement",
                "her/sup_updates",
            ] {
                assert!(m.contains(k), "{agent}: no {k}");
            }
            for f in ["her.safetensors", "her.json", "generator.safetensors"] {
                assert!(d.join("checkpoint").join(f).exists(), "{agent}: {f}");
            }
        }
        if agent.starts_with("ether") {
            for k in [
                "rg/accuracy",
                "rg_val/any_colour",
                "her/drg_size",
                "rg/mean_length",
            ] {
                assert!(m.contains(k), "{agent}: no {k}");
            }
        } else {
            assert!(!m.contains("rg/accuracy"), "{agent} trained an RG");
        }
        let o = resume_train(&d, &["--budget", "720"]);
        assert!(o.status.success(), "{agent} resume: {}", stderr(&o));
        let after = std::fs::read_to_string(d.join("metrics.jsonl")).unwrap();
        assert!(after.starts_with(&m) && after.len() > m.len(), "{agent}");
        // Resumed = uninterrupted, to the bit: metrics, weights, optimiser
        // state, replay and hindsight buffers (r2d2 and ether+ have their own
        // exact-resume tests in train_cli.rs and below).
        if !matches!(agent, "r2d2" | "ether+") {
            let r = tmp(&format!("reference-{agent}"));
            let o = smoke_train(agent, &r, &["--budget", "720"]);
            assert!(o.status.success(), "{agent}: {}", stderr(&o));
            let want = std::fs::read_to_string(r.join("metrics.jsonl")).unwrap();
            assert_eq!(after, want, "{agent}: the resumed run's metrics differ");
            assert_same_checkpoint(&r, &d, &format!("{agent} resumed at 480"));
        }
    }
}

#[test]
fn ether_plus_resume_is_exact() {
    let r = tmp("reference");
    let o = smoke_train("ether+", &r, &["--budget", "720"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let want = std::fs::read_to_string(r.join("metrics.jsonl")).unwrap();
    let a = tmp("exact");
    assert!(smoke_train("ether+", &a, &["--budget", "480"])
        .status
        .success());
    let o = resume_train(&a, &["--budget", "720"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let got = std::fs::read_to_string(a.join("metrics.jsonl")).unwrap();
    assert!(want.contains("rg/accuracy") && want.contains("her/copies"));
    assert_eq!(
        got, want,
        "resumed ETHER+ run differs from the uninterrupted one"
    );
    assert_same_checkpoint(&r, &a, "ether+ resumed at 480");

    // SIGKILL at varying moments after the first checkpoint, then resume.
    let cfg = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("configs/smoke.toml");
    let mut interrupted = 0;
    for (k, delay_ms) in [5u64, 60, 400].into_iter().enumerate() {
        let d = tmp(&format!("killed{k}"));
        let finished =
            kill_after_first_checkpoint_and_resume("ether+", 720, &cfg, &d, delay_ms, 120);
        interrupted += usize::from(!finished);
        let got = std::fs::read_to_string(d.join("metrics.jsonl")).unwrap();
        assert_eq!(got, want, "kill after {delay_ms} ms (finished: {finished})");
        assert_same_checkpoint(&r, &d, &format!("ether+ killed after {delay_ms} ms"));
    }
    assert!(interrupted > 0, "every run finished before its kill");
}

#[test]
fn bad_agent_arguments_name_the_problem() {
    let d = tmp("bad");
    let o = smoke_train("ether++", &d, &[]);
    assert!(!o.status.success());
    // clap's ValueEnum refuses it and lists the agents
    let e = stderr(&o);
    assert!(
        e.contains("invalid value 'ether++' for '--agent") && e.contains("higher++, ether, ether+"),
        "{e}"
    );
    let o = smoke_train("ether", &d, &["--n-neg", "2"]);
    assert!(
        stderr(&o).contains("--n-neg is only for --agent higher++"),
        "{}",
        stderr(&o)
    );
    let o = smoke_train("higher", &d, &["--preset", "papers"]);
    assert!(
        stderr(&o).contains("[possible values: paper, repro]"),
        "{}",
        stderr(&o)
    );
    let r = tmp("wrong-agent");
    assert!(smoke_train("higher", &r, &["--budget", "120"])
        .status
        .success());
    let o = ether()
        .args(["train", "--agent", "ether", "--resume"])
        .arg(&r)
        .output()
        .unwrap();
    assert!(
        stderr(&o).contains("is a run of --agent higher"),
        "{}",
        stderr(&o)
    );
    let o = smoke_train("ether", &d, &["--set", "her.predicate=\"psychic\""]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("invalid config"), "{}", stderr(&o));
    assert!(!d.exists(), "a failed run created its folder");
}

#[test]
fn presets_set_the_documented_differences() {
    let d = tmp("preset");
    let o = smoke_train(
        "higher++",
        &d,
        &["--n-neg", "4", "--preset", "repro", "--budget", "120"],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let cfg = std::fs::read_to_string(d.join("config.toml")).unwrap();
    for want in [
        "n_neg = 4",
        "predicate = \"final_only\"",
        "truncate_last_goal_word = true",
        "semantic_prior = false",
        "share_encoder = false",
        "preset = \"repro\"",
    ] {
        assert!(cfg.contains(want), "{want} missing: {cfg}");
    }
}

/// `her.rg_supervised_in_epoch`: on (the original code, `repro`), every RG
/// epoch starts with a supervised call, so an RG row's `her/sup_updates` is
/// above the last supervised row's; off (`paper`, Algorithm 2), an RG update
/// plays the game only and the count does not move.
#[test]
fn supervised_calls_inside_rg_epochs_follow_the_key() {
    let rows = |on: bool| -> Vec<serde_json::Value> {
        let d = tmp(&format!("in-epoch-{on}"));
        let o = smoke_train(
            "ether",
            &d,
            &["--set", &format!("her.rg_supervised_in_epoch={on}")],
        );
        assert!(o.status.success(), "{}", stderr(&o));
        std::fs::read_to_string(d.join("metrics.jsonl"))
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect()
    };
    // in-epoch supervised updates at each RG row: its count minus the last one before it
    let in_epoch = |rows: &[serde_json::Value]| -> Vec<f64> {
        let mut last = 0.0;
        let mut out = Vec::new();
        for r in rows {
            let Some(n) = r["her/sup_updates"].as_f64() else {
                continue;
            };
            if r.get("her/rg_updates").is_some() {
                out.push(n - last);
            }
            last = n;
        }
        out
    };
    let on = in_epoch(&rows(true));
    let off = in_epoch(&rows(false));
    assert!(!on.is_empty() && on.len() == off.len(), "{on:?} {off:?}");
    assert!(on.iter().any(|&d| d > 0.0), "on: {on:?}");
    assert!(off.iter().all(|&d| d == 0.0), "off: {off:?}");
}
