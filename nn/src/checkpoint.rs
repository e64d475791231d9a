//! Checkpoints in the safetensors format: parameters, buffers and the Adam
//! state of one [`Params`], written atomically and loaded all-or-nothing.
//!
//! Layout of a file (all tensors little-endian F32):
//! - `<name>` for every parameter and buffer (dotted names, e.g.
//!   `r2d2.core.lstm.w_ih`, `enc.bn0.running_mean`), except those
//!   [`save_except`] was told another file holds;
//! - `adam.m.<name>`, `adam.v.<name>` for every trainable parameter when an
//!   optimiser is saved (zeros for a parameter that has not stepped yet);
//! - header metadata: `format` = [`FORMAT`], `adam.config` (JSON, informative),
//!   `adam.step.<name>` (decimal step count), `checksum.<key>` (16 hex digits
//!   of a 64-bit hash of the key's bytes, so corrupt bytes inside a tensor
//!   are caught), `checksum.__header__` (the same hash over a canonical form
//!   of every tensor's name, dtype and shape and every other metadata entry,
//!   so a flipped header byte that still parses is caught too), and the
//!   caller's own entries as `meta.<key>`. No other metadata entry is accepted.
//!
//! Loading reads and validates the whole file — format, every key present
//! and no extra one, dtype, shape, checksum, step counters — before it writes
//! anything into the model, so a failed load leaves the model and optimiser
//! exactly as they were. Every failure is a [`CheckpointError`] naming the
//! file and, where one is to blame, the key.
//!
//! To add state to checkpoints (another optimiser, a new section): give its
//! keys a reserved prefix like `adam.`, write them in [`save`], and extend the
//! expected-key set in [`load`] so missing and extra keys stay errors.

use crate::optim::{Adam, AdamState};
use autodiff::{ParamId, ParamKind, Params, Tensor};
use safetensors::tensor::{Dtype, TensorView};
use safetensors::SafeTensors;
use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};

/// Value of the `format` metadata entry written by [`save`].
pub const FORMAT: &str = "ether.checkpoint.v1";

const ADAM_M: &str = "adam.m.";
const ADAM_V: &str = "adam.v.";
const ADAM_STEP: &str = "adam.step.";
const ADAM_CONFIG: &str = "adam.config";
const CHECKSUM: &str = "checksum.";
const USER: &str = "meta.";
const HEADER_CHECKSUM: &str = "checksum.__header__";

/// Why a checkpoint could not be written or read. Every variant names the
/// file; those caused by one entry name its key (`__metadata__.<entry>` for
/// header metadata).
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("checkpoint {}: cannot {action}: {source}", path.display())]
    Io {
        path: PathBuf,
        action: &'static str,
        #[source]
        source: std::io::Error,
    },
    #[error("checkpoint {}: not a valid safetensors file{}: {reason}", path.display(), key_suffix(key))]
    Format {
        path: PathBuf,
        key: Option<String>,
        reason: String,
    },
    #[error("checkpoint {}: key `{key}` is missing (the model expects it)", path.display())]
    MissingKey { path: PathBuf, key: String },
    #[error("checkpoint {}: key `{key}` is not part of the model", path.display())]
    UnexpectedKey { path: PathBuf, key: String },
    #[error("checkpoint {}: key `{key}` has shape {found:?}, the model expects {expected:?}", path.display())]
    Shape {
        path: PathBuf,
        key: String,
        found: Vec<usize>,
        expected: Vec<usize>,
    },
    #[error("checkpoint {}: key `{key}` has dtype {found}, expected F32", path.display())]
    Dtype {
        path: PathBuf,
        key: String,
        found: String,
    },
    #[error("checkpoint {}: key `{key}` is corrupt: {reason}", path.display())]
    Corrupt {
        path: PathBuf,
        key: String,
        reason: String,
    },
}

fn key_suffix(key: &Option<String>) -> String {
    match key {
        Some(k) => format!(" (key `{k}`)"),
        None => String::new(),
    }
}

/// A 64-bit hash of `bytes`: FNV-1a's multiply over little-endian u64 words.
/// Each step is a bijection of the running state, so any change confined to
/// one word always changes the result; that is all corruption detection needs.
fn checksum(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325 ^ bytes.len() as u64;
    for chunk in bytes.chunks(8) {
        let mut w = [0u8; 8];
        w[..chunk.len()].copy_from_slice(chunk);
        h = (h ^ u64::from_le_bytes(w)).wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

/// [`checksum`] of a canonical form of the header: tensors sorted by name
/// with dtype and shape, then metadata sorted by key, without the header
/// checksum itself. Offsets are left out: a wrong offset already changes the
/// bytes a tensor's own checksum covers.
fn header_checksum<'a>(
    tensors: impl Iterator<Item = (&'a str, Dtype, &'a [usize])>,
    metadata: &HashMap<String, String>,
) -> u64 {
    let mut t: Vec<_> = tensors.collect();
    t.sort_by(|a, b| a.0.cmp(b.0));
    let mut canon = String::new();
    for (name, dtype, shape) in t {
        canon.push_str(&format!("{name}\0{dtype:?}\0{shape:?}\0"));
    }
    let mut md: Vec<_> = metadata
        .iter()
        .filter(|(k, _)| k.as_str() != HEADER_CHECKSUM)
        .collect();
    md.sort();
    for (k, v) in md {
        canon.push_str(&format!("{k}\0{v}\0"));
    }
    checksum(canon.as_bytes())
}

fn to_bytes(data: &[f32]) -> Vec<u8> {
    data.iter().flat_map(|x| x.to_le_bytes()).collect()
}

fn from_bytes(bytes: &[u8]) -> Vec<f32> {
    bytes
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect()
}

/// Write `params` (parameters and buffers), optionally `adam`'s state, and
/// the caller's `meta` entries to `path`, atomically: a temporary file in the
/// same directory is written, fsynced and renamed over `path`, so a crash
/// leaves either the old or the new checkpoint.
///
/// # Errors
/// [`CheckpointError::Io`] if the directory is not writable.
///
/// # Panics
/// If a parameter name uses a reserved prefix (`adam.`), a programming error.
pub fn save(
    path: &Path,
    params: &Params,
    adam: Option<&Adam>,
    meta: &BTreeMap<String, String>,
) -> Result<(), CheckpointError> {
    save_except(path, params, adam, meta, &[])
}

/// [`save`] without the values of the entries in `held_elsewhere`: tensors
/// another file already stores (an encoder shared with another network).
/// Their optimiser state, which is this `adam`'s own, is still written.
/// Read such a file back with [`load_except`] and the same ids.
///
/// # Errors
/// As [`save`].
///
/// # Panics
/// As [`save`].
pub fn save_except(
    path: &Path,
    params: &Params,
    adam: Option<&Adam>,
    meta: &BTreeMap<String, String>,
    held_elsewhere: &[ParamId],
) -> Result<(), CheckpointError> {
    let mut tensors: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::new();
    for id in params.ids().filter(|id| !held_elsewhere.contains(id)) {
        let name = params.name(id);
        assert!(
            !name.starts_with("adam."),
            "checkpoint::save: parameter name `{name}` uses the reserved prefix `adam.`"
        );
        let t = params.get(id);
        tensors.push((name.to_string(), t.shape().to_vec(), to_bytes(t.data())));
    }
    let mut md: HashMap<String, String> = HashMap::new();
    md.insert("format".into(), FORMAT.into());
    for (k, v) in meta {
        md.insert(format!("{USER}{k}"), v.clone());
    }
    if let Some(adam) = adam {
        md.insert(
            ADAM_CONFIG.into(),
            serde_json::to_string(adam.config()).expect("AdamConfig serialises"),
        );
        for id in params.trainable_ids() {
            let name = params.name(id);
            let t = params.get(id);
            let zeros;
            let st = match adam.state(id) {
                Some(s) => s,
                None => {
                    zeros = AdamState::zeros(t.numel());
                    &zeros
                }
            };
            let shape = t.shape().to_vec();
            tensors.push((format!("{ADAM_M}{name}"), shape.clone(), to_bytes(&st.m)));
            tensors.push((format!("{ADAM_V}{name}"), shape, to_bytes(&st.v)));
            md.insert(format!("{ADAM_STEP}{name}"), st.step.to_string());
        }
    }
    for (key, _, bytes) in &tensors {
        md.insert(
            format!("{CHECKSUM}{key}"),
            format!("{:016x}", checksum(bytes)),
        );
    }
    let hc = header_checksum(
        tensors
            .iter()
            .map(|(k, s, _)| (k.as_str(), Dtype::F32, s.as_slice())),
        &md,
    );
    md.insert(HEADER_CHECKSUM.into(), format!("{hc:016x}"));
    let views: Vec<(String, TensorView)> = tensors
        .iter()
        .map(|(k, s, b)| {
            let v = TensorView::new(Dtype::F32, s.clone(), b).expect("byte length matches shape");
            (k.clone(), v)
        })
        .collect();
    let bytes = safetensors::serialize(views, &Some(md)).map_err(|e| CheckpointError::Format {
        path: path.to_path_buf(),
        key: None,
        reason: format!("serialising failed: {e}"),
    })?;
    write_atomic(path, &bytes)
}

fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), CheckpointError> {
    let io = |action: &'static str| {
        move |source| CheckpointError::Io {
            path: path.to_path_buf(),
            action,
            source,
        }
    };
    let file_name = path
        .file_name()
        .ok_or_else(|| CheckpointError::Format {
            path: path.to_path_buf(),
            key: None,
            reason: "the path has no file name".into(),
        })?
        .to_string_lossy()
        .into_owned();
    let tmp = path.with_file_name(format!(".{file_name}.tmp{}", std::process::id()));
    let result = (|| {
        let mut f = File::create(&tmp).map_err(io("create the temporary file"))?;
        f.write_all(bytes).map_err(io("write the temporary file"))?;
        f.sync_all().map_err(io("fsync the temporary file"))?;
        drop(f);
        std::fs::rename(&tmp, path).map_err(io("rename the temporary file over it"))
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
        return result;
    }
    // Make the rename itself durable.
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(io("fsync its directory"))
}

/// A tensor read and validated from a file, waiting to be installed.
struct Staged {
    key: String,
    data: Vec<f32>,
}

/// Load a checkpoint written by [`save`] into `params` and, if given, `adam`;
/// returns the caller's `meta` entries.
///
/// The file must hold exactly the model's parameters and buffers, with their
/// shapes, as F32. With `adam` it must also hold the full optimiser section;
/// with `None` an optimiser section in the file is ignored (loading weights
/// for evaluation). Nothing is modified unless the whole file is valid.
///
/// # Errors
/// [`CheckpointError`] for an unreadable, truncated or corrupt file, a missing
/// or extra key, a wrong shape or dtype, or a bad step counter.
pub fn load(
    path: &Path,
    params: &mut Params,
    adam: Option<&mut Adam>,
) -> Result<BTreeMap<String, String>, CheckpointError> {
    load_except(path, params, adam, &[])
}

/// [`load`] of a file written by [`save_except`]: the entries in
/// `held_elsewhere` are left as they are (the caller fills them from where
/// they are held). A file that does store them (written by [`save`]) is
/// accepted too; their values are checked like any other and not installed.
///
/// # Errors
/// As [`load`].
pub fn load_except(
    path: &Path,
    params: &mut Params,
    adam: Option<&mut Adam>,
    held_elsewhere: &[ParamId],
) -> Result<BTreeMap<String, String>, CheckpointError> {
    let bytes = std::fs::read(path).map_err(|source| CheckpointError::Io {
        path: path.to_path_buf(),
        action: "read it",
        source,
    })?;
    load_from(path, &bytes, params, adam, held_elsewhere)
}

/// [`load`] from the bytes of a checkpoint already in memory; `path` only
/// names the source in errors.
///
/// # Errors
/// As [`load`], except [`CheckpointError::Io`].
pub fn load_bytes(
    path: &Path,
    bytes: &[u8],
    params: &mut Params,
    adam: Option<&mut Adam>,
) -> Result<BTreeMap<String, String>, CheckpointError> {
    load_from(path, bytes, params, adam, &[])
}

fn load_from(
    path: &Path,
    bytes: &[u8],
    params: &mut Params,
    adam: Option<&mut Adam>,
    held_elsewhere: &[ParamId],
) -> Result<BTreeMap<String, String>, CheckpointError> {
    let p = || path.to_path_buf();
    let st = SafeTensors::deserialize(bytes).map_err(|e| CheckpointError::Format {
        path: p(),
        key: diagnose_key(bytes),
        reason: describe(bytes, &e),
    })?;
    let (_, header) = SafeTensors::read_metadata(bytes).expect("deserialize just accepted it");
    let md = header.metadata().clone().unwrap_or_default();
    match md.get("format") {
        Some(f) if f == FORMAT => {}
        other => {
            return Err(CheckpointError::Format {
                path: p(),
                key: Some("__metadata__.format".into()),
                reason: format!("expected format `{FORMAT}`, found {other:?}"),
            })
        }
    }

    let infos = header.tensors();
    if let Some(want) = md.get(HEADER_CHECKSUM) {
        let got = header_checksum(
            infos
                .iter()
                .map(|(k, i)| (k.as_str(), i.dtype, i.shape.as_slice())),
            &md,
        );
        if format!("{got:016x}") != *want {
            return Err(CheckpointError::Corrupt {
                path: p(),
                key: format!("__metadata__.{HEADER_CHECKSUM}"),
                reason: format!("header checksum {got:016x} differs from the recorded {want}"),
            });
        }
    }
    for k in md.keys() {
        let known = k == "format"
            || k == ADAM_CONFIG
            || k == HEADER_CHECKSUM
            || k.starts_with(USER)
            || k.strip_prefix(CHECKSUM)
                .is_some_and(|t| infos.contains_key(t))
            || k.strip_prefix(ADAM_STEP).is_some_and(|n| {
                adam.is_none()
                    || params
                        .id(n)
                        .is_some_and(|id| params.kind(id) == ParamKind::Trainable)
            });
        if !known {
            return Err(CheckpointError::UnexpectedKey {
                path: p(),
                key: format!("__metadata__.{k}"),
            });
        }
    }

    // Expected keys, in model order: model entries, then the optimiser's.
    let held = |id: &ParamId| held_elsewhere.contains(id);
    let mut expected: Vec<(String, Vec<usize>)> = params
        .ids()
        .filter(|id| !held(id))
        .map(|id| (params.name(id).to_string(), params.get(id).shape().to_vec()))
        .collect();
    // Entries held elsewhere that the file stores anyway: checked, not installed.
    let extra: Vec<(String, Vec<usize>)> = held_elsewhere
        .iter()
        .map(|&id| (params.name(id).to_string(), params.get(id).shape().to_vec()))
        .filter(|(k, _)| st.names().contains(&k))
        .collect();
    if adam.is_some() {
        for id in params.trainable_ids() {
            let (name, shape) = (params.name(id), params.get(id).shape());
            expected.push((format!("{ADAM_M}{name}"), shape.to_vec()));
            expected.push((format!("{ADAM_V}{name}"), shape.to_vec()));
        }
    }
    let in_file: BTreeSet<String> = st.names().into_iter().cloned().collect();
    for (key, _) in &expected {
        if !in_file.contains(key) {
            return Err(CheckpointError::MissingKey {
                path: p(),
                key: key.clone(),
            });
        }
    }
    let wanted: BTreeSet<&str> = expected
        .iter()
        .chain(&extra)
        .map(|(k, _)| k.as_str())
        .collect();
    for key in &in_file {
        // Without an optimiser to fill, the file's optimiser section is skipped.
        let skipped = adam.is_none() && (key.starts_with(ADAM_M) || key.starts_with(ADAM_V));
        if !wanted.contains(key.as_str()) && !skipped {
            return Err(CheckpointError::UnexpectedKey {
                path: p(),
                key: key.clone(),
            });
        }
    }

    let mut staged = Vec::with_capacity(expected.len());
    for (key, shape) in expected.iter().chain(&extra) {
        let view = st.tensor(key).map_err(|e| CheckpointError::Format {
            path: p(),
            key: Some(key.clone()),
            reason: e.to_string(),
        })?;
        if view.dtype() != Dtype::F32 {
            return Err(CheckpointError::Dtype {
                path: p(),
                key: key.clone(),
                found: format!("{:?}", view.dtype()),
            });
        }
        if view.shape() != shape.as_slice() {
            return Err(CheckpointError::Shape {
                path: p(),
                key: key.clone(),
                found: view.shape().to_vec(),
                expected: shape.clone(),
            });
        }
        if let Some(want) = md.get(&format!("{CHECKSUM}{key}")) {
            let got = format!("{:016x}", checksum(view.data()));
            if &got != want {
                return Err(CheckpointError::Corrupt {
                    path: p(),
                    key: key.clone(),
                    reason: format!("checksum {got} differs from the recorded {want}"),
                });
            }
        }
        staged.push(Staged {
            key: key.clone(),
            data: from_bytes(view.data()),
        });
    }
    let mut steps = Vec::new();
    if adam.is_some() {
        for id in params.trainable_ids() {
            let mkey = format!("{ADAM_STEP}{}", params.name(id));
            let key = format!("__metadata__.{mkey}");
            let Some(s) = md.get(&mkey) else {
                return Err(CheckpointError::MissingKey { path: p(), key });
            };
            let step = s.parse::<u64>().map_err(|e| CheckpointError::Corrupt {
                path: p(),
                key,
                reason: format!("step counter `{s}` is not a non-negative integer: {e}"),
            })?;
            steps.push((id, step));
        }
    }

    // Everything is valid: install.
    let mut staged = staged.into_iter();
    for id in params.ids().filter(|id| !held(id)).collect::<Vec<_>>() {
        let s = staged.next().expect("one staged tensor per entry");
        debug_assert_eq!(s.key, params.name(id));
        let shape = params.get(id).shape().to_vec();
        params.set(id, Tensor::from_vec(&shape, s.data));
    }
    if let Some(adam) = adam {
        for (id, step) in steps {
            debug_assert_eq!(params.kind(id), ParamKind::Trainable);
            let m = staged.next().expect("staged m").data;
            let v = staged.next().expect("staged v").data;
            adam.set_state(id, AdamState { m, v, step });
        }
    }
    Ok(md
        .iter()
        .filter_map(|(k, v)| k.strip_prefix(USER).map(|k| (k.to_string(), v.clone())))
        .collect())
}

/// A readable reason for a file the safetensors parser rejected.
fn describe(bytes: &[u8], err: &safetensors::SafeTensorError) -> String {
    use safetensors::SafeTensorError as E;
    if bytes.len() < 8 {
        return format!(
            "file is {} bytes, shorter than the 8-byte header length (truncated?)",
            bytes.len()
        );
    }
    let n = u64::from_le_bytes(bytes[..8].try_into().expect("8 bytes"));
    if n.saturating_add(8) > bytes.len() as u64 {
        return format!(
            "header claims {n} bytes but the file holds {} after the length (truncated or corrupt)",
            bytes.len() - 8
        );
    }
    match err {
        E::InvalidHeader | E::InvalidHeaderStart | E::InvalidHeaderDeserialization => {
            "header is not valid UTF-8 JSON (corrupt)".into()
        }
        E::MetadataIncompleteBuffer => match diagnose_key(bytes) {
            Some(k) => format!("the data of `{k}` runs past the end of the file (truncated)"),
            None => "tensor data does not exactly fill the file (truncated or padded)".into(),
        },
        other => format!("{other}"),
    }
}

/// The key whose data runs past the end of the file, if the header parses.
fn diagnose_key(bytes: &[u8]) -> Option<String> {
    let n = u64::from_le_bytes(bytes.get(..8)?.try_into().ok()?) as usize;
    let header = bytes.get(8..8usize.checked_add(n)?)?;
    let json: serde_json::Map<String, serde_json::Value> = serde_json::from_slice(header).ok()?;
    let data_len = bytes.len() - 8 - n;
    let mut worst: Option<(u64, String)> = None;
    for (k, v) in &json {
        if k == "__metadata__" {
            continue;
        }
        let end = v.get("data_offsets")?.get(1)?.as_u64()?;
        if end > data_len as u64 && worst.as_ref().is_none_or(|(e, _)| end < *e) {
            worst = Some((end, k.clone()));
        }
    }
    worst.map(|(_, k)| k)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn checksum_sees_one_flipped_bit_anywhere() {
        let bytes: Vec<u8> = (0..37u8).collect();
        let h = checksum(&bytes);
        for i in 0..bytes.len() {
            for bit in 0..8 {
                let mut b = bytes.clone();
                b[i] ^= 1 << bit;
                assert_ne!(checksum(&b), h, "byte {i} bit {bit}");
            }
        }
        assert_ne!(checksum(&bytes[..36]), h, "length is hashed too");
    }
}
