//! `Embedding`: a lookup table of `num_embeddings` rows of `dim` features.
//!
//! Parameter: `<prefix>.weight` [num_embeddings, dim], init N(0, 1)
//! (PyTorch's `nn.Embedding`); the optional padding row is zero and receives
//! no gradient (spec §4.2: row 0 = EoS is fixed at zero).

use crate::init::join;
use autodiff::{ParamId, Params, Tape, Tensor, Var};
use rand::Rng;
use serde::{Deserialize, Serialize};

/// Configuration of an [`Embedding`].
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EmbeddingConfig {
    /// Rows of the table (vocabulary size).
    pub num_embeddings: usize,
    /// Features per row.
    pub dim: usize,
    /// Row kept at zero with no gradient, if any.
    #[serde(default)]
    pub padding_idx: Option<usize>,
}

impl EmbeddingConfig {
    pub fn new(num_embeddings: usize, dim: usize) -> Self {
        Self {
            num_embeddings,
            dim,
            padding_idx: None,
        }
    }

    pub fn padding_idx(self, idx: usize) -> Self {
        Self {
            padding_idx: Some(idx),
            ..self
        }
    }
}

/// An embedding table.
#[derive(Clone, Debug)]
pub struct Embedding {
    pub cfg: EmbeddingConfig,
    pub weight: ParamId,
}

impl Embedding {
    /// Register `<prefix>.weight`.
    ///
    /// # Panics
    /// If `padding_idx` is not a row of the table.
    #[track_caller]
    pub fn new<R: Rng + ?Sized>(
        cfg: &EmbeddingConfig,
        params: &mut Params,
        prefix: &str,
        rng: &mut R,
    ) -> Self {
        let (n, d) = (cfg.num_embeddings, cfg.dim);
        let mut w = Tensor::normal(&[n, d], 0.0, 1.0, rng);
        if let Some(p) = cfg.padding_idx {
            assert!(
                p < n,
                "Embedding: padding_idx {p} outside a table of {n} rows"
            );
            w.data_mut()[p * d..(p + 1) * d].fill(0.0);
        }
        Self {
            cfg: *cfg,
            weight: params.add(&join(prefix, "weight"), w),
        }
    }

    /// Rows `ids` of the table → [ids.len(), dim] (reshape for [B, T] ids).
    ///
    /// # Panics
    /// If an id is out of range.
    #[track_caller]
    pub fn forward(&self, tape: &mut Tape, params: &Params, ids: &[usize]) -> Var {
        let table = tape.param(params, self.weight);
        tape.embedding(table, ids, self.cfg.padding_idx)
    }
}
