//! Reductions and the softmax family: sum / mean over an axis and over all, max over an axis, softmax, log_softmax.

use crate::backward::BackwardCtx;
use crate::tape::Var;
use tensor::Tensor;

/// Recorded ops of this family.
#[derive(Debug, Clone)]
pub enum ReduceOp {}

pub(crate) fn backward(_ctx: &mut BackwardCtx, _out: Var, op: &ReduceOp, _g: &Tensor) {
    match *op {}
}
