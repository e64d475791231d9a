//! The language analysis of issue 32 on smoke runs (`rg::language`): every
//! RG round of `ether rg` (one per epoch) and of an ETHER training run logs
//! the `rg_lang/*` metrics and writes its message dump and lexicon;
//! `ether rg show` prints a sample and writes the PNG strip, and names what
//! is missing; the last round reaches `summary.json` and `ether report`.
//! The metrics themselves are checked by hand in `ether/rg/language.rs`.

use crate::common::{ether, smoke_train, stderr, TmpDir};
use std::path::{Path, PathBuf};

fn tmp(name: &str) -> TmpDir {
    TmpDir::new("ether-language", name)
}

fn metrics(dir: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(dir.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

/// `ether rg show RUN ARGS…` with the PNG written to `png`.
fn show(run: &Path, args: &[&str], png: &Path) -> std::process::Output {
    ether()
        .args(["rg", "show"])
        .arg(run)
        .args(args)
        .arg("--png")
        .arg(png)
        .output()
        .unwrap()
}

/// Every dump row names its stimulus, message and choice; every stimulus once.
fn check_dump(round: &Path) -> usize {
    let text = std::fs::read_to_string(round.join("messages.jsonl")).unwrap();
    let mut ids = Vec::new();
    for l in text.lines() {
        let r: serde_json::Value = serde_json::from_str(l).unwrap();
        for k in [
            "objects", "goal", "message", "words", "choice", "correct", "view",
        ] {
            assert!(r.get(k).is_some(), "{k} missing from {l}");
        }
        assert_eq!(r["view"].as_str().unwrap().len(), 2 * 147, "{l}");
        ids.push(r["id"].as_u64().unwrap());
    }
    assert!(
        ids.windows(2).all(|w| w[0] < w[1]),
        "dump not sorted by id: {ids:?}"
    );
    let lex = std::fs::read_to_string(round.join("lexicon.md")).unwrap();
    assert!(lex.contains("| token | word | messages |"), "{lex}");
    let rep: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(round.join("language.json")).unwrap())
            .unwrap();
    assert_eq!(rep["sample"].as_u64().unwrap() as usize, ids.len());
    ids.len()
}

#[test]
fn rg_rounds_log_dump_and_show_the_language() {
    let out = tmp("rg");
    let cfg = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("configs/smoke.toml");
    let o = ether()
        .args(["rg", "--stimuli", "expert", "--episodes", "40", "--config"])
        .arg(&cfg)
        .args(["--set", "rg.epochs=2", "--set", "rg.capacity=96"])
        .args(["--set", "rg.language_sample=20", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{stdout}\n{}", stderr(&o));
    assert!(stdout.contains("epoch 2: language over "), "{stdout}");
    // one row per epoch with the language keys
    let rows: Vec<_> = metrics(&out)
        .into_iter()
        .filter(|r| r.get("rg_val/accuracy").is_some())
        .collect();
    assert_eq!(rows.len(), 2);
    for r in &rows {
        for k in [
            "sample",
            "msg_entropy",
            "distinct_messages",
            "mean_length",
            "entropy_0",
        ] {
            assert!(
                r.get(format!("rg_lang/{k}")).is_some(),
                "rg_lang/{k} missing: {r}"
            );
        }
        assert_eq!(r["rg_lang/sample"], 20.0, "the sample is capped: {r}");
    }
    for round in [1, 2] {
        let d = out.join(format!("rg/round-{round:04}"));
        assert_eq!(check_dump(&d), 20);
    }
    // show: 5 games of round 2, the strip 5 pictures of 112 px wide
    let png = out.join("strip.png");
    let o = show(&out, &["--round", "2", "--n", "5"], &png);
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(text.contains("round 2: 5 games"), "{text}");
    assert_eq!(text.matches("    message: ").count(), 5, "{text}");
    assert!(text.contains("listener chose"), "{text}");
    let img = image::open(&png).unwrap();
    assert_eq!((img.width(), img.height()), (5 * 112 + 6 * 4, 112 + 6 + 12));
    // the default round is the last; a missing one lists those there are
    let o = show(&out, &["--n", "1"], &png);
    assert!(String::from_utf8_lossy(&o.stdout).contains("round 2: 1 game ("));
    let o = show(&out, &["--round", "7"], &png);
    let e = stderr(&o);
    assert!(
        !o.status.success() && e.contains("round-0007") && e.contains("rounds there: 1, 2"),
        "{e}"
    );
    let o = show(&out.join("nope"), &[], &png);
    assert!(
        !o.status.success() && stderr(&o).contains("no run folder"),
        "{}",
        stderr(&o)
    );
}

#[test]
fn ether_rounds_reach_the_summary_show_and_report() {
    let base = tmp("ether");
    let run = base.join("ether-s1");
    let o = smoke_train("ether", &run, &["--seed", "1"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let rows: Vec<_> = metrics(&run)
        .into_iter()
        .filter(|r| r.get("rg_val/accuracy").is_some())
        .collect();
    assert!(!rows.is_empty(), "the smoke run plays no RG round");
    for r in &rows {
        assert!(r.get("rg_lang/msg_entropy").is_some(), "{r}");
    }
    for n in 1..=rows.len() {
        check_dump(&run.join(format!("rg/round-{n:04}")));
    }
    let s = ether::run_summary::RunSummary::read(&run).unwrap().unwrap();
    let lang = s
        .hindsight
        .unwrap()
        .language
        .expect("summary.json has the language");
    assert_eq!(Some(lang.step), rows.last().unwrap()["step"].as_u64());
    assert_eq!(
        lang.msg_entropy,
        rows.last().unwrap()["rg_lang/msg_entropy"].as_f64()
    );
    let png = base.join("strip.png");
    let o = show(&run, &["--n", "3"], &png);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(String::from_utf8_lossy(&o.stdout).contains("stimulus #"));
    assert!(image::open(&png).is_ok());
    let out = base.join("results");
    let o = ether()
        .arg("report")
        .arg(&run)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    let md = std::fs::read_to_string(out.join("README.md")).unwrap();
    assert!(
        md.contains("## Language") && md.contains("| topsim cells |"),
        "{md}"
    );
}

#[test]
fn validation_passes_record_every_game_with_the_slot_chosen() {
    use ether::rg::{RgConfig, Split};
    for descriptive in [false, true] {
        let (mut m, data, tok, mut rng) = crate::rg_game::tiny_game_with(
            RgConfig {
                descriptive,
                ..RgConfig::default()
            },
            40,
        );
        let tr = m.pass(&data, &tok, Split::Train, &mut rng);
        assert!(tr.games_log.is_empty(), "training passes keep no games");
        let va = m.pass(&data, &tok, Split::Validation, &mut rng);
        // 10 validation targets (slots 30..40) in batches of 4, 4, 2
        let mut slots: Vec<usize> = va.games_log.iter().map(|r| r.slot).collect();
        slots.sort_unstable();
        assert_eq!(slots, (30..40).collect::<Vec<_>>());
        let k = m.cfg.k_val;
        for r in &va.games_log {
            // the target's slot is a candidate only at its label's position
            // (distractors never hold it); "no target" is position K + 1
            if r.choice == k + 1 {
                assert!(descriptive && r.chosen.is_none(), "{r:?}");
            } else if r.label <= k {
                assert_eq!(r.correct(), r.chosen == Some(r.slot), "{r:?}");
            } else {
                // target removed: every candidate is another slot
                assert!(r.chosen.is_some_and(|c| c != r.slot), "{r:?}");
            }
            assert_eq!(r.ids, {
                let mut ids = r.ids;
                ether::rg::speaker::mask_after_eos(&mut ids);
                ids
            });
        }
        let correct = va.games_log.iter().filter(|r| r.correct()).count();
        assert_eq!(correct, va.correct);
        // the sample: the first slots, whatever the pass's order
        // rg.language_sample = 0: nothing to analyse (record_round does nothing)
        assert!(ether::rg::language::sample_items(&data, &va.games_log, 0).is_empty());
        let s = ether::rg::language::sample_items(&data, &va.games_log, 3);
        assert_eq!(
            s.iter().map(|(it, _)| it.id).collect::<Vec<_>>(),
            [30, 31, 32]
        );
        assert!(s
            .iter()
            .all(|(it, g)| it.id == g.slot && it.view == *data.view(g.slot)));
    }
}
