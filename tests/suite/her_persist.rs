//! The hindsight agents' checkpoint files (`ether/her/persist.rs`): a
//! checkpoint in the format of the binaries before it (`her.bin`,
//! `generator_rg.safetensors` holding the generator a second time, a bare
//! `her.json`), and one whose `generator.safetensors` still holds the
//! encoder shared with the agent (main at ab75962), still resume, to the
//! metrics of an uninterrupted run, and are rewritten in the new format,
//! which stores the shared encoder once. The old files are made here by
//! [`write_legacy`] and [`write_generator_with_encoder`], the old writers
//! kept as test code: an ETHER+ smoke checkpoint is ~31 MB, too big for a
//! fixture.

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

/// The run in `dir`'s agent parameters and hindsight state, loaded from
/// its checkpoint.
fn load_hindsight(dir: &Path) -> (Params, Hindsight) {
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
    let ck = dir.join("checkpoint");
    nn::checkpoint::load(&ck.join("online.safetensors"), &mut online, None).unwrap();
    let n = cfg.env.num_actors;
    let mut her = Hindsight::new(&cfg, &online, in_channels, n).expect("a hindsight agent");
    her.load(&ck, &online).expect("checkpoint loads");
    (online, her)
}

/// `generator.safetensors` as main at ab75962 wrote it: every generator
/// entry, the shared encoder included, with the supervised optimiser. The
/// encoder there was the generator's copy from its last training call, older
/// than the agent's; `stale` stands in for it.
fn write_generator_with_encoder(her: &Hindsight, stale: &Params, ck: &Path) {
    let mut params = her.model.params.clone();
    for id in params.ids().collect::<Vec<_>>() {
        if params.name(id).starts_with("encoder.") {
            params.set(id, stale.get(id).clone());
        }
    }
    let path = ck.join("generator.safetensors");
    nn::checkpoint::save(&path, &params, Some(&her.sup_adam), &BTreeMap::new()).unwrap();
}

/// The tensor names in a safetensors file.
fn keys(path: &Path) -> Vec<String> {
    let bytes = std::fs::read(path).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    st.names().into_iter().cloned().collect()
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

/// The metrics of an uninterrupted 480-observation ETHER+ smoke run, and
/// the folder of one stopped at 240 with a checkpoint.
fn reference_and_half(prefix: &str) -> (String, TmpDir) {
    let r = TmpDir::new(prefix, "reference");
    let o = smoke_train("ether+", &r, &["--budget", "480"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let want = std::fs::read_to_string(r.join("metrics.jsonl")).unwrap();
    let a = TmpDir::new(prefix, "half");
    let o = smoke_train("ether+", &a, &["--budget", "240"]);
    assert!(o.status.success(), "{}", stderr(&o));
    (want, a)
}

#[test]
fn an_old_format_checkpoint_resumes_exactly_and_is_rewritten_in_the_new_one() {
    let (want, a) = reference_and_half("ether-her-persist");
    let ck = a.join("checkpoint");
    let (_, her) = load_hindsight(&a);
    std::fs::remove_file(ck.join("her.safetensors")).unwrap();
    write_legacy(&her, &ck);
    // The old files alone load to the same state: saving it again gives
    // the new format's files byte for byte.
    let again = TmpDir::new("ether-her-persist", "again");
    let fresh = TmpDir::new("ether-her-persist", "fresh");
    std::fs::create_dir_all(&*again).unwrap();
    std::fs::create_dir_all(&*fresh).unwrap();
    load_hindsight(&a).1.save(&again).unwrap();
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

#[test]
fn the_shared_encoder_is_saved_once_and_a_checkpoint_holding_it_twice_resumes_exactly() {
    let (want, a) = reference_and_half("ether-her-shared");
    let ck = a.join("checkpoint");
    // Saved once: the values in online.safetensors only, the generator's
    // own optimiser moments for them in generator.safetensors.
    let gen = keys(&ck.join("generator.safetensors"));
    assert!(!gen.iter().any(|k| k.starts_with("encoder.")), "{gen:?}");
    assert!(gen.iter().any(|k| k == "adam.m.encoder.conv0.weight"));
    assert!(gen.iter().any(|k| k == "speaker.gru.w_ih"));
    assert!(keys(&ck.join("online.safetensors")).contains(&"r2d2.encoder.conv0.weight".into()));
    // The load rebuilds the sharing: the generator reads the agent's encoder.
    let (online, her) = load_hindsight(&a);
    let p = &her.model.params;
    let shared: Vec<_> = p
        .ids()
        .filter(|&id| p.name(id).starts_with("encoder."))
        .collect();
    assert_eq!(shared.len(), 15, "3 convs, 3 BNs with 2 buffers each");
    for &id in &shared {
        let agent = online.id(&format!("r2d2.{}", p.name(id))).unwrap();
        assert!(p.get(id) == online.get(agent), "{}", p.name(id));
    }

    // The format of main at ab75962, its stale encoder copy included.
    let cfg = Config::load(Some(&a.join("config.toml")), &[]).unwrap();
    let in_channels = 3 * paper_config(&cfg).frame_stack;
    let stale = Hindsight::new(&cfg, &online, in_channels, cfg.env.num_actors)
        .unwrap()
        .model
        .params;
    assert!(shared.iter().any(|&id| stale.get(id) != p.get(id)));
    write_generator_with_encoder(&her, &stale, &ck);
    let (_, again) = load_hindsight(&a);
    for &id in &shared {
        assert!(again.model.params.get(id) == p.get(id), "{}", p.name(id));
    }
    let o = resume_train(&a, &["--budget", "480"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let got = std::fs::read_to_string(a.join("metrics.jsonl")).unwrap();
    assert_eq!(
        got, want,
        "resumed from a generator holding the encoder, ETHER+ differs"
    );
    let gen = keys(&ck.join("generator.safetensors"));
    assert!(
        !gen.iter().any(|k| k.starts_with("encoder.")),
        "rewritten: {gen:?}"
    );
}

#[test]
fn higher_keeps_its_own_encoder_in_the_generator_file() {
    let a = TmpDir::new("ether-her-own", "run");
    let o = smoke_train("higher", &a, &["--budget", "240"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let gen = keys(&a.join("checkpoint").join("generator.safetensors"));
    assert!(gen.iter().any(|k| k == "encoder.conv0.weight"), "{gen:?}");
}
