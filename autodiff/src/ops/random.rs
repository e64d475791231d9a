//! Ops that take randomness as an input: straight-through Gumbel-softmax (noise passed in), dropout (RNG passed in).

use crate::backward::BackwardCtx;
use crate::tape::Var;
use tensor::Tensor;

/// Recorded ops of this family.
#[derive(Debug, Clone)]
pub enum RandomOp {}

pub(crate) fn backward(_ctx: &mut BackwardCtx, _out: Var, op: &RandomOp, _g: &Tensor) {
    match *op {}
}
