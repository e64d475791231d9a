//! conv2d (any kernel, stride, padding; optional bias).

use crate::backward::BackwardCtx;
use crate::tape::Var;
use tensor::Tensor;

/// Recorded ops of this family.
#[derive(Debug, Clone)]
pub enum ConvOp {}

pub(crate) fn backward(_ctx: &mut BackwardCtx, _out: Var, op: &ConvOp, _g: &Tensor) {
    match *op {}
}
