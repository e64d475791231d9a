//! Every shared BabyAI fixture episode replays exactly: symbolic views,
//! rewards (==), flags, poses, carried objects, grids, RGB views, full
//! frames and the tile atlas (spec §12). Also: malformed fixture files are
//! reported with file and line instead of a panic.

use ether::env::fixtures::FixtureSet;
use std::path::PathBuf;

fn fixture_dir() -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/fixtures/babyai");
    assert!(
        dir.join("episodes.jsonl").exists(),
        "BabyAI fixtures missing at {} (the shared/ folder must sit next to the repository)",
        dir.display()
    );
    dir
}

#[test]
fn all_fixture_episodes_replay_exactly() {
    let set = FixtureSet::load(&fixture_dir()).expect("fixtures load");
    assert!(
        set.episodes.len() >= 97 && set.tiles.len() >= 200,
        "fixture set looks truncated"
    );
    let rep = set.replay();
    for (case, diffs) in &rep.failures {
        eprintln!("FAIL {case}");
        for d in diffs {
            eprintln!("    {d}");
        }
    }
    eprintln!(
        "env replay: {} episodes, {} steps, {} images, {} tiles",
        set.episodes.len(),
        rep.steps,
        rep.images,
        set.tiles.len()
    );
    eprintln!("{} passed, {} failed", rep.passed(), rep.failed());
    assert_eq!(
        rep.failed(),
        0,
        "fixture replay has failures (listed above)"
    );
    assert_eq!(rep.steps, 2101);
}

/// Copies the fixture dir into a temp dir with `episodes.jsonl` line
/// `line` (1-based) replaced, and returns the load error.
fn load_with_bad_line(line: usize, replace: impl Fn(&str) -> String) -> String {
    let src = fixture_dir();
    let tmp = std::env::temp_dir().join(format!(
        "ether-env-bad-fixture-{}-{line}",
        std::process::id()
    ));
    std::fs::create_dir_all(&tmp).expect("temp dir");
    for f in ["meta.json", "rgb.bin", "tiles.jsonl", "tiles.bin"] {
        std::fs::copy(src.join(f), tmp.join(f)).expect("copy fixture file");
    }
    let text = std::fs::read_to_string(src.join("episodes.jsonl")).expect("read episodes");
    let lines: Vec<String> = text
        .lines()
        .take(4)
        .enumerate()
        .map(|(i, l)| {
            if i + 1 == line {
                replace(l)
            } else {
                l.to_string()
            }
        })
        .collect();
    std::fs::write(tmp.join("episodes.jsonl"), lines.join("\n")).expect("write episodes");
    let err = FixtureSet::load(&tmp).expect_err("malformed file must not load");
    std::fs::remove_dir_all(&tmp).ok();
    format!("{err:#}")
}

#[test]
fn malformed_fixture_names_file_and_line() {
    let e = load_with_bad_line(3, |l| l[..l.len() / 2].to_string());
    assert!(e.contains("episodes.jsonl:3:"), "{e}");
    let e = load_with_bad_line(2, |l| l.replacen("\"obs_hex\":\"00", "\"obs_hex\":\"zz", 1));
    assert!(e.contains("episodes.jsonl:2:") && e.contains("hex"), "{e}");
    let e = load_with_bad_line(4, |l| l.replacen("\"action\":", "\"action\":9", 1));
    assert!(e.contains("episodes.jsonl:4:"), "{e}");
}
