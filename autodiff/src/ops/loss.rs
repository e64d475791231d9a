//! Losses and similarity ops: cross-entropy (integer targets, optional weights), MSE, impatient hinge, one-hot KL, cosine similarity, L2 normalise.

use crate::backward::BackwardCtx;
use crate::tape::Var;
use tensor::Tensor;

/// Recorded ops of this family.
#[derive(Debug, Clone)]
pub enum LossOp {}

pub(crate) fn backward(_ctx: &mut BackwardCtx, _out: Var, op: &LossOp, _g: &Tensor) {
    match *op {}
}
