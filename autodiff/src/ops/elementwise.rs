//! Elementwise arithmetic and activations: add, sub, mul, div (same shape and explicit broadcast), neg, scale, relu, sigmoid, tanh, exp, log, softplus.

use crate::backward::BackwardCtx;
use crate::tape::Var;
use tensor::Tensor;

/// Recorded ops of this family.
#[derive(Debug, Clone)]
pub enum ElementwiseOp {}

pub(crate) fn backward(_ctx: &mut BackwardCtx, _out: Var, op: &ElementwiseOp, _g: &Tensor) {
    match *op {}
}
