//! Shape ops: reshape, permute, concat, narrow, index_select, gather, embedding lookup, broadcast_to.
//!
//! All forwards materialise into a pooled buffer (no views); kernels are in
//! `tensor::tensor` (and `tensor::elementwise` for broadcasting). Backwards
//! are the adjoint copies: permute by the inverse permutation, narrow into
//! its slice, index_select / gather / embedding by scatter-add (repeated
//! indices accumulate in index order, so results are deterministic),
//! broadcast_to by summing over the broadcast dimensions.
//!
//! To add an op: a variant, a `Tape` method, a `backward` arm, and a check
//! in `tests/suite/gradcheck_shape.rs`.

use crate::backward::BackwardCtx;
use crate::tape::{Op, Tape, Var};
use std::sync::Arc;
use tensor::elementwise::{self as ew, Broadcast};
use tensor::tensor::{self as tt, numel};
use tensor::Tensor;

/// Recorded ops of this family.
#[derive(Debug, Clone)]
pub enum ShapeOp {
    Reshape {
        x: Var,
    },
    Permute {
        x: Var,
        axes: Vec<usize>,
    },
    Concat {
        parts: Vec<Var>,
        axis: usize,
    },
    Narrow {
        x: Var,
        axis: usize,
        start: usize,
    },
    IndexSelect {
        x: Var,
        axis: usize,
        idx: Vec<usize>,
    },
    Gather {
        x: Var,
        axis: usize,
        idx: Vec<usize>,
    },
    Embedding {
        table: Var,
        ids: Vec<usize>,
        padding_idx: Option<usize>,
    },
    BroadcastTo {
        x: Var,
    },
}

impl Tape {
    fn shape_value(&self, x: Var) -> Arc<Tensor> {
        Arc::clone(&self.nodes[x.0].value)
    }

    /// Same elements, new shape (copied into a pooled buffer). d/dx: reshape back.
    ///
    /// # Panics
    /// If the element counts differ.
    #[track_caller]
    pub fn reshape(&mut self, x: Var, shape: &[usize]) -> Var {
        let xv = self.shape_value(x);
        assert_eq!(
            numel(shape),
            xv.numel(),
            "reshape: cannot view {:?} as {shape:?}",
            xv.shape()
        );
        let mut out = self.alloc(shape);
        tensor::par::copy(out.data_mut(), xv.data());
        self.push(out, Op::Shape(ShapeOp::Reshape { x }), &[x])
    }

    /// Axis permutation: `out.shape[i] = x.shape[axes[i]]`. d/dx: the inverse permutation.
    ///
    /// # Panics
    /// If `axes` is not a permutation of `0..rank`.
    #[track_caller]
    pub fn permute(&mut self, x: Var, axes: &[usize]) -> Var {
        let xv = self.shape_value(x);
        tt::check_permutation(axes, xv.shape());
        let shape: Vec<usize> = axes.iter().map(|&a| xv.shape()[a]).collect();
        let mut out = self.alloc(&shape);
        tt::permute_into(out.data_mut(), xv.data(), xv.shape(), axes);
        let op = ShapeOp::Permute {
            x,
            axes: axes.to_vec(),
        };
        self.push(out, Op::Shape(op), &[x])
    }

    /// Concatenation along `axis` (other dims equal). d/d part: its slice of g.
    ///
    /// # Panics
    /// If `parts` is empty or the shapes disagree off `axis`.
    #[track_caller]
    pub fn concat(&mut self, parts: &[Var], axis: usize) -> Var {
        let vals: Vec<Arc<Tensor>> = parts.iter().map(|&p| self.shape_value(p)).collect();
        let refs: Vec<&Tensor> = vals.iter().map(|v| &**v).collect();
        let shape = tt::concat_shape(&refs, axis);
        let mut out = self.alloc(&shape);
        tt::concat_into(out.data_mut(), &refs, axis);
        let op = ShapeOp::Concat {
            parts: parts.to_vec(),
            axis,
        };
        self.push(out, Op::Shape(op), parts)
    }

    /// Entries `start..start+len` along `axis`. d/dx: g placed in that slice, zeros elsewhere.
    ///
    /// # Panics
    /// If the range exceeds the axis.
    #[track_caller]
    pub fn narrow(&mut self, x: Var, axis: usize, start: usize, len: usize) -> Var {
        let xv = self.shape_value(x);
        assert!(
            axis < xv.rank(),
            "narrow: axis {axis} out of range for shape {:?}",
            xv.shape()
        );
        let mut shape = xv.shape().to_vec();
        shape[axis] = len;
        let mut out = self.alloc(&shape);
        tt::narrow_into(out.data_mut(), xv.data(), xv.shape(), axis, start, len);
        let op = ShapeOp::Narrow { x, axis, start };
        self.push(out, Op::Shape(op), &[x])
    }

    /// Slices `idx` along `axis` (`out.shape[axis] = idx.len()`, repeats
    /// allowed). d/dx: scatter-add of g (repeats accumulate).
    ///
    /// # Panics
    /// If an index is out of range.
    #[track_caller]
    pub fn index_select(&mut self, x: Var, axis: usize, idx: &[usize]) -> Var {
        let xv = self.shape_value(x);
        assert!(
            axis < xv.rank(),
            "index_select: axis {axis} out of range for shape {:?}",
            xv.shape()
        );
        let mut shape = xv.shape().to_vec();
        shape[axis] = idx.len();
        let mut out = self.alloc(&shape);
        tt::index_select_into(out.data_mut(), xv.data(), xv.shape(), axis, idx);
        let idx = if self.any_requires_grad(&[x]) {
            idx.to_vec()
        } else {
            vec![]
        };
        self.push(out, Op::Shape(ShapeOp::IndexSelect { x, axis, idx }), &[x])
    }

    /// PyTorch `gather`: `out[o, j, i] = x[o, idx[o, j, i], i]` along `axis`.
    /// `idx` is the flattened index tensor of the output's shape, which is
    /// `x`'s shape with `axis` resized to `idx.len() / (other dims)`.
    /// d/dx: scatter-add of g.
    ///
    /// # Panics
    /// If `idx.len()` does not fit the shape or an index is out of range.
    #[track_caller]
    pub fn gather(&mut self, x: Var, axis: usize, idx: &[usize]) -> Var {
        let xv = self.shape_value(x);
        assert!(
            axis < xv.rank(),
            "gather: axis {axis} out of range for shape {:?}",
            xv.shape()
        );
        let shape = tt::gather_shape(xv.shape(), axis, idx.len());
        let mut out = self.alloc(&shape);
        tt::gather_into(out.data_mut(), xv.data(), xv.shape(), axis, idx);
        let idx = if self.any_requires_grad(&[x]) {
            idx.to_vec()
        } else {
            vec![]
        };
        self.push(out, Op::Shape(ShapeOp::Gather { x, axis, idx }), &[x])
    }

    /// Embedding lookup: `table [V, D]`, `ids` → `[ids.len(), D]`. Ids equal to
    /// `padding_idx` give a zero row and never send gradient to the table
    /// (PyTorch's padding row, which it keeps at its zero initialisation).
    /// d/dtable: scatter-add of g's rows.
    ///
    /// # Panics
    /// If `table` is not 2-d or an id is out of range.
    #[track_caller]
    pub fn embedding(&mut self, table: Var, ids: &[usize], padding_idx: Option<usize>) -> Var {
        let tv = self.shape_value(table);
        assert_eq!(
            tv.rank(),
            2,
            "embedding: table must be [V, D], got {:?}",
            tv.shape()
        );
        let d = tv.shape()[1];
        let mut out = self.alloc(&[ids.len(), d]);
        tt::embedding_into(out.data_mut(), tv.data(), d, ids, padding_idx);
        let ids = if self.any_requires_grad(&[table]) {
            ids.to_vec()
        } else {
            vec![]
        };
        let op = ShapeOp::Embedding {
            table,
            ids,
            padding_idx,
        };
        self.push(out, Op::Shape(op), &[table])
    }

    /// Repeat `x` to `shape` (same rank; each dim of `x` equal or 1).
    /// d/dx: g summed over the broadcast dims.
    ///
    /// # Panics
    /// If `x` does not broadcast to `shape`.
    #[track_caller]
    pub fn broadcast_to(&mut self, x: Var, shape: &[usize]) -> Var {
        let xv = self.shape_value(x);
        let bc = Broadcast::new("broadcast_to", shape, xv.shape());
        let mut out = self.alloc(shape);
        ew::broadcast_into(out.data_mut(), xv.data(), &bc);
        self.push(out, Op::Shape(ShapeOp::BroadcastTo { x }), &[x])
    }
}

pub(crate) fn backward(ctx: &mut BackwardCtx, _out: Var, op: &ShapeOp, g: &Tensor) {
    let gd = g.data();
    match op {
        &ShapeOp::Reshape { x } => {
            if let Some(d) = ctx.grad_mut(x) {
                ew::add_assign(d, gd);
            }
        }
        ShapeOp::Permute { x, axes } => {
            if !ctx.needs(*x) {
                return;
            }
            let inv = tt::inverse_permutation(axes);
            let mut t = ctx.alloc(ctx.value(*x).shape());
            tt::permute_into(t.data_mut(), gd, g.shape(), &inv);
            ctx.accumulate(*x, t);
        }
        ShapeOp::Concat { parts, axis } => {
            let mut start = 0;
            for &p in parts {
                let len = ctx.value(p).shape()[*axis];
                if let Some(d) = ctx.grad_mut(p) {
                    tt::narrow_acc(d, gd, g.shape(), *axis, start, len);
                }
                start += len;
            }
        }
        &ShapeOp::Narrow { x, axis, start } => {
            let xs = ctx.value(x).shape();
            let len = g.shape()[axis];
            if let Some(d) = ctx.grad_mut(x) {
                tt::narrow_backward_acc(d, gd, xs, axis, start, len);
            }
        }
        ShapeOp::IndexSelect { x, axis, idx } => {
            let xs = ctx.value(*x).shape();
            if let Some(d) = ctx.grad_mut(*x) {
                tt::index_add(d, gd, xs, *axis, idx);
            }
        }
        ShapeOp::Gather { x, axis, idx } => {
            let xs = ctx.value(*x).shape();
            if let Some(d) = ctx.grad_mut(*x) {
                tt::scatter_add(d, gd, xs, *axis, idx);
            }
        }
        ShapeOp::Embedding {
            table,
            ids,
            padding_idx,
        } => {
            let dim = ctx.value(*table).shape()[1];
            if let Some(d) = ctx.grad_mut(*table) {
                tt::embedding_backward_acc(d, gd, dim, ids, *padding_idx);
            }
        }
        &ShapeOp::BroadcastTo { x } => {
            let bc = Broadcast::new("broadcast_to backward", g.shape(), ctx.value(x).shape());
            if let Some(d) = ctx.grad_mut(x) {
                ew::broadcast_reduce_acc(d, gd, None, &bc);
            }
        }
    }
}
