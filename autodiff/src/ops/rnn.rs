//! Fused recurrent cells: LSTM cell, GRU cell.

use crate::backward::BackwardCtx;
use crate::tape::Var;
use tensor::Tensor;

/// Recorded ops of this family.
#[derive(Debug, Clone)]
pub enum RnnOp {}

pub(crate) fn backward(_ctx: &mut BackwardCtx, _out: Var, op: &RnnOp, _g: &Tensor) {
    match *op {}
}
