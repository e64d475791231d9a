//! The hindsight agents' part of a checkpoint: [`Hindsight::save`] and
//! [`Hindsight::load`].
//!
//! Three files in the checkpoint folder:
//! - `generator.safetensors` ([`nn::checkpoint`]): the instruction
//!   generator's / speaker's parameters and buffers, with the supervised
//!   optimiser's moments. With a shared encoder (ETHER family) its
//!   `encoder.*` values are left out: they are the agent's
//!   `r2d2.encoder.*`, in `online.safetensors`, and [`Hindsight::load`]
//!   copies them from there (the supervised and RG optimisers' moments for
//!   them are the generator's own and are kept);
//! - `her.safetensors`: the RG optimiser's moments (`rg_adam.m.<param>`,
//!   `rg_adam.v.<param>`, F32, one per trainable generator parameter), D_sup
//!   (`dsup.train.obs` U8 `[n, obs_len]`, `dsup.train.goals` U8 `[n, 10]`,
//!   `dsup.priorities` F64, `dsup.val.obs`, `dsup.val.goals`), D_RG
//!   (`drg.obs`, `drg.goals`, `drg.views` U8, `drg.episodes` U64; ETHER
//!   family only) and the running episodes' step info (`steps.views`,
//!   `steps.picked` U8, all actors one after the other);
//! - `her.json` ([`HerFile`]): the format tag, counters, accuracies and RNG
//!   positions ([`HerState`]), the rings' heads, the RG optimiser's step
//!   counts, and how many steps each actor's running episode holds.
//!
//! Checkpoints written before this module (`her.bin` with
//! `generator_rg.safetensors`, which held the generator's parameters a
//! second time) are still read, by [`legacy`], and so are those whose
//! `generator.safetensors` still holds the shared encoder (its values there
//! are ignored); the run's next checkpoint is written in this format.
//!
//! To add state: a small value goes into [`HerFile`] (with
//! `#[serde(default)]` so older checkpoints still load), an array into
//! `her.safetensors` under a new key.

use super::agent::{HerState, Hindsight, StepInfo};
use super::dsup::{SupItem, SupParts};
use crate::env::tokenizer::GOAL_LEN;
use crate::env::view::VIEW_BYTES;
use crate::env::world::{Color, Kind, Obj};
use crate::run_folder::{rng_from, rng_state};
use anyhow::{bail, Context, Result};
use autodiff::Params;
use nn::AdamState;
use safetensors::tensor::{Dtype, TensorView};
use safetensors::SafeTensors;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

/// Value of [`HerFile::format`].
const FORMAT: &str = "ether.her.v3";

/// `her.json`: the hindsight state that is not an array.
#[derive(Debug, Serialize, Deserialize)]
struct HerFile {
    format: String,
    state: HerState,
    dsup: SupHeads,
    /// D_RG's ring head and next episode id (ETHER family only).
    drg: Option<(usize, u64)>,
    /// Step count of the RG optimiser, by generator parameter name.
    rg_adam_steps: BTreeMap<String, u64>,
    /// Steps in each actor's running episode (rows of `steps.*`).
    steps_per_actor: Vec<usize>,
}

/// D_sup's ring heads, largest priority and positive count.
#[derive(Debug, Serialize, Deserialize)]
struct SupHeads {
    train_head: usize,
    max_priority: f64,
    val_head: usize,
    positives: u64,
}

impl Hindsight {
    /// Write the generator (with the supervised optimiser),
    /// `her.safetensors` and `her.json` into the checkpoint folder `ck`.
    ///
    /// # Errors
    /// If a file cannot be written.
    pub fn save(&self, ck: &Path) -> Result<()> {
        let params = &self.model.params;
        nn::checkpoint::save_except(
            &ck.join("generator.safetensors"),
            params,
            Some(&self.sup_adam),
            &BTreeMap::new(),
            &self.shared_ids(),
        )?;
        let mut t = Arrays::default();
        let mut rg_adam_steps = BTreeMap::new();
        for id in params.trainable_ids() {
            let (name, shape) = (params.name(id), params.get(id).shape());
            let zeros;
            let st = match self.model.adam.state(id) {
                Some(s) => s,
                None => {
                    zeros = AdamState::zeros(params.get(id).numel());
                    &zeros
                }
            };
            t.f32(&format!("rg_adam.m.{name}"), shape, &st.m);
            t.f32(&format!("rg_adam.v.{name}"), shape, &st.v);
            rg_adam_steps.insert(name.to_string(), st.step);
        }
        let ol = self.obs_len();
        let p = self.dsup.parts();
        t.items("dsup.train", &p.train, ol);
        t.f64("dsup.priorities", &p.priorities);
        t.items("dsup.val", &p.val, ol);
        let drg = self.drg.as_ref().map(|d| {
            let (obs, goals, views, head) = d.parts();
            let (ids, next) = d.episode_ids();
            t.u8("drg.obs", &[goals.len(), ol], obs.to_vec());
            t.u8("drg.goals", &[goals.len(), GOAL_LEN], goal_bytes(goals));
            t.u8("drg.views", &[views.len(), VIEW_BYTES], views.concat());
            t.u64("drg.episodes", ids);
            (head, next)
        });
        let all: Vec<&StepInfo> = self.steps.iter().flatten().collect();
        let views: Vec<u8> = all.iter().flat_map(|s| s.view).collect();
        let picked: Vec<u8> = all.iter().flat_map(|s| picked_bytes(s.picked)).collect();
        t.u8("steps.views", &[all.len(), VIEW_BYTES], views);
        t.u8("steps.picked", &[all.len(), 2], picked);
        t.write(&ck.join("her.safetensors"))?;

        let mut state = self.state.clone();
        state.sup_rng = rng_state(&self.sup_rng);
        state.rg_rng = rng_state(&self.rg_rng);
        state.cut_rng = rng_state(&self.cut_rng);
        let file = HerFile {
            format: FORMAT.to_string(),
            state,
            dsup: SupHeads {
                train_head: p.train_head,
                max_priority: p.max_priority,
                val_head: p.val_head,
                positives: p.positives,
            },
            drg,
            rg_adam_steps,
            steps_per_actor: self.steps.iter().map(Vec::len).collect(),
        };
        let path = ck.join("her.json");
        std::fs::write(&path, serde_json::to_string_pretty(&file)?)
            .with_context(|| format!("cannot write {}", path.display()))
    }

    /// Restore what [`Hindsight::save`] wrote, or a checkpoint of an older
    /// binary (`her.bin`, see [`legacy`]). `online` is the agent's restored
    /// parameters, where a shared encoder is taken from.
    ///
    /// # Errors
    /// A missing, corrupt or mismatched file, named in the message.
    pub fn load(&mut self, ck: &Path, online: &Params) -> Result<()> {
        let shared = self.shared_ids();
        nn::checkpoint::load_except(
            &ck.join("generator.safetensors"),
            &mut self.model.params,
            Some(&mut self.sup_adam),
            &shared,
        )
        .context("--resume: cannot load the instruction generator")?;
        self.sync_in(online);
        let state = if ck.join("her.bin").exists() {
            legacy::load(self, ck)?
        } else {
            self.load_arrays(ck)?
        };
        self.sup_rng = rng_from(&state.sup_rng);
        self.rg_rng = rng_from(&state.rg_rng);
        self.cut_rng = rng_from(&state.cut_rng);
        self.state = state;
        Ok(())
    }

    /// Bytes of one stored observation.
    fn obs_len(&self) -> usize {
        self.model.channels * self.model.side * self.model.side
    }

    /// Read `her.json` and `her.safetensors` into the RG optimiser, D_sup,
    /// D_RG and the step info; returns the JSON's [`HerState`].
    fn load_arrays(&mut self, ck: &Path) -> Result<HerState> {
        let path = ck.join("her.json");
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("--resume: cannot read {}", path.display()))?;
        let file: HerFile = serde_json::from_str(&text)
            .with_context(|| format!("--resume: {} is corrupt", path.display()))?;
        if file.format != FORMAT {
            bail!(
                "--resume: {} has format `{}`, this binary reads `{FORMAT}`",
                path.display(),
                file.format
            );
        }
        let path = ck.join("her.safetensors");
        let bytes = std::fs::read(&path)
            .with_context(|| format!("--resume: cannot read {}", path.display()))?;
        let t = ArraysIn::new(&path, &bytes)?;
        let ol = self.obs_len();
        // Everything is read and checked before anything is installed.
        let params = &self.model.params;
        let mut adam = Vec::new();
        for id in params.trainable_ids() {
            let (name, shape) = (params.name(id), params.get(id).shape());
            let step = *file.rg_adam_steps.get(name).with_context(|| {
                format!(
                    "--resume: {} has no RG optimiser step for `{name}`",
                    ck.display()
                )
            })?;
            let m = t.f32(&format!("rg_adam.m.{name}"), shape)?;
            let v = t.f32(&format!("rg_adam.v.{name}"), shape)?;
            adam.push((id, AdamState { m, v, step }));
        }
        let train = t.items("dsup.train", ol)?;
        let val = t.items("dsup.val", ol)?;
        let priorities = t.f64("dsup.priorities")?;
        if train.len() > self.dsup.train_capacity
            || val.len() > self.dsup.val_capacity
            || priorities.len() != self.dsup.train_capacity
        {
            bail!(
                "--resume: D_sup in {} has other sizes than the config's",
                path.display()
            );
        }
        let drg = match (&self.drg, file.drg) {
            (None, None) => None,
            (Some(d), Some((head, next))) => {
                let goals = t.goals("drg.goals")?;
                let n = goals.len();
                if n > d.capacity {
                    bail!("--resume: D_RG holds {n} stimuli, capacity {}", d.capacity);
                }
                let obs = t.u8("drg.obs", &[n, ol])?.to_vec();
                let views = t.rows::<VIEW_BYTES>("drg.views", n)?;
                let ids = t.u64("drg.episodes", n)?;
                Some((obs, goals, views, head, ids, next))
            }
            _ => bail!(
                "--resume: D_RG presence in {} differs from the agent",
                ck.display()
            ),
        };
        if file.steps_per_actor.len() != self.steps.len() {
            bail!(
                "--resume: {} holds {} actors, the config has {}",
                ck.display(),
                file.steps_per_actor.len(),
                self.steps.len()
            );
        }
        let total = file.steps_per_actor.iter().sum();
        let views = t.rows::<VIEW_BYTES>("steps.views", total)?;
        let picked = t.rows::<2>("steps.picked", total)?;
        let mut steps = Vec::with_capacity(total);
        for (view, [k, c]) in views.into_iter().zip(picked) {
            let picked = read_picked(k, c)
                .with_context(|| format!("--resume: {} key `steps.picked`", path.display()))?;
            steps.push(StepInfo { view, picked });
        }

        for (id, st) in adam {
            self.model.adam.set_state(id, st);
        }
        self.dsup.restore(SupParts {
            train,
            train_head: file.dsup.train_head,
            priorities,
            max_priority: file.dsup.max_priority,
            val,
            val_head: file.dsup.val_head,
            positives: file.dsup.positives,
        });
        if let (Some(d), Some((obs, goals, views, head, ids, next))) = (&mut self.drg, drg) {
            d.restore(obs, goals, views, head);
            d.restore_episodes(ids, next);
        }
        let mut steps = steps.into_iter();
        for (s, &n) in self.steps.iter_mut().zip(&file.steps_per_actor) {
            *s = steps.by_ref().take(n).collect();
        }
        Ok(file.state)
    }
}

fn goal_bytes(goals: &[[u32; GOAL_LEN]]) -> Vec<u8> {
    goals.iter().flatten().map(|&w| w as u8).collect()
}

fn picked_bytes(picked: Option<Obj>) -> [u8; 2] {
    picked.map_or([0, 0], |o| [o.kind.idx(), o.color.idx()])
}

/// The picked object from its (kind, colour) bytes, `(0, _)` for none.
fn read_picked(k: u8, c: u8) -> Result<Option<Obj>> {
    if k == 0 {
        return Ok(None);
    }
    match (Kind::from_idx(k), Color::from_idx(c)) {
        (Some(k), Some(c)) => Ok(Some(Obj::new(k, c))),
        _ => bail!("bad picked object ({k}, {c})"),
    }
}

/// Goal ids from bytes, each < 64.
fn read_goals(bytes: &[u8]) -> Result<Vec<[u32; GOAL_LEN]>> {
    bytes
        .chunks_exact(GOAL_LEN)
        .map(|row| {
            let mut g = [0u32; GOAL_LEN];
            for (o, &b) in g.iter_mut().zip(row) {
                if b >= 64 {
                    bail!("goal id {b} >= 64");
                }
                *o = b as u32;
            }
            Ok(g)
        })
        .collect()
}

/// Named arrays on their way into a safetensors file.
#[derive(Default)]
struct Arrays {
    items: Vec<(String, Dtype, Vec<usize>, Vec<u8>)>,
}

impl Arrays {
    fn u8(&mut self, key: &str, shape: &[usize], bytes: Vec<u8>) {
        self.items
            .push((key.to_string(), Dtype::U8, shape.to_vec(), bytes));
    }

    fn f32(&mut self, key: &str, shape: &[usize], v: &[f32]) {
        let bytes = v.iter().flat_map(|x| x.to_le_bytes()).collect();
        self.items
            .push((key.to_string(), Dtype::F32, shape.to_vec(), bytes));
    }

    fn f64(&mut self, key: &str, v: &[f64]) {
        let bytes = v.iter().flat_map(|x| x.to_le_bytes()).collect();
        self.items
            .push((key.to_string(), Dtype::F64, vec![v.len()], bytes));
    }

    fn u64(&mut self, key: &str, v: &[u64]) {
        let bytes = v.iter().flat_map(|x| x.to_le_bytes()).collect();
        self.items
            .push((key.to_string(), Dtype::U64, vec![v.len()], bytes));
    }

    /// D_sup items as `<key>.obs` `[n, obs_len]` and `<key>.goals` `[n, 10]`.
    fn items(&mut self, key: &str, items: &[SupItem], obs_len: usize) {
        let obs = items.iter().flat_map(|it| it.obs.iter().copied()).collect();
        let goals: Vec<[u32; GOAL_LEN]> = items.iter().map(|it| it.goal).collect();
        self.u8(&format!("{key}.obs"), &[items.len(), obs_len], obs);
        self.u8(
            &format!("{key}.goals"),
            &[items.len(), GOAL_LEN],
            goal_bytes(&goals),
        );
    }

    fn write(self, path: &Path) -> Result<()> {
        let views: Vec<(String, TensorView)> = self
            .items
            .iter()
            .map(|(k, dtype, shape, bytes)| {
                let v = TensorView::new(*dtype, shape.clone(), bytes)
                    .expect("Arrays: byte length matches the shape");
                (k.clone(), v)
            })
            .collect();
        let meta = HashMap::from([("format".to_string(), FORMAT.to_string())]);
        let bytes = safetensors::serialize(views, &Some(meta))
            .with_context(|| format!("cannot serialise {}", path.display()))?;
        std::fs::write(path, bytes).with_context(|| format!("cannot write {}", path.display()))
    }
}

/// A safetensors file being read; every error names the file and the key.
struct ArraysIn<'a> {
    path: &'a Path,
    st: SafeTensors<'a>,
}

impl<'a> ArraysIn<'a> {
    fn new(path: &'a Path, bytes: &'a [u8]) -> Result<Self> {
        let st = SafeTensors::deserialize(bytes)
            .with_context(|| format!("--resume: {} is not a safetensors file", path.display()))?;
        Ok(Self { path, st })
    }

    /// The bytes of `key`, which must have `dtype` and, where `shape` gives
    /// a dimension (`usize::MAX` for any), that size.
    fn raw(&self, key: &str, dtype: Dtype, shape: &[usize]) -> Result<(Vec<usize>, &[u8])> {
        let at = || format!("--resume: {} key `{key}`", self.path.display());
        let v = self.st.tensor(key).with_context(at)?;
        let fits = v.shape().len() == shape.len()
            && v.shape()
                .iter()
                .zip(shape)
                .all(|(&a, &b)| b == usize::MAX || a == b);
        if v.dtype() != dtype || !fits {
            bail!(
                "{}: {:?} {:?}, expected {dtype:?} {:?} (MAX = any)",
                at(),
                v.dtype(),
                v.shape(),
                shape
            );
        }
        Ok((v.shape().to_vec(), v.data()))
    }

    fn u8(&self, key: &str, shape: &[usize]) -> Result<&[u8]> {
        Ok(self.raw(key, Dtype::U8, shape)?.1)
    }

    fn f32(&self, key: &str, shape: &[usize]) -> Result<Vec<f32>> {
        let (_, b) = self.raw(key, Dtype::F32, shape)?;
        Ok(b.chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")))
            .collect())
    }

    fn f64(&self, key: &str) -> Result<Vec<f64>> {
        let (_, b) = self.raw(key, Dtype::F64, &[usize::MAX])?;
        Ok(b.chunks_exact(8)
            .map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes")))
            .collect())
    }

    fn u64(&self, key: &str, n: usize) -> Result<Vec<u64>> {
        let (_, b) = self.raw(key, Dtype::U64, &[n])?;
        Ok(b.chunks_exact(8)
            .map(|c| u64::from_le_bytes(c.try_into().expect("8 bytes")))
            .collect())
    }

    /// `n` rows of `W` bytes.
    fn rows<const W: usize>(&self, key: &str, n: usize) -> Result<Vec<[u8; W]>> {
        let b = self.u8(key, &[n, W])?;
        Ok(b.chunks_exact(W)
            .map(|c| c.try_into().expect("W bytes"))
            .collect())
    }

    fn goals(&self, key: &str) -> Result<Vec<[u32; GOAL_LEN]>> {
        let b = self.u8(key, &[usize::MAX, GOAL_LEN])?;
        read_goals(b).with_context(|| format!("--resume: {} key `{key}`", self.path.display()))
    }

    /// D_sup items from `<key>.obs` and `<key>.goals`.
    fn items(&self, key: &str, obs_len: usize) -> Result<Vec<SupItem>> {
        let goals = self.goals(&format!("{key}.goals"))?;
        let obs = self.u8(&format!("{key}.obs"), &[goals.len(), obs_len])?;
        Ok(obs
            .chunks_exact(obs_len.max(1))
            .zip(goals)
            .map(|(o, goal)| SupItem {
                obs: o.to_vec(),
                goal,
            })
            .collect())
    }
}

/// Checkpoints of binaries before this module: `her.json` (a bare
/// [`HerState`]), `her.bin` (D_sup, D_RG and the step info in a hand-made
/// little-endian layout tagged `HERSNAP2`) and `generator_rg.safetensors`
/// (the generator's parameters again, with the RG optimiser). Read only;
/// the next checkpoint is written in the new format.
pub(super) mod legacy {
    use super::*;
    use crate::r2d2::snapshot::Reader;

    /// Tag and version of `her.bin`.
    pub(in crate::her) const HER_MAGIC: &[u8; 8] = b"HERSNAP2";

    /// Read the RG optimiser, `her.bin` and `her.json` of an old checkpoint
    /// into `her` (whose generator is already loaded); returns the state.
    pub(super) fn load(her: &mut Hindsight, ck: &Path) -> Result<HerState> {
        let mut scratch = her.model.params.clone();
        nn::checkpoint::load(
            &ck.join("generator_rg.safetensors"),
            &mut scratch,
            Some(&mut her.model.adam),
        )
        .context("--resume: cannot load the RG optimiser")?;
        let path = ck.join("her.json");
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("--resume: cannot read {}", path.display()))?;
        let st: HerState = serde_json::from_str(&text)
            .with_context(|| format!("--resume: {} is corrupt", path.display()))?;
        let path = ck.join("her.bin");
        let bytes = std::fs::read(&path)
            .with_context(|| format!("--resume: cannot read {}", path.display()))?;
        read_bin(her, &bytes).with_context(|| {
            format!(
                "--resume: {} is corrupt or does not match the config",
                path.display()
            )
        })?;
        Ok(st)
    }

    fn read_bin(her: &mut Hindsight, bytes: &[u8]) -> Result<()> {
        let mut r = Reader::new(bytes);
        if r.take(8)? != HER_MAGIC {
            bail!("bad magic");
        }
        let ol = her.obs_len();
        let train = read_items(&mut r, ol)?;
        let train_head = r.u64()? as usize;
        let np = r.count(8)?;
        let priorities = (0..np).map(|_| r.f64()).collect::<Result<Vec<_>>>()?;
        let max_priority = r.f64()?;
        let val = read_items(&mut r, ol)?;
        let val_head = r.u64()? as usize;
        let positives = r.u64()?;
        if train.len() > her.dsup.train_capacity
            || val.len() > her.dsup.val_capacity
            || np != her.dsup.train_capacity
        {
            bail!("D_sup sizes differ from the config");
        }
        her.dsup.restore(SupParts {
            train,
            train_head,
            priorities,
            max_priority,
            val,
            val_head,
            positives,
        });
        let has_drg = r.u8()? != 0;
        if has_drg != her.drg.is_some() {
            bail!("D_RG presence differs from the agent");
        }
        if let Some(d) = &mut her.drg {
            let n = r.count(ol)?;
            if n > d.capacity {
                bail!("D_RG holds {n} stimuli, capacity {}", d.capacity);
            }
            let obs = r.take(n * ol)?.to_vec();
            let mut goals = Vec::with_capacity(n);
            let mut views = Vec::with_capacity(n);
            for _ in 0..n {
                goals.push(read_goals(r.take(GOAL_LEN)?)?[0]);
                views.push(r.take(VIEW_BYTES)?.try_into().expect("VIEW_BYTES"));
            }
            let head = r.u64()? as usize;
            d.restore(obs, goals, views, head);
            let ids = (0..n).map(|_| r.u64()).collect::<Result<Vec<_>>>()?;
            let next = r.u64()?;
            d.restore_episodes(ids, next);
        }
        let na = r.count(8)?;
        if na != her.steps.len() {
            bail!("{na} actors, the config has {}", her.steps.len());
        }
        for s in &mut her.steps {
            let n = r.count(VIEW_BYTES + 2)?;
            s.clear();
            for _ in 0..n {
                let view = r.take(VIEW_BYTES)?.try_into().expect("VIEW_BYTES");
                let (k, c) = (r.u8()?, r.u8()?);
                s.push(StepInfo {
                    view,
                    picked: read_picked(k, c)?,
                });
            }
        }
        r.finish()
    }

    fn read_items(r: &mut Reader, obs_len: usize) -> Result<Vec<SupItem>> {
        let n = r.count(8 + GOAL_LEN)?;
        let mut out = Vec::with_capacity(n);
        for _ in 0..n {
            let len = r.count(1)?;
            if len != obs_len {
                bail!("D_sup observation of {len} bytes, expected {obs_len}");
            }
            let obs = r.take(len)?.to_vec();
            let goal = read_goals(r.take(GOAL_LEN)?)?[0];
            out.push(SupItem { obs, goal });
        }
        Ok(out)
    }
}
