//! Hindsight relabelling against ground truth (spec §3.6, §7.3–7.9): the
//! oracle predicate's rewards agree with the verifier (the mission grammar's
//! description matching the picked object) on every relabelled goal; the
//! `final_only`, `derived` and `listener` predicates on cases with known
//! answers; `future-k` copies end at their cuts. Episodes come from the
//! real env under a pickup-heavy random policy; the networks are the smoke
//! sizes.

use autodiff::Params;
use ether::config::{Config, FeedbackConfig};
use ether::env::mission::Description;
use ether::env::tokenizer::{Tokenizer, GOAL_LEN};
use ether::env::vec_env::VecEnv;
use ether::env::world::Obj;
use ether::env::wrappers::{Outcome, PaperConfig};
use ether::her::relabel::{self, Oracle};
use ether::her::{preset_sets, AgentKind, Gate, Hindsight, Preset};
use ether::logging::Logger;
use ether::r2d2::network::AgentNet;
use ether::r2d2::replay::Transition;
use ether::rg::{Candidates, CoMode};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::path::PathBuf;

fn smoke_cfg(agent: AgentKind, sets: &[&str]) -> Config {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("configs/smoke.toml");
    let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
    let pre = preset_sets(agent, Preset::Paper, None).unwrap();
    Config::load_with_preset(&pre, Some(&p), &sets).unwrap()
}

/// One finished episode: transitions with feedbacks, final observation, outcome, picked objects.
struct Episode {
    ep: Vec<Transition>,
    fin: Vec<f32>,
    success: bool,
    outcome: Option<Outcome>,
    picked: Vec<Option<Obj>>,
}

/// Run one env under a random policy that picks up often, recording the
/// hindsight step info into `hs` (actor 0), until `count` episodes ended.
fn episodes(cfg: &Config, hs: &mut Hindsight, count: usize, seed: u64) -> Vec<Episode> {
    let pc = PaperConfig {
        time_limit: Some(cfg.env.max_steps),
        obs_size: cfg.env.obs_size,
        ..PaperConfig::default()
    };
    let mut env = VecEnv::new(pc, 1, seed);
    let ol = env.obs_len();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (mut obs, mut goal) = (vec![0.0f32; ol], vec![0u32; GOAL_LEN]);
    let mut out = Vec::new();
    let mut cur: Vec<Transition> = Vec::new();
    let mut picked = Vec::new();
    while out.len() < count {
        env.write_obs(&mut obs);
        env.write_goals(&mut goal);
        let a = if rng.random::<f32>() < 0.3 {
            3
        } else {
            rng.random_range(0..3)
        };
        let st = env.step(&[a]).clone();
        let mut g = [0u8; GOAL_LEN];
        for (o, &w) in g.iter_mut().zip(&goal) {
            *o = w as u8;
        }
        cur.push(Transition {
            obs: obs.iter().map(|&v| (v * 255.0).round() as u8).collect(),
            goal: g,
            prev_action: 0,
            prev_reward: 0.0,
            action: a as u8,
            reward: st.reward[0] as f32,
            done: st.done[0],
            state_h: vec![],
            state_c: vec![],
        });
        picked.push(st.picked[0]);
        let view = if st.done[0] {
            env.final_symbolic(0).to_vec()
        } else {
            env.env(0).symbolic().to_vec()
        };
        hs.record_step(0, &view, st.picked[0]);
        if st.done[0] {
            let mut fin = vec![0.0f32; ol];
            env.write_final_obs(0, &mut fin);
            let flags: Vec<bool> = cur.iter().map(|t| t.reward > 0.0).collect();
            let fb = ether::r2d2::feedback::feedbacks(&flags, &cfg.feedback, cfg.env.max_steps);
            for (t, f) in cur.iter_mut().zip(fb) {
                t.reward = f;
            }
            out.push(Episode {
                ep: std::mem::take(&mut cur),
                fin,
                success: *flags.last().unwrap(),
                outcome: st.outcome[0],
                picked: std::mem::take(&mut picked),
            });
        }
    }
    out
}

/// The verifier's answer, independent of [`Oracle`]: the goal decodes to a
/// mission of the level's grammar whose description fits the object.
fn verifier(tok: &Tokenizer, goal: &[u32; GOAL_LEN], obj: Obj) -> bool {
    Description::parse(&tok.decode(goal)).is_ok_and(|(d, _)| d.matches(obj))
}

fn hindsight(cfg: &Config) -> (Hindsight, Params) {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let mut p = Params::new();
    AgentNet::new(&cfg.net, 12, cfg.env.obs_size, &mut p, "r2d2", &mut rng);
    (Hindsight::new(cfg, &p, 12, 1).expect("hindsight agent"), p)
}

fn goal_u32(g: &[u8; GOAL_LEN]) -> [u32; GOAL_LEN] {
    g.map(u32::from)
}

#[test]
fn oracle_rewards_agree_with_the_verifier() {
    let tok = Tokenizer::default();
    let oracle = Oracle::new(&tok);
    let fb = FeedbackConfig::default();
    let missions: Vec<[u32; GOAL_LEN]> = ether::env::mission::Mission::all_strings()
        .iter()
        .map(|m| tok.encode(m).unwrap())
        .chain([[5; GOAL_LEN], [0; GOAL_LEN]])
        .collect();
    let cfg = smoke_cfg(AgentKind::Higher, &[]);
    let (mut hs, _) = hindsight(&cfg);
    let eps = episodes(&cfg, &mut hs, 40, 3);
    let mut checked = (0, 0);
    for e in eps
        .iter()
        .filter(|e| e.outcome == Some(Outcome::WrongPickup))
    {
        let t = e.ep.len();
        for g in &missions {
            let ok = oracle.steps(g, &e.picked);
            let copy = relabel::relabelled_copy(&e.ep, t - 1, g, &ok, &fb, 40, true);
            for (k, tr) in copy.iter().enumerate() {
                let want = e.picked[k].is_some_and(|o| verifier(&tok, g, o));
                assert_eq!(tr.reward > 0.0, want, "goal {:?} step {k}", tok.decode(g));
                assert_eq!(goal_u32(&tr.goal), *g);
                checked.0 += usize::from(want);
                checked.1 += 1;
            }
        }
    }
    eprintln!(
        "oracle vs verifier: {} success steps of {} checked",
        checked.0, checked.1
    );
    assert!(checked.0 > 10, "no relabelled success was checked");
}

#[test]
fn oracle_agent_copies_match_the_verifier_on_their_own_goals() {
    // HIGhER paper preset (oracle predicate), gate open; the untrained
    // generator's goals are whatever it decodes.
    let cfg = smoke_cfg(AgentKind::Higher, &["her.predicate=\"oracle\""]);
    let tok = Tokenizer::default();
    let (mut hs, online) = hindsight(&cfg);
    let mut rec = hindsight(&cfg).0;
    let eps = episodes(&cfg, &mut rec, 30, 5);
    let mut copies = 0;
    for e in &eps {
        for p in &e.picked {
            hs.record_step(0, &[0u8; ether::env::view::VIEW_BYTES], *p);
        }
        let cs = hs.end_of_episode(0, &e.ep, &e.fin, e.success, e.outcome, &online);
        assert_eq!(cs.is_empty(), e.outcome != Some(Outcome::WrongPickup));
        for c in cs {
            copies += 1;
            assert_eq!(c.len(), e.ep.len());
            let g = goal_u32(&c[0].goal);
            for (k, tr) in c.iter().enumerate() {
                let want = e.picked[k].is_some_and(|o| verifier(&tok, &g, o));
                assert_eq!(tr.reward > 0.0, want);
                assert_eq!(tr.done, e.ep[k].done);
            }
        }
    }
    assert!(copies > 0, "no episode was relabelled");
}

#[test]
fn final_only_derived_and_listener_copies_succeed_where_expected() {
    for (pred, agent) in [
        ("final_only", AgentKind::Ether),
        ("derived", AgentKind::HigherPlus),
        ("listener", AgentKind::Ether),
    ] {
        let cfg = smoke_cfg(
            agent,
            &[&format!("her.predicate=\"{pred}\""), "her.gate=\"always\""],
        );
        let (mut hs, online) = hindsight(&cfg);
        let mut rec = hindsight(&cfg).0;
        let eps = episodes(&cfg, &mut rec, 20, 7);
        let mut n = 0;
        for e in &eps {
            for p in &e.picked {
                hs.record_step(0, &[0u8; ether::env::view::VIEW_BYTES], *p);
            }
            for c in hs.end_of_episode(0, &e.ep, &e.fin, e.success, e.outcome, &online) {
                n += 1;
                let t = c.len();
                // the copy's last step is the one its goal was decoded from:
                // derived and listener predicates accept it by construction
                assert!(c[t - 1].reward > 0.0, "{pred}: last step not a success");
                let want_last = 1.0 - (t - 1) as f32 / 40.0;
                assert!(
                    (c[t - 1].reward - want_last).abs() < 1e-6,
                    "{pred}: shaping"
                );
                if pred == "final_only" {
                    assert!(c[..t - 1].iter().all(|s| s.reward == -1.0), "final_only");
                }
                if pred == "derived" {
                    // success exactly where the greedy description of s_{t+1} equals the goal
                    let g = goal_u32(&c[0].goal);
                    let succ: Vec<Vec<u8>> = (0..t)
                        .map(|k| {
                            if k + 1 < t {
                                e.ep[k + 1].obs.clone()
                            } else {
                                e.fin.iter().map(|&v| (v * 255.0).round() as u8).collect()
                            }
                        })
                        .collect();
                    let refs: Vec<&[u8]> = succ.iter().map(|s| s.as_slice()).collect();
                    let dec = hs.decode(&refs);
                    for (k, tr) in c.iter().enumerate() {
                        assert_eq!(tr.reward > 0.0, dec[k] == g, "derived step {k}");
                    }
                }
            }
        }
        assert!(n > 0, "{pred}: nothing relabelled");
    }
}

#[test]
fn future_k_copies_end_at_distinct_cuts() {
    let cfg = smoke_cfg(
        AgentKind::Ether,
        &[
            "her.strategy=\"future\"",
            "her.future_k=4",
            "her.gate=\"always\"",
        ],
    );
    let (mut hs, online) = hindsight(&cfg);
    let mut rec = hindsight(&cfg).0;
    let eps = episodes(&cfg, &mut rec, 20, 9);
    let mut n = 0;
    for e in &eps {
        for p in &e.picked {
            hs.record_step(0, &[0u8; ether::env::view::VIEW_BYTES], *p);
        }
        let cs = hs.end_of_episode(0, &e.ep, &e.fin, e.success, e.outcome, &online);
        if cs.is_empty() {
            continue;
        }
        n += 1;
        let t = e.ep.len();
        let lens: Vec<usize> = cs.iter().map(|c| c.len()).collect();
        assert_eq!(lens[0], t, "the first cut is the last step");
        assert_eq!(lens.len(), 4.min(t));
        let mut sorted = lens.clone();
        sorted.sort();
        sorted.dedup();
        assert_eq!(sorted.len(), lens.len(), "cuts not distinct: {lens:?}");
        for c in &cs {
            assert!(
                c.last().unwrap().done,
                "a copy must end terminal at its cut"
            );
            assert!(c[..c.len() - 1].iter().all(|s| !s.done));
            for (k, s) in c.iter().enumerate() {
                assert_eq!(s.obs, e.ep[k].obs, "copies keep the original steps");
            }
        }
    }
    assert!(n > 0);
}

#[test]
fn higher_pp_negatives_go_to_the_training_side() {
    let cfg = smoke_cfg(
        AgentKind::HigherPlusPlus,
        &["her.n_neg=3", "her.sup_train_capacity=4000"],
    );
    assert_eq!(cfg.her.n_neg, 3);
    let (mut hs, online) = hindsight(&cfg);
    let mut rec = hindsight(&cfg).0;
    let eps = episodes(&cfg, &mut rec, 60, 11);
    let mut want_neg = 0;
    let mut successes = 0;
    for e in &eps {
        for p in &e.picked {
            hs.record_step(0, &[0u8; ether::env::view::VIEW_BYTES], *p);
        }
        hs.end_of_episode(0, &e.ep, &e.fin, e.success, e.outcome, &online);
        if e.success {
            successes += 1;
            want_neg += 3.min(e.ep.len());
        }
    }
    assert!(successes > 0, "no success in 60 random episodes");
    let eos = [0u32; GOAL_LEN];
    let neg = (0..hs.dsup.train_len())
        .filter(|&i| hs.dsup.train_item(i).goal == eos)
        .count();
    assert_eq!(neg, want_neg);
    assert!(
        hs.dsup.val().iter().all(|it| it.goal != eos),
        "a negative in validation"
    );
    assert_eq!(hs.dsup.len(), successes + want_neg);
}

fn preset_cfg(agent: AgentKind, preset: Preset, file: bool, sets: &[&str]) -> Config {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("configs/smoke.toml");
    let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
    let pre = preset_sets(agent, preset, None).unwrap();
    Config::load_with_preset(&pre, file.then_some(p.as_path()), &sets).unwrap()
}

#[test]
fn paper_preset_keys_of_issue_29_and_repro_unchanged() {
    for agent in [AgentKind::Ether, AgentKind::EtherPlus] {
        let paper = preset_cfg(agent, Preset::Paper, false, &[]);
        assert_eq!(paper.her.gate, Gate::RgValAcc);
        assert_eq!(paper.her.gate_threshold, 0.25);
        assert!(paper.her.relabel_timeouts);
        assert!(!paper.rg.semantic_prior);
        assert_eq!(paper.rg.candidates, Candidates::Batch);
        assert!(!paper.her.rg_supervised_in_epoch);
        assert!(!paper.her.keep_best);
        let repro = preset_cfg(agent, Preset::Repro, false, &[]);
        assert_eq!(repro.her.gate, Gate::Always);
        assert!(!repro.her.relabel_timeouts);
        assert!(repro.rg.semantic_prior);
        assert_eq!(repro.rg.candidates, Candidates::Sampled);
        assert!(repro.her.rg_supervised_in_epoch);
        assert!(repro.her.keep_best);
        assert_eq!(
            paper.rg.cooccurrence != CoMode::Off,
            agent == AgentKind::EtherPlus
        );
    }
    // the HIGhER family keeps its own gate and no timeouts
    let h = preset_cfg(AgentKind::Higher, Preset::Paper, false, &[]);
    assert_eq!((h.her.gate, h.her.gate_threshold), (Gate::SupValAcc, 0.2));
    assert!(!h.her.relabel_timeouts);
    assert!(h.her.keep_best);
}

#[test]
fn paper_gate_opens_at_the_threshold_and_is_logged_per_block() {
    // the smoke file sets the threshold to 0; put the paper's back
    let cfg = smoke_cfg(AgentKind::Ether, &["her.gate_threshold=0.25"]);
    let (mut hs, _) = hindsight(&cfg);
    hs.state.rg_val_acc = 0.2499;
    hs.state.sup_val_acc = 1.0;
    assert!(!hs.gate_open(), "gate open below 0.25");
    assert_eq!(hs.gate_reading(), Some(0.2499));
    hs.state.rg_val_acc = 0.25;
    assert!(hs.gate_open(), "gate shut at 0.25");
    let dir = std::env::temp_dir().join(format!("ether-gate-log-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let mut log = Logger::open(&dir, false).unwrap();
    hs.record_block(&hs.state.block.clone(), &mut log);
    log.dump(7).unwrap();
    let row = &log.history().last().unwrap().1;
    assert_eq!(row["her/gate_open"], 1.0);
    assert_eq!(row["her/gate_reading"], 0.25);
    assert_eq!(row["her/rg_val_acc"], 0.25);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn timeouts_are_relabelled_in_paper_and_not_in_repro() {
    for (preset, want) in [(Preset::Paper, true), (Preset::Repro, false)] {
        // gate open in both (smoke threshold 0 for paper, `always` in repro)
        let cfg = preset_cfg(AgentKind::Ether, preset, true, &[]);
        let (mut hs, online) = hindsight(&cfg);
        let mut rec = hindsight(&cfg).0;
        let eps = episodes(&cfg, &mut rec, 6, 13);
        let mut copies = 0;
        for e in &eps {
            for p in &e.picked {
                hs.record_step(0, &[0u8; ether::env::view::VIEW_BYTES], *p);
            }
            let c = hs.end_of_episode(0, &e.ep, &e.fin, false, Some(Outcome::Timeout), &online);
            copies += c.len();
        }
        let b = &hs.state.block;
        assert_eq!(b.episodes, 6);
        if want {
            assert_eq!((b.eligible, b.relabelled), (6, 6), "{preset:?}");
            assert!(copies >= 6, "{preset:?}: {copies} copies");
        } else {
            assert_eq!((b.eligible, copies), (0, 0), "{preset:?}");
        }
    }
}
