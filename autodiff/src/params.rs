//! Named parameters and buffers that live outside the tape.
//!
//! Values are `Arc<Tensor>`: a tape leaf or an actor's snapshot shares the
//! memory, and [`Params::get_mut`] copies on write only while someone else
//! still holds it. Buffers (e.g. BatchNorm running statistics) sit in the same
//! store so checkpoints see one flat, ordered list of names, but they are
//! never given gradients and optimisers skip them.

use std::collections::HashMap;
use std::sync::Arc;
use tensor::Tensor;

/// Index of a parameter or buffer in its [`Params`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct ParamId(pub usize);

/// Trainable parameter or non-trainable buffer.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ParamKind {
    Trainable,
    Buffer,
}

#[derive(Clone, Debug)]
struct Entry {
    name: String,
    kind: ParamKind,
    value: Arc<Tensor>,
}

/// An ordered store of named tensors (dotted names such as `r2d2.core.lstm.w_ih`).
#[derive(Clone, Debug, Default)]
pub struct Params {
    entries: Vec<Entry>,
    by_name: HashMap<String, ParamId>,
}

impl Params {
    pub fn new() -> Self {
        Self::default()
    }

    /// Register a trainable parameter.
    ///
    /// # Panics
    /// If `name` is already registered.
    #[track_caller]
    pub fn add(&mut self, name: &str, value: Tensor) -> ParamId {
        self.insert(name, value, ParamKind::Trainable)
    }

    /// Register a buffer (no gradient, skipped by optimisers).
    #[track_caller]
    pub fn add_buffer(&mut self, name: &str, value: Tensor) -> ParamId {
        self.insert(name, value, ParamKind::Buffer)
    }

    #[track_caller]
    fn insert(&mut self, name: &str, value: Tensor, kind: ParamKind) -> ParamId {
        assert!(
            !self.by_name.contains_key(name),
            "Params: name `{name}` registered twice"
        );
        let id = ParamId(self.entries.len());
        self.entries.push(Entry {
            name: name.to_string(),
            kind,
            value: Arc::new(value),
        });
        self.by_name.insert(name.to_string(), id);
        id
    }

    pub fn len(&self) -> usize {
        self.entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    pub fn get(&self, id: ParamId) -> &Tensor {
        &self.entries[id.0].value
    }

    /// Shared handle to the value (used by the tape for leaves).
    pub fn get_arc(&self, id: ParamId) -> Arc<Tensor> {
        Arc::clone(&self.entries[id.0].value)
    }

    /// Mutable access; copies the tensor first if a tape or snapshot shares it.
    pub fn get_mut(&mut self, id: ParamId) -> &mut Tensor {
        Arc::make_mut(&mut self.entries[id.0].value)
    }

    /// Replace a value.
    ///
    /// # Panics
    /// If the new shape differs from the registered one.
    #[track_caller]
    pub fn set(&mut self, id: ParamId, value: Tensor) {
        let e = &mut self.entries[id.0];
        assert_eq!(
            e.value.shape(),
            value.shape(),
            "Params::set `{}`: shape {:?} replaced by {:?}",
            e.name,
            e.value.shape(),
            value.shape()
        );
        e.value = Arc::new(value);
    }

    pub fn name(&self, id: ParamId) -> &str {
        &self.entries[id.0].name
    }

    pub fn kind(&self, id: ParamId) -> ParamKind {
        self.entries[id.0].kind
    }

    pub fn id(&self, name: &str) -> Option<ParamId> {
        self.by_name.get(name).copied()
    }

    /// All ids in registration order.
    pub fn ids(&self) -> impl Iterator<Item = ParamId> + '_ {
        (0..self.entries.len()).map(ParamId)
    }

    /// Trainable ids in registration order.
    pub fn trainable_ids(&self) -> impl Iterator<Item = ParamId> + '_ {
        self.ids()
            .filter(|&id| self.kind(id) == ParamKind::Trainable)
    }

    /// Total number of trainable scalars.
    pub fn num_trainable(&self) -> usize {
        self.trainable_ids().map(|id| self.get(id).numel()).sum()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn snapshot_is_copy_on_write() {
        let mut p = Params::new();
        let w = p.add("w", Tensor::ones(&[2]));
        let snap = p.clone();
        p.get_mut(w).data_mut()[0] = 5.0;
        assert_eq!(snap.get(w).data(), &[1.0, 1.0]);
        assert_eq!(p.get(w).data(), &[5.0, 1.0]);
        assert_eq!(p.id("w"), Some(w));
    }
}
