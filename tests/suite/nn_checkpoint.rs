//! Safetensors checkpoints: round trip of parameters, buffers and Adam state,
//! and every failure mode (missing key, extra key, wrong shape, wrong dtype,
//! truncated or corrupt bytes) returns an error naming the file and the key,
//! without panicking and without touching the model.

use autodiff::{Gradients, Params, Tensor};
use nn::checkpoint::{self, CheckpointError};
use nn::{Adam, AdamConfig};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::collections::BTreeMap;
use std::path::PathBuf;

fn dir(test: &str) -> PathBuf {
    let d = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(format!("nn_checkpoint_{test}"));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A small model: two layers and a BN's buffers; `variant` changes it.
fn model(seed: u64, variant: &str) -> Params {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut p = Params::new();
    p.add(
        "enc.conv0.weight",
        Tensor::normal(&[2, 1, 3, 3], 0.0, 1.0, &mut rng),
    );
    p.add("enc.bn0.weight", Tensor::normal(&[2], 1.0, 0.1, &mut rng));
    p.add("enc.bn0.bias", Tensor::normal(&[2], 0.0, 0.1, &mut rng));
    p.add_buffer(
        "enc.bn0.running_mean",
        Tensor::normal(&[2], 0.0, 1.0, &mut rng),
    );
    p.add_buffer(
        "enc.bn0.running_var",
        Tensor::uniform(&[2], 0.5, 2.0, &mut rng),
    );
    let head_shape: &[usize] = if variant == "wide_head" {
        &[3, 5]
    } else {
        &[3, 4]
    };
    p.add(
        "head.weight",
        Tensor::normal(head_shape, 0.0, 1.0, &mut rng),
    );
    if variant != "no_bias" {
        p.add("head.bias", Tensor::normal(&[3], 0.0, 1.0, &mut rng));
    }
    if variant == "extra" {
        p.add("head.scale", Tensor::ones(&[1]));
    }
    p
}

/// Three Adam steps with deterministic gradients (the BN bias never gets one).
fn trained(seed: u64) -> (Params, Adam) {
    let mut p = model(seed, "");
    let mut opt = Adam::new(AdamConfig::new(1e-2).with_eps(1e-12));
    let mut rng = ChaCha8Rng::seed_from_u64(seed + 100);
    for _ in 0..3 {
        let mut g = Gradients::default();
        for id in p.trainable_ids() {
            if p.name(id) != "enc.bn0.bias" {
                let shape = p.get(id).shape().to_vec();
                g.params
                    .insert(id, Tensor::normal(&shape, 0.0, 1.0, &mut rng));
            }
        }
        opt.step(&mut p, &g);
    }
    (p, opt)
}

fn same_params(a: &Params, b: &Params) -> bool {
    a.len() == b.len()
        && a.ids().all(|id| {
            let j = b.id(a.name(id)).expect("same names");
            a.get(id) == b.get(j) && a.kind(id) == b.kind(j)
        })
}

fn same_adam(p: &Params, a: &Adam, b: &Adam) -> bool {
    p.trainable_ids().all(|id| {
        let za = nn::AdamState::zeros(p.get(id).numel());
        let sa = a.state(id).unwrap_or(&za);
        let sb = b.state(id).unwrap_or(&za);
        sa == sb
    })
}

#[test]
fn round_trip_restores_parameters_buffers_and_adam_state() {
    let d = dir("round_trip");
    let path = d.join("ckpt.safetensors");
    let (p, opt) = trained(1);
    let mut meta = BTreeMap::new();
    meta.insert("learner_step".to_string(), "3".to_string());
    checkpoint::save(&path, &p, Some(&opt), &meta).unwrap();

    let mut q = model(2, "");
    let mut opt2 = Adam::new(*opt.config());
    assert!(!same_params(&p, &q));
    let got_meta = checkpoint::load(&path, &mut q, Some(&mut opt2)).unwrap();
    assert_eq!(got_meta, meta);
    assert!(
        same_params(&p, &q),
        "parameters or buffers differ after loading"
    );
    assert!(
        same_adam(&p, &opt, &opt2),
        "Adam state differs after loading"
    );
    let bias = q.id("enc.bn0.bias").unwrap();
    assert_eq!(opt2.state(bias).unwrap().step, 0);
    assert_eq!(opt2.state(q.id("head.weight").unwrap()).unwrap().step, 3);

    // Training continues identically from the loaded state.
    let (mut p1, mut o1) = (p.clone(), opt.clone());
    let mut g = Gradients::default();
    for id in p1.trainable_ids() {
        g.params.insert(id, Tensor::full(p1.get(id).shape(), 0.3));
    }
    o1.step(&mut p1, &g);
    opt2.step(&mut q, &g);
    assert!(same_params(&p1, &q), "a step after loading diverges");

    // Weights only: the optimiser section is ignored, no temp file left over.
    let mut r = model(3, "");
    checkpoint::load(&path, &mut r, None).unwrap();
    assert!(same_params(&p, &r));
    let names: Vec<_> = std::fs::read_dir(&d)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(names.len(), 1, "left-over files: {names:?}");
}

#[test]
fn entries_held_elsewhere_are_left_out_but_keep_their_optimiser_state() {
    let d = dir("held_elsewhere");
    let (path, full) = (d.join("part.safetensors"), d.join("full.safetensors"));
    let (p, opt) = trained(1);
    let held: Vec<_> = p
        .ids()
        .filter(|&id| p.name(id).starts_with("enc."))
        .collect();
    checkpoint::save_except(&path, &p, Some(&opt), &BTreeMap::new(), &held).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let names = st.names();
    assert!(names.iter().all(|n| !n.starts_with("enc.")), "{names:?}");
    assert!(names.iter().any(|n| *n == "adam.m.enc.conv0.weight"));
    assert!(names.iter().any(|n| *n == "head.weight"));

    // The held entries keep the loader's values, everything else is restored.
    let mut q = model(2, "");
    let mut opt2 = Adam::new(*opt.config());
    checkpoint::load_except(&path, &mut q, Some(&mut opt2), &held).unwrap();
    let q2 = model(2, "");
    for id in q.ids() {
        let want = if held.contains(&id) { &q2 } else { &p };
        assert!(q.get(id) == want.get(id), "{}", q.name(id));
    }
    assert!(same_adam(&p, &opt, &opt2), "Adam state differs");
    // A plain load needs them.
    let err = checkpoint::load(
        &path,
        &mut model(2, ""),
        Some(&mut Adam::new(*opt.config())),
    );
    assert!(
        matches!(err, Err(CheckpointError::MissingKey { .. })),
        "{err:?}"
    );

    // A file that stores them anyway (written by `save`) loads the same way.
    checkpoint::save(&full, &p, Some(&opt), &BTreeMap::new()).unwrap();
    let mut r = model(2, "");
    let mut opt3 = Adam::new(*opt.config());
    checkpoint::load_except(&full, &mut r, Some(&mut opt3), &held).unwrap();
    assert!(same_params(&q, &r) && same_adam(&p, &opt, &opt3));
}

#[test]
fn save_overwrites_atomically() {
    let d = dir("overwrite");
    let path = d.join("ckpt.safetensors");
    let (p, opt) = trained(4);
    checkpoint::save(&path, &model(5, ""), None, &BTreeMap::new()).unwrap();
    checkpoint::save(&path, &p, Some(&opt), &BTreeMap::new()).unwrap();
    let mut q = model(6, "");
    checkpoint::load(&path, &mut q, Some(&mut Adam::new(*opt.config()))).unwrap();
    assert!(same_params(&p, &q));
}

/// Load `path` into a fresh default model (+ Adam if `with_adam`); assert it fails, that the
/// message names the file and `key`, and that nothing was modified.
fn expect_failure(path: &std::path::Path, key: Option<&str>, with_adam: bool) -> CheckpointError {
    expect_failure_of(path, None, key, with_adam)
}

/// As [`expect_failure`], for `bytes` in memory (named `path` in messages)
/// when given: the exhaustive corruption tests would spend minutes writing files.
fn expect_failure_of(
    path: &std::path::Path,
    bytes: Option<&[u8]>,
    key: Option<&str>,
    with_adam: bool,
) -> CheckpointError {
    let mut q = model(9, "");
    let before = q.clone();
    let mut opt = Adam::new(AdamConfig::new(1e-3));
    let adam = with_adam.then_some(&mut opt);
    let result = match bytes {
        Some(b) => checkpoint::load_bytes(path, b, &mut q, adam),
        None => checkpoint::load(path, &mut q, adam),
    };
    let err = result.expect_err("load must fail");
    let msg = err.to_string();
    assert!(
        msg.contains(&path.display().to_string()),
        "message does not name the file: {msg}"
    );
    if let Some(k) = key {
        assert!(
            msg.contains(&format!("`{k}`")),
            "message does not name `{k}`: {msg}"
        );
    }
    assert!(
        same_params(&before, &q),
        "a failed load modified the model ({msg})"
    );
    assert!(
        q.trainable_ids().all(|id| opt.state(id).is_none()),
        "a failed load touched Adam"
    );
    err
}

#[test]
fn missing_key_is_reported() {
    let d = dir("missing");
    let path = d.join("ckpt.safetensors");
    checkpoint::save(&path, &model(1, "no_bias"), None, &BTreeMap::new()).unwrap();
    let err = expect_failure(&path, Some("head.bias"), false);
    assert!(matches!(err, CheckpointError::MissingKey { .. }), "{err}");
    // Weights present but no optimiser section while one is asked for.
    checkpoint::save(&path, &model(1, ""), None, &BTreeMap::new()).unwrap();
    let err = expect_failure(&path, Some("adam.m.enc.conv0.weight"), true);
    assert!(matches!(err, CheckpointError::MissingKey { .. }), "{err}");
}

#[test]
fn extra_key_is_reported() {
    let d = dir("extra");
    let path = d.join("ckpt.safetensors");
    checkpoint::save(&path, &model(1, "extra"), None, &BTreeMap::new()).unwrap();
    let err = expect_failure(&path, Some("head.scale"), false);
    assert!(
        matches!(err, CheckpointError::UnexpectedKey { .. }),
        "{err}"
    );
}

#[test]
fn wrong_shape_is_reported() {
    let d = dir("shape");
    let path = d.join("ckpt.safetensors");
    checkpoint::save(&path, &model(1, "wide_head"), None, &BTreeMap::new()).unwrap();
    let err = expect_failure(&path, Some("head.weight"), false);
    match err {
        CheckpointError::Shape {
            found, expected, ..
        } => {
            assert_eq!(found, vec![3, 5]);
            assert_eq!(expected, vec![3, 4]);
        }
        other => panic!("expected a shape error, got {other}"),
    }
}

/// A safetensors file written by hand from the format's definition: 8-byte
/// little-endian header length, JSON header, raw little-endian data.
fn handmade(entries: &[(String, String, Vec<usize>, Vec<u8>)]) -> Vec<u8> {
    let mut header = String::from(r#"{"__metadata__":{"format":"ether.checkpoint.v1"}"#);
    let mut data = Vec::new();
    for (name, dtype, shape, bytes) in entries {
        let (a, b) = (data.len(), data.len() + bytes.len());
        header.push_str(&format!(
            r#","{name}":{{"dtype":"{dtype}","shape":{shape:?},"data_offsets":[{a},{b}]}}"#
        ));
        data.extend_from_slice(bytes);
    }
    header.push('}');
    let mut out = (header.len() as u64).to_le_bytes().to_vec();
    out.extend_from_slice(header.as_bytes());
    out.extend_from_slice(&data);
    out
}

fn f32_bytes(t: &Tensor) -> Vec<u8> {
    t.data().iter().flat_map(|x| x.to_le_bytes()).collect()
}

#[test]
fn handmade_file_loads_and_wrong_dtype_is_reported() {
    let d = dir("dtype");
    let path = d.join("ckpt.safetensors");
    let src = model(1, "");
    let entries = |dtype_of_head: &str| -> Vec<(String, String, Vec<usize>, Vec<u8>)> {
        src.ids()
            .map(|id| {
                let name = src.name(id);
                let t = src.get(id);
                let dtype = if name == "head.weight" {
                    dtype_of_head
                } else {
                    "F32"
                };
                let mut bytes = f32_bytes(t);
                if dtype == "F64" {
                    bytes = t
                        .data()
                        .iter()
                        .flat_map(|&x| (x as f64).to_le_bytes())
                        .collect();
                }
                (
                    name.to_string(),
                    dtype.to_string(),
                    t.shape().to_vec(),
                    bytes,
                )
            })
            .collect()
    };
    // A valid hand-written file (no checksums: those are optional) loads.
    std::fs::write(&path, handmade(&entries("F32"))).unwrap();
    let mut q = model(2, "");
    checkpoint::load(&path, &mut q, None).unwrap();
    assert!(
        same_params(&src, &q),
        "the reader disagrees with the format"
    );

    for dtype in ["F64", "I32", "F16"] {
        let mut e = entries(dtype);
        if dtype == "F16" {
            // Same byte count as 6 halves would need: 12 elements' worth.
            let t = src.get(src.id("head.weight").unwrap());
            e.iter_mut().find(|x| x.0 == "head.weight").unwrap().3 = f32_bytes(t)[..24].to_vec();
        }
        std::fs::write(&path, handmade(&e)).unwrap();
        let err = expect_failure(&path, Some("head.weight"), false);
        assert!(
            matches!(err, CheckpointError::Dtype { .. }),
            "{dtype}: {err}"
        );
    }
}

#[test]
fn every_truncation_is_an_error() {
    let d = dir("truncated");
    let path = d.join("ckpt.safetensors");
    let (p, opt) = trained(1);
    checkpoint::save(&path, &p, Some(&opt), &BTreeMap::new()).unwrap();
    let full = std::fs::read(&path).unwrap();
    let cut_path = d.join("cut.safetensors");
    for len in 0..full.len() {
        expect_failure_of(&cut_path, Some(&full[..len]), None, true);
    }
    // Cut inside the data: the first key whose bytes are missing is named.
    std::fs::write(&cut_path, &full[..full.len() - 1]).unwrap();
    let err = expect_failure(&cut_path, None, true);
    assert!(
        matches!(err, CheckpointError::Format { key: Some(_), .. }),
        "{err}"
    );
    eprintln!("truncated: {err}");
    std::fs::write(&cut_path, b"").unwrap();
    eprintln!("empty: {}", expect_failure(&cut_path, None, true));
}

#[test]
fn every_flipped_bit_is_an_error() {
    let d = dir("corrupt");
    let path = d.join("ckpt.safetensors");
    let (p, opt) = trained(1);
    let mut meta = BTreeMap::new();
    meta.insert("learner_step".to_string(), "3".to_string());
    checkpoint::save(&path, &p, Some(&opt), &meta).unwrap();
    let full = std::fs::read(&path).unwrap();
    let header_end = 8 + u64::from_le_bytes(full[..8].try_into().unwrap()) as usize;
    let bad = d.join("bad.safetensors");
    let mut kinds = BTreeMap::<&str, usize>::new();
    for i in 0..full.len() {
        for bit in 0..8 {
            let mut b = full.clone();
            b[i] ^= 1 << bit;
            let err = expect_failure_of(&bad, Some(&b), None, true);
            let kind = match err {
                CheckpointError::Format { .. } => "format",
                CheckpointError::Corrupt { .. } => "corrupt",
                CheckpointError::MissingKey { .. } => "missing",
                CheckpointError::UnexpectedKey { .. } => "unexpected",
                CheckpointError::Shape { .. } => "shape",
                CheckpointError::Dtype { .. } => "dtype",
                CheckpointError::Io { .. } => "io",
            };
            *kinds.entry(kind).or_default() += 1;
            if i >= header_end {
                // A flipped data byte: the tensor holding it is named.
                assert!(
                    matches!(&err, CheckpointError::Corrupt { key, .. } if !key.starts_with("__")),
                    "data byte {i}: {err}"
                );
            }
        }
    }
    eprintln!(
        "{} single-bit flips of a {}-byte checkpoint, all rejected: {kinds:?}",
        full.len() * 8,
        full.len()
    );
    // And through the file system once: one flipped data byte.
    let mut b = full.clone();
    b[header_end + 5] ^= 0x10;
    std::fs::write(&bad, &b).unwrap();
    // safetensors lays tensors out sorted by name: bytes 0..8 are `adam.m.enc.bn0.bias`.
    let err = expect_failure(&bad, Some("adam.m.enc.bn0.bias"), true);
    assert!(matches!(err, CheckpointError::Corrupt { .. }), "{err}");
}

#[test]
fn unreadable_path_is_an_io_error() {
    let d = dir("io");
    let mut q = model(1, "");
    let err = checkpoint::load(&d.join("nope.safetensors"), &mut q, None).unwrap_err();
    assert!(matches!(err, CheckpointError::Io { .. }), "{err}");
    assert!(err.to_string().contains("nope.safetensors"));
    let err = checkpoint::save(&d.join("no/such/dir/x"), &q, None, &BTreeMap::new()).unwrap_err();
    assert!(matches!(err, CheckpointError::Io { .. }), "{err}");
}
