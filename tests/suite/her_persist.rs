//! The hindsight agents' checkpoint files (`ether/her/persist.rs`): a
//! checkpoint in the format of the binaries before it (`her.bin`,
//! `generator_rg.safetensors` holding the generator a second time, a bare
//! `her.json`) still resumes, to the metrics of an uninterrupted run, and is
//! rewritten in the new format. The old files are made here by
//! [`write_legacy`], the old writer kept as test code: an ETHER+ smoke
//! checkpoint is ~31 MB, too big for a fixture.

use crate::common::{resume_train, smoke_train, stderr, TmpDir};
use autodiff::Params;
use ether::config::{paper_config, Config};
use ether::her::Hindsight;
use ether::r2d2::network::AgentNet;
use rand::SeedableRng;
use std::collections::BTreeMap;
use std::path::Path;

fn put_u64(o: &mut Vec<u8>, v: u64) {
    o.extend_from_slice(&v.to_le_bytes());
}

fn put_goal(o: &mut Vec<u8>, g: &[u32]) {
    o.extend(g.iter().map(|&w| w as u8));
}

/// The run in `dir`'s hindsight state, loaded from its checkpoint.
fn load_hindsight(dir: &Path) -> Hindsight {
    let cfg = Config::load(Some(&dir.join("config.toml")), &[]).expect("config.toml");
    let in_channels = 3 * paper_config(&cfg).frame_stack;
    let mut online = Params::new();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    AgentNet::new(
        &cfg.net,
        in_channels,
        cfg.env.obs_size,
        &mut online,
        "r2d2",
        &mut rng,
    );
    let n = cfg.env.num_actors;
    let mut her = Hindsight::new(&cfg, &online, in_channels, n).expect("a hindsight agent");
    her.load(&dir.join("checkpoint")).expect("checkpoint loads");
    her
}

/// `Hindsight::save` as the binaries before `her/persist.rs` wrote it,
/// byte for byte (right after a load, `her.state` holds the RNG positions).
fn write_legacy(her: &Hindsight, ck: &Path) {
    let meta = BTreeMap::new();
    let gen =
        |f: &str, adam| nn::checkpoint::save(&ck.join(f), &her.model.params, Some(adam), &meta);
    gen("generator.safetensors", &her.sup_adam).unwrap();
    gen("generator_rg.safetensors", &her.model.adam).unwrap();
    let mut o = b"HERSNAP2".to_vec();
    let p = her.dsup.parts();
    let items = |o: &mut Vec<u8>, items: &[ether::her::dsup::SupItem]| {
        put_u64(o, items.len() as u64);
        for it in items {
            put_u64(o, it.obs.len() as u64);
            o.extend_from_slice(&it.obs);
            put_goal(o, &it.goal);
        }
    };
    items(&mut o, &p.train);
    put_u64(&mut o, p.train_head as u64);
    put_u64(&mut o, p.priorities.len() as u64);
    for x in &p.priorities {
        o.extend_from_slice(&x.to_le_bytes());
    }
    o.extend_from_slice(&p.max_priority.to_le_bytes());
    items(&mut o, &p.val);
    put_u64(&mut o, p.val_head as u64);
    put_u64(&mut o, p.positives);
    let d = her.drg.as_ref().expect("ETHER+ has D_RG");
    o.push(1);
    let (obs, goals, views, head) = d.parts();
    put_u64(&mut o, goals.len() as u64);
    o.extend_from_slice(obs);
    for (g, v) in goals.iter().zip(views) {
        put_goal(&mut o, g);
        o.extend_from_slice(v);
    }
    put_u64(&mut o, head as u64);
    let (ids, next) = d.episode_ids();
    for &e in ids {
        put_u64(&mut o, e);
    }
    put_u64(&mut o, next);
    put_u64(&mut o, her.steps.len() as u64);
    for s in &her.steps {
        put_u64(&mut o, s.len() as u64);
        for st in s {
            o.extend_from_slice(&st.view);
            match st.picked {
                None => o.extend_from_slice(&[0, 0]),
                Some(obj) => o.extend_from_slice(&[obj.kind.idx(), obj.color.idx()]),
            }
        }
    }
    std::fs::write(ck.join("her.bin"), &o).unwrap();
    let json = serde_json::to_string_pretty(&her.state).unwrap();
    std::fs::write(ck.join("her.json"), json).unwrap();
}

#[test]
fn an_old_format_checkpoint_resumes_exactly_and_is_rewritten_in_the_new_one() {
    let r = TmpDir::new("ether-her-persist", "reference");
    let o = smoke_train("ether+", &r, &["--budget", "480"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let want = std::fs::read_to_string(r.join("metrics.jsonl")).unwrap();

    let a = TmpDir::new("ether-her-persist", "legacy");
    let o = smoke_train("ether+", &a, &["--budget", "240"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let ck = a.join("checkpoint");
    let her = load_hindsight(&a);
    std::fs::remove_file(ck.join("her.safetensors")).unwrap();
    write_legacy(&her, &ck);
    // The old files alone load to the same state: saving it again gives
    // the new format's files byte for byte.
    let again = TmpDir::new("ether-her-persist", "again");
    let fresh = TmpDir::new("ether-her-persist", "fresh");
    std::fs::create_dir_all(&*again).unwrap();
    std::fs::create_dir_all(&*fresh).unwrap();
    load_hindsight(&a).save(&again).unwrap();
    her.save(&fresh).unwrap();
    for f in ["her.json", "her.safetensors"] {
        let read = |d: &Path| std::fs::read(d.join(f)).unwrap();
        assert!(
            read(&again) == read(&fresh),
            "{f} after the legacy reader differs"
        );
    }

    let o = resume_train(&a, &["--budget", "480"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let got = std::fs::read_to_string(a.join("metrics.jsonl")).unwrap();
    assert!(want.contains("rg/accuracy") && want.contains("her/sup_updates"));
    assert_eq!(got, want, "resumed from the old format, ETHER+ differs");
    for (f, there) in [
        ("her.safetensors", true),
        ("her.bin", false),
        ("generator_rg.safetensors", false),
    ] {
        assert_eq!(ck.join(f).exists(), there, "{f} after the resume");
    }
}
