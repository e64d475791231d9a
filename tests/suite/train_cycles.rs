//! The learning cycle's count (spec §7.1: `updates_per_cycle` updates per
//! `episodes_per_cycle` finished episodes): episodes past a cycle's quota that
//! end on the same step count towards the next cycle instead of being
//! dropped. At the smoke size 4 actors often time out together (4 episodes in
//! one step against a quota of 2), which the old reset to 0 lost.

use crate::common::{smoke_train, stderr, TmpDir};

#[test]
fn every_finished_episode_counts_towards_a_learning_cycle() {
    let d = TmpDir::new("ether-train-cycles", "cycles");
    // Warm from the first cycle on, so every cycle learns.
    let o = smoke_train(
        "r2d2",
        &d,
        &["--budget", "1440", "--set", "r2d2.min_replay_obs=0"],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let text = std::fs::read_to_string(d.join("metrics.jsonl")).unwrap();
    let (upc, epc) = (2.0, 2.0); // configs/smoke.toml
    let mut rows = 0;
    for line in text.lines() {
        let v: serde_json::Value = serde_json::from_str(line).unwrap();
        let (Some(u), Some(e)) = (v["train/updates"].as_f64(), v["train/episodes"].as_f64()) else {
            continue;
        };
        rows += 1;
        // One cycle per loop iteration, so at most one cycle's episodes wait.
        let cycles = (e / epc).floor();
        assert!(
            u <= upc * cycles && u >= upc * (cycles - 1.0),
            "{u} updates after {e} episodes: expected {} (± one cycle)",
            upc * cycles
        );
    }
    assert!(rows >= 3, "only {rows} block rows: the test proved nothing");
}
