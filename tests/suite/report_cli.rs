//! `ether report` (issue 28 part 4) and the learning curves (issue 30 part
//! 2) on smoke runs: runs group by agent, preset and algorithm overrides
//! (not seed, budget or `log.*`), a run short of its budget is listed on
//! its own and never averaged, `summary.json` feeds the cost table, eval
//! files the evaluation table, and the figures decode.

use crate::common::{ether, smoke_train, stderr, TmpDir};
use std::path::Path;

fn tmp(name: &str) -> TmpDir {
    TmpDir::new("ether-report-cli", name)
}

fn png_dims(p: &Path) -> (u32, u32) {
    let img = image::open(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    (img.width(), img.height())
}

#[test]
fn report_groups_smoke_runs_and_keeps_unfinished_ones_apart() {
    let base = tmp("runs");
    let run = |name: &str, extra: &[&str]| {
        let d = base.join(name);
        let o = smoke_train("r2d2", &d, extra);
        assert!(o.status.success(), "{}", stderr(&o));
        d
    };
    let a = run("a", &["--seed", "1"]);
    // Another seed and a logging key: same group.
    let b = run("b", &["--seed", "2", "--set", "log.eval_episodes=2"]);
    // An algorithm key: a group of its own.
    let c = run("c", &["--seed", "1", "--set", "r2d2.discount=0.9"]);
    // The learning curve: SVG and PNG, with the reference lines.
    let svg = std::fs::read_to_string(a.join("learning_curve.svg")).unwrap();
    assert!(
        svg.contains("random policy 14.2 %") && svg.contains("paper r2d2"),
        "{svg}"
    );
    assert!(png_dims(&a.join("learning_curve.png")).0 > 640);
    // A copy of `a` that claims a 100 000 budget: unfinished, seed 3.
    let u = base.join("u");
    std::fs::create_dir_all(&u).unwrap();
    for f in ["config.toml", "metrics.jsonl", "timing.jsonl"] {
        std::fs::copy(a.join(f), u.join(f)).unwrap();
    }
    let cfg = std::fs::read_to_string(u.join("config.toml"))
        .unwrap()
        .replace("budget_obs = 480", "budget_obs = 100000")
        .replace("seed = 1\n", "seed = 3\n");
    assert!(
        cfg.contains("budget_obs = 100000") && cfg.contains("seed = 3\n"),
        "{cfg}"
    );
    std::fs::write(u.join("config.toml"), cfg).unwrap();
    // Its checkpoint is further on than its last metrics row.
    std::fs::create_dir_all(u.join("checkpoint")).unwrap();
    std::fs::write(u.join("checkpoint/state.json"), "{\"observations\": 720}").unwrap();
    // `b` has a summary.json (wall time by phase) and a greedy evaluation.
    let summary = ether::run_summary::RunSummary {
        schema: 1,
        name: "b".into(),
        agent: "r2d2".into(),
        preset: "paper".into(),
        seed: 2,
        commit: "abc".into(),
        cpu: "Test CPU".into(),
        threads: 2,
        finished: true,
        budget_obs: 480,
        observations: 480,
        wall_seconds: ether::run_summary::WallSeconds {
            total: 4.8,
            learner: 2.4,
            acting: 1.2,
            supervised: 0.0,
            rg: 0.0,
            from_obs: 0,
        },
        last_block: Some(ether::run_summary::BlockSummary {
            observations: 400,
            episodes: 8,
            success: 0.25,
            wrong_pickup: 0.5,
            timeout: 0.25,
        }),
        ..Default::default()
    };
    summary.write(&b).unwrap();
    let o = ether()
        .args(["eval", "--episodes", "4", "--run"])
        .arg(&b)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));

    let out = base.join("results");
    let o = ether()
        .arg("report")
        .args([&a, &b, &c, &u])
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let md = std::fs::read_to_string(out.join("README.md")).unwrap();
    for s in [
        "## Success ratio",
        "## Greedy evaluation",
        "## Alignment",
        "## Cost",
        "16.54 ± 1.37 (T1)",
        "unfinished (seed 3)",
        "720 of 100\u{202f}000",
        "Test CPU, 2 threads",
        "r2d2.discount=0.9",
        "seed0-n4 (4 episodes)",
    ] {
        assert!(md.contains(s), "README lacks {s:?}:\n{md}");
    }
    // G1 = a, b (finished, seeds 1, 2) + u apart; G2 = c.
    let g1 = md
        .lines()
        .find(|l| l.starts_with("| G1 |") && l.contains("2 (1, 2)"))
        .unwrap_or_else(|| panic!("no averaged G1 row:\n{md}"));
    assert!(g1.contains(" ± "), "{g1}");
    assert!(
        md.lines()
            .any(|l| l.starts_with("| G2 |") && l.contains("1 (1)")),
        "{md}"
    );
    // Cost of G1: the mean over a (its summary.json as training wrote it)
    // and b (4.8 s / 480 obs = 10 s per 1000; learner 5, acting 2.5).
    let sa = ether::run_summary::RunSummary::read(&a)
        .unwrap()
        .expect("training writes summary.json");
    let w = &sa.wall_seconds;
    let per = |x: f64| 1000.0 * x / (sa.observations - w.from_obs) as f64;
    let want = format!(
        "| {:.1} | {:.1} | {:.1} |",
        (per(w.total) + 10.0) / 2.0,
        (per(w.learner) + 5.0) / 2.0,
        (per(w.acting) + 2.5) / 2.0
    );
    assert!(md.contains(&want), "no cost row {want}:\n{md}");
    let csv = std::fs::read_to_string(out.join("summary.csv")).unwrap();
    let rows: Vec<&str> = csv.lines().collect();
    assert_eq!(rows.len(), 5, "{csv}");
    assert!(
        rows[0].starts_with("run,group,agent") && rows[0].contains("eval_seed0-n4_success_pct")
    );
    assert!(
        rows.iter()
            .any(|r| r.starts_with("u,G1,") && r.contains(",false,100000,720,")),
        "{csv}"
    );
    assert!(png_dims(&out.join("success.png")).0 > 640);
    let svg = std::fs::read_to_string(out.join("success.svg")).unwrap();
    assert!(
        svg.contains("G1 r2d2 paper (2 seeds)") && svg.contains("paper r2d2: 16.54 %"),
        "{svg}"
    );

    // Not a run folder: refused naming it.
    let o = ether()
        .arg("report")
        .arg(base.join("nope"))
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        !o.status.success() && stderr(&o).contains("nope"),
        "{}",
        stderr(&o)
    );
}
