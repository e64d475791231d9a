//! Batch normalisation (1-d, 2-d; train and eval) and FiLM.

use crate::backward::BackwardCtx;
use crate::tape::Var;
use tensor::Tensor;

/// Recorded ops of this family.
#[derive(Debug, Clone)]
pub enum NormOp {}

pub(crate) fn backward(_ctx: &mut BackwardCtx, _out: Var, op: &NormOp, _g: &Tensor) {
    match *op {}
}
