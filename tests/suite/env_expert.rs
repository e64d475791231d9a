//! The privileged BFS expert (spec §10.2) solves every lenient PickupDist
//! layout: 10 000 generated ones and every fixture layout, within the
//! paper's 40-step limit, never slower than the recorded BabyAI bot, and
//! moving a blocker where the target is walled in.

use ether::env::expert::{plan, Expert};
use ether::env::fixtures::FixtureSet;
use ether::env::generate::generate;
use ether::env::{Action, PickupDist};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::path::PathBuf;

/// Runs the expert to the end of the episode; returns (success, steps, picked up a blocker).
fn solve(mut env: PickupDist) -> (bool, u32, bool) {
    let mut expert = Expert::new();
    let mut pickups = 0;
    loop {
        let a = expert.act(&env);
        pickups += (a == Action::Pickup) as u32;
        let r = env.step(a);
        if r.terminated || r.truncated {
            return (r.reward > 0.0, env.world.step_count, pickups > 1);
        }
    }
}

#[test]
fn expert_solves_10000_generated_layouts() {
    let mut rng = ChaCha8Rng::seed_from_u64(31337);
    let (mut longest, mut total, mut blockers) = (0, 0u64, 0);
    let n = 10_000;
    for i in 0..n {
        let env = generate(&mut rng, false);
        let layout = env.layout();
        let (ok, steps, moved) = solve(env);
        assert!(ok, "expert failed on generated layout {i}: {layout:?}");
        longest = longest.max(steps);
        total += steps as u64;
        blockers += moved as usize;
    }
    eprintln!(
        "EXPERT generated: {n} layouts, 100% success, mean {:.2} steps, longest {longest}, {blockers} needed a blocker moved",
        total as f64 / n as f64
    );
    assert!(
        longest <= 40,
        "longest expert episode {longest} exceeds the paper's 40-step limit"
    );
    assert!(
        blockers > 0,
        "no walled-in target in 10 000 layouts: the blocker path is untested"
    );
}

#[test]
fn expert_solves_every_fixture_layout_no_slower_than_the_bot() {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/fixtures/babyai");
    let set = FixtureSet::load(&dir).expect("fixtures load");
    let mut blockers = Vec::new();
    for ep in set.episodes.iter().filter(|e| !e.strict) {
        let env = PickupDist::from_layout(&ep.layout, false).expect("layout loads");
        let (ok, steps, moved) = solve(env);
        assert!(ok, "{}: expert failed", ep.id);
        if ep.id.ends_with("-expert") {
            assert!(
                steps as usize <= ep.steps.len(),
                "{}: {steps} steps, bot took {}",
                ep.id,
                ep.steps.len()
            );
        }
        if moved && ep.id.ends_with("-expert") {
            blockers.push(ep.seed_name());
        }
    }
    blockers.sort();
    assert_eq!(
        blockers,
        vec!["seed183", "seed336", "seed36"],
        "fixture seeds that need a blocker moved"
    );
}

#[test]
fn strict_mode_has_no_blocker_plan() {
    let mut rng = ChaCha8Rng::seed_from_u64(31337);
    let mut walled = 0;
    for _ in 0..3000 {
        let mut env = generate(&mut rng, false);
        if plan(&env).is_some_and(|p| p.iter().filter(|&&a| a == Action::Pickup).count() > 1) {
            walled += 1;
            env.strict = true;
            assert!(plan(&env).is_none());
        }
    }
    assert!(walled > 0);
}

trait SeedName {
    fn seed_name(&self) -> &str;
}

impl SeedName for ether::env::fixtures::Episode {
    fn seed_name(&self) -> &str {
        self.id.split('-').next().unwrap_or("")
    }
}
