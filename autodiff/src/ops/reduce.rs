//! Reductions and the softmax family: sum / mean over an axis and over all, max over an axis, softmax, log_softmax.
//!
//! Kernels are in `tensor::reduce` (deterministic: fixed chunking, partials
//! combined in index order). Axis ops view the input as `[outer, n, inner]`
//! around the axis; `keepdim` only changes the recorded output shape.
//! Softmax backwards read the forward output from the tape.
//!
//! To add an op: a variant, a `Tape` method, a `backward` arm, and a check
//! in `tests/suite/gradcheck_reduce.rs`.

use crate::backward::BackwardCtx;
use crate::tape::{Op, Tape, Var};
use std::sync::Arc;
use tensor::reduce as rd;
use tensor::tensor::split_at_axis;
use tensor::Tensor;

/// Recorded ops of this family.
#[derive(Debug, Clone)]
pub enum ReduceOp {
    /// Σ of everything (`scale` = 1) or the mean (`scale` = 1/n).
    All {
        x: Var,
        scale: f32,
    },
    /// Σ over `axis` times `scale` (1 for sum, 1/n for mean).
    Dim {
        x: Var,
        axis: usize,
        scale: f32,
    },
    /// Max over `axis`; `argmax[o·inner + i]` is the first index attaining it.
    Max {
        x: Var,
        axis: usize,
        argmax: Vec<usize>,
    },
    Softmax {
        x: Var,
        axis: usize,
    },
    LogSoftmax {
        x: Var,
        axis: usize,
    },
}

fn reduced_shape(shape: &[usize], axis: usize, keepdim: bool) -> Vec<usize> {
    let mut s = shape.to_vec();
    if keepdim {
        s[axis] = 1;
    } else {
        s.remove(axis);
    }
    s
}

impl Tape {
    fn reduce_all(&mut self, x: Var, mean: bool) -> Var {
        let xv = Arc::clone(&self.nodes[x.0].value);
        let n = xv.numel();
        let scale = if mean { 1.0 / n as f32 } else { 1.0 };
        let s = rd::sum(xv.data());
        let mut out = self.alloc(&[]);
        out.data_mut()[0] = if mean { s / n as f32 } else { s };
        self.push(out, Op::Reduce(ReduceOp::All { x, scale }), &[x])
    }

    /// Σ of all elements → shape `[]`. d/dx = 1.
    pub fn sum_all(&mut self, x: Var) -> Var {
        self.reduce_all(x, false)
    }

    /// Mean of all elements → shape `[]`. d/dx = 1/n.
    pub fn mean_all(&mut self, x: Var) -> Var {
        self.reduce_all(x, true)
    }

    #[track_caller]
    fn reduce_dim(&mut self, name: &str, x: Var, axis: usize, keepdim: bool, mean: bool) -> Var {
        let xv = Arc::clone(&self.nodes[x.0].value);
        assert!(
            axis < xv.rank(),
            "{name}: axis {axis} out of range for shape {:?}",
            xv.shape()
        );
        let (outer, n, inner) = split_at_axis(xv.shape(), axis);
        let mut out = self.alloc(&reduced_shape(xv.shape(), axis, keepdim));
        rd::sum_axis(out.data_mut(), xv.data(), outer, n, inner);
        let scale = if mean { 1.0 / n as f32 } else { 1.0 };
        if mean {
            for v in out.data_mut() {
                *v /= n as f32;
            }
        }
        self.push(out, Op::Reduce(ReduceOp::Dim { x, axis, scale }), &[x])
    }

    /// Σ over `axis` (kept as size 1 when `keepdim`). d/dx = 1 broadcast back.
    ///
    /// # Panics
    /// If `axis` is out of range.
    #[track_caller]
    pub fn sum_dim(&mut self, x: Var, axis: usize, keepdim: bool) -> Var {
        self.reduce_dim("sum_dim", x, axis, keepdim, false)
    }

    /// Mean over `axis`. d/dx = 1/n broadcast back.
    #[track_caller]
    pub fn mean_dim(&mut self, x: Var, axis: usize, keepdim: bool) -> Var {
        self.reduce_dim("mean_dim", x, axis, keepdim, true)
    }

    /// Max over `axis`. The gradient goes to the first argmax only.
    ///
    /// # Panics
    /// If `axis` is out of range or has length 0.
    #[track_caller]
    pub fn max_dim(&mut self, x: Var, axis: usize, keepdim: bool) -> Var {
        let xv = Arc::clone(&self.nodes[x.0].value);
        assert!(
            axis < xv.rank() && xv.shape()[axis] > 0,
            "max_dim: axis {axis} out of range or empty for shape {:?}",
            xv.shape()
        );
        let (outer, n, inner) = split_at_axis(xv.shape(), axis);
        let mut out = self.alloc(&reduced_shape(xv.shape(), axis, keepdim));
        let rg = self.any_requires_grad(&[x]);
        let mut argmax = if rg { vec![0; outer * inner] } else { vec![] };
        let arg = rg.then_some(&mut argmax[..]);
        rd::max_axis(out.data_mut(), arg, xv.data(), outer, n, inner);
        self.push(out, Op::Reduce(ReduceOp::Max { x, axis, argmax }), &[x])
    }

    #[track_caller]
    fn softmax_impl(&mut self, x: Var, axis: usize, log: bool) -> Var {
        let xv = Arc::clone(&self.nodes[x.0].value);
        let name = if log { "log_softmax" } else { "softmax" };
        assert!(
            axis < xv.rank(),
            "{name}: axis {axis} out of range for shape {:?}",
            xv.shape()
        );
        let (outer, n, inner) = split_at_axis(xv.shape(), axis);
        let mut out = self.alloc(xv.shape());
        let op = if log {
            rd::log_softmax(out.data_mut(), xv.data(), outer, n, inner);
            ReduceOp::LogSoftmax { x, axis }
        } else {
            rd::softmax(out.data_mut(), xv.data(), outer, n, inner);
            ReduceOp::Softmax { x, axis }
        };
        self.push(out, Op::Reduce(op), &[x])
    }

    /// `softmax(x)` along `axis` (max-shifted). d/dx: `y ⊙ (g − Σ g⊙y)`.
    ///
    /// # Panics
    /// If `axis` is out of range.
    #[track_caller]
    pub fn softmax(&mut self, x: Var, axis: usize) -> Var {
        self.softmax_impl(x, axis, false)
    }

    /// `log softmax(x) = x − logsumexp(x)` along `axis` (stable). d/dx: `g − softmax ⊙ Σ g`.
    #[track_caller]
    pub fn log_softmax(&mut self, x: Var, axis: usize) -> Var {
        self.softmax_impl(x, axis, true)
    }
}

pub(crate) fn backward(ctx: &mut BackwardCtx, out: Var, op: &ReduceOp, g: &Tensor) {
    match op {
        ReduceOp::All { x, scale } => {
            let gv = g.item() * scale;
            if let Some(d) = ctx.grad_mut(*x) {
                for v in d {
                    *v += gv;
                }
            }
        }
        &ReduceOp::Dim { x, axis, scale } => {
            let (outer, n, inner) = split_at_axis(ctx.value(x).shape(), axis);
            if let Some(d) = ctx.grad_mut(x) {
                rd::sum_axis_backward_acc(d, g.data(), scale, outer, n, inner);
            }
        }
        ReduceOp::Max { x, axis, argmax } => {
            let (outer, n, inner) = split_at_axis(ctx.value(*x).shape(), *axis);
            if let Some(d) = ctx.grad_mut(*x) {
                rd::max_axis_backward_acc(d, g.data(), argmax, outer, n, inner);
            }
        }
        &ReduceOp::Softmax { x, axis } | &ReduceOp::LogSoftmax { x, axis } => {
            let y = ctx.value(out);
            let (outer, n, inner) = split_at_axis(y.shape(), axis);
            let log = matches!(op, ReduceOp::LogSoftmax { .. });
            if let Some(d) = ctx.grad_mut(x) {
                if log {
                    rd::log_softmax_backward_acc(d, y.data(), g.data(), outer, n, inner);
                } else {
                    rd::softmax_backward_acc(d, y.data(), g.data(), outer, n, inner);
                }
            }
        }
    }
}
