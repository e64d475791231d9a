//! The instruction generator's training schedule (spec §3.3): a call runs
//! only once D_sup holds `sup_min_pairs`, stops early once validation
//! accuracy reaches `sup_stop_acc`, and the keep-best guard never lets an
//! update lower the validation accuracy (a worse update is undone, weights
//! and optimiser state). Data: frames whose byte value encodes one of five
//! missions, so the generator can learn them; smoke network sizes.

use autodiff::Params;
use ether::config::Config;
use ether::env::tokenizer::Tokenizer;
use ether::her::dsup::SupItem;
use ether::her::{preset_sets, AgentKind, Hindsight, Preset};
use ether::r2d2::network::AgentNet;
use rand::SeedableRng;
use std::path::PathBuf;

fn setup(sets: &[&str]) -> Hindsight {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("configs/smoke.toml");
    let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
    let pre = preset_sets(AgentKind::Higher, Preset::Paper, None).unwrap();
    let cfg = Config::load_with_preset(&pre, Some(&p), &sets).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let mut online = Params::new();
    AgentNet::new(&cfg.net, 12, 56, &mut online, "r2d2", &mut rng);
    Hindsight::new(&cfg, &online, 12, 1).unwrap()
}

/// Calls of 40 updates that never stop early, validation valid from 3 pairs.
fn forty_updates(extra: &[&str]) -> Hindsight {
    let mut sets = vec![
        "her.sup_val_min=2",
        "her.sup_max_updates=40",
        "her.sup_stop_acc=1.0",
        "her.sup_learning_rate=3e-3",
    ];
    sets.extend_from_slice(extra);
    setup(&sets)
}

fn fill(hs: &mut Hindsight, n: usize) {
    let tok = Tokenizer::default();
    let missions = [
        "pick up the red ball",
        "pick up a key",
        "pick up the blue box",
        "pick up a green object",
        "pick up the purple key",
    ];
    for i in 0..n {
        let k = i % missions.len();
        hs.dsup.add_positive(SupItem {
            obs: vec![(40 * k + 20) as u8; 12 * 56 * 56],
            goal: tok.encode(missions[k]).unwrap(),
        });
    }
}

#[test]
fn training_waits_for_min_pairs_and_stops_at_the_target_accuracy() {
    let mut hs = setup(&["her.sup_min_pairs=10", "her.sup_val_min=1"]);
    fill(&mut hs, 9);
    assert!(!hs.train_supervised(), "trained below sup_min_pairs");
    fill(&mut hs, 11);
    // validation holds 4 pairs (> sup_val_min): a target of 0 is met at once
    let mut stop = setup(&["her.sup_stop_acc=0.0", "her.sup_val_min=1"]);
    fill(&mut stop, 20);
    assert!(stop.train_supervised());
    assert_eq!(stop.state.sup_updates, 0, "no update needed at target 0");
    assert!(hs.train_supervised());
    assert_eq!(
        hs.state.sup_updates, 2,
        "sup_max_updates = 2 in the smoke config"
    );
}

#[test]
fn keep_best_never_lowers_validation_accuracy() {
    let mut hs = forty_updates(&[]);
    fill(&mut hs, 40);
    assert!(hs.train_supervised());
    let a1 = hs.val_accuracy();
    eprintln!(
        "after 40 updates: val accuracy {a1:.3}, restores {}",
        hs.state.sup_restores
    );
    // The validation side holds 5 pairs, so accuracy moves in steps of 0.2
    // and which step 40 tiny updates reach depends on the last bits (0.4
    // with Adam's f32 1 − β₂, 0.2 with PyTorch's 0.001; 0.0 without the
    // guard either way). Any pair right is something the wrecking step below
    // could lose, which is all this test needs.
    assert!(a1 > 0.0, "the generator did not learn: {a1}");
    assert_eq!(a1, hs.state.sup_val_acc);
    // A wrecking step size: every worse update must be undone.
    hs.sup_adam.set_lr(5.0);
    let before = hs.state.sup_restores;
    hs.train_supervised();
    let a2 = hs.val_accuracy();
    eprintln!(
        "after lr 5: val accuracy {a2:.3}, restores {}",
        hs.state.sup_restores
    );
    assert!(
        hs.state.sup_restores > before,
        "no update was undone at lr 5"
    );
    assert!(a2 >= a1, "the guard let accuracy drop: {a1} -> {a2}");
    assert_eq!(a2, hs.state.sup_val_acc);
}

#[test]
fn without_keep_best_every_update_stays() {
    // `paper` ETHER / ETHER+ (Algorithm 2): plain supervised updates, so a
    // wrecking step is kept and the call reports the last update's accuracy.
    let mut hs = forty_updates(&["her.keep_best=false"]);
    fill(&mut hs, 40);
    hs.sup_adam.set_lr(5.0);
    let before = hs.model.params.clone();
    assert!(hs.train_supervised());
    assert_eq!(hs.state.sup_updates, 40);
    assert_eq!(
        hs.state.sup_restores, 0,
        "an update was undone without the guard"
    );
    let moved = before
        .ids()
        .any(|id| before.get(id).data() != hs.model.params.get(id).data());
    assert!(moved, "the updates left the generator as it was");
    assert_eq!(hs.val_accuracy(), hs.state.sup_val_acc);
}
