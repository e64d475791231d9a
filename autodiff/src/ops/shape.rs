//! Shape ops: reshape, permute, concat, narrow, gather / index_select, embedding lookup.

use crate::backward::BackwardCtx;
use crate::tape::Var;
use tensor::Tensor;

/// Recorded ops of this family.
#[derive(Debug, Clone)]
pub enum ShapeOp {}

pub(crate) fn backward(_ctx: &mut BackwardCtx, _out: Var, op: &ShapeOp, _g: &Tensor) {
    match *op {}
}
