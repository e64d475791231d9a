//! The reverse pass. The `match` here only routes each node to its family's
//! `backward`; the math lives beside each op's forward in `ops/<family>.rs`.

use crate::ops;
use crate::params::ParamId;
use crate::tape::{Node, Op, Tape, Var};
use std::collections::{BTreeMap, HashMap};
use tensor::{Pool, Tensor};

/// Gradients from one backward pass.
#[derive(Debug, Default, Clone)]
pub struct Gradients {
    /// Gradient of every trainable parameter reached, by id (ordered).
    pub params: BTreeMap<ParamId, Tensor>,
    /// Gradients of the leaves created with `Tape::input_with_grad`.
    pub leaves: HashMap<Var, Tensor>,
}

impl Gradients {
    pub fn param(&self, id: ParamId) -> Option<&Tensor> {
        self.params.get(&id)
    }

    pub fn leaf(&self, v: Var) -> Option<&Tensor> {
        self.leaves.get(&v)
    }

    /// Add another pass's parameter gradients into these (gradient accumulation).
    pub fn accumulate(&mut self, other: Gradients) {
        for (id, g) in other.params {
            match self.params.get_mut(&id) {
                Some(acc) => {
                    for (a, b) in acc.data_mut().iter_mut().zip(g.data()) {
                        *a += b;
                    }
                }
                None => {
                    self.params.insert(id, g);
                }
            }
        }
    }
}

/// What a family's backward sees: the nodes (for saved inputs and outputs),
/// the gradient slots of all nodes, and the buffer pool.
pub struct BackwardCtx<'a> {
    pub nodes: &'a [Node],
    grads: &'a mut [Option<Tensor>],
    pool: &'a mut Pool,
}

impl<'a> BackwardCtx<'a> {
    /// Value of a node (borrowed from the tape, not from the context, so it
    /// can be held while gradient slots are written).
    pub fn value(&self, v: Var) -> &'a Tensor {
        &self.nodes[v.0].value
    }

    /// Whether the gradient of `v` is wanted.
    pub fn needs(&self, v: Var) -> bool {
        self.nodes[v.0].requires_grad
    }

    /// The gradient slot of `v` as a mutable slice to add into (zeros the
    /// first time), or `None` when `v` needs no gradient.
    pub fn grad_mut(&mut self, v: Var) -> Option<&mut [f32]> {
        if !self.nodes[v.0].requires_grad {
            return None;
        }
        let slot = &mut self.grads[v.0];
        if slot.is_none() {
            let shape = self.nodes[v.0].value.shape();
            let n = tensor::tensor::numel(shape);
            *slot = Some(Tensor::from_vec(shape, self.pool.take_zeroed(n)));
        }
        Some(slot.as_mut().expect("just filled").data_mut())
    }

    /// The gradient slot of `v` for a kernel that can either overwrite or
    /// add: `(slot, Acc::Replace)` when the slot was empty (its contents are
    /// then unspecified and every element must be written), `(slot,
    /// Acc::Add)` when it already holds a gradient. Saves the zeroing pass
    /// of [`BackwardCtx::grad_mut`].
    pub fn grad_slot(&mut self, v: Var) -> Option<(&mut [f32], tensor::matmul::Acc)> {
        if !self.nodes[v.0].requires_grad {
            return None;
        }
        let slot = &mut self.grads[v.0];
        let acc = if slot.is_none() {
            let shape = self.nodes[v.0].value.shape();
            let n = tensor::tensor::numel(shape);
            *slot = Some(Tensor::from_vec(shape, self.pool.take_uninit(n)));
            tensor::matmul::Acc::Replace
        } else {
            tensor::matmul::Acc::Add
        };
        Some((slot.as_mut().expect("just filled").data_mut(), acc))
    }

    /// Whether `v`'s slot is still empty (a kernel may then write with
    /// `Replace` into [`BackwardCtx::grad_mut`] instead of adding).
    pub fn grad_is_fresh(&self, v: Var) -> bool {
        self.grads[v.0].is_none()
    }

    /// Add a whole tensor into the gradient of `v` (moved in when the slot is empty).
    #[track_caller]
    pub fn accumulate(&mut self, v: Var, g: Tensor) {
        if !self.nodes[v.0].requires_grad {
            self.pool.put(g.into_vec());
            return;
        }
        assert_eq!(
            g.shape(),
            self.nodes[v.0].value.shape(),
            "backward: gradient shape {:?} for a node of shape {:?}",
            g.shape(),
            self.nodes[v.0].value.shape()
        );
        match &mut self.grads[v.0] {
            slot @ None => *slot = Some(g),
            Some(acc) => {
                tensor::elementwise::add_assign(acc.data_mut(), g.data());
                self.pool.put(g.into_vec());
            }
        }
    }

    /// A pooled scratch tensor with unspecified contents.
    pub fn alloc(&mut self, shape: &[usize]) -> Tensor {
        self.pool.tensor_uninit(shape)
    }

    /// A pooled scratch tensor of zeros.
    pub fn alloc_zeroed(&mut self, shape: &[usize]) -> Tensor {
        self.pool.tensor_zeroed(shape)
    }

    /// Return a scratch buffer to the pool.
    pub fn recycle(&mut self, t: Tensor) {
        self.pool.put(t.into_vec());
    }
}

impl Tape {
    /// Backward from a scalar `loss` (seed gradient 1).
    ///
    /// # Panics
    /// If `loss` has more than one element.
    #[track_caller]
    pub fn backward(&mut self, loss: Var) -> Gradients {
        let shape = self.shape(loss).to_vec();
        assert_eq!(
            tensor::tensor::numel(&shape),
            1,
            "backward: loss must be a scalar, got shape {shape:?}"
        );
        self.backward_with(loss, Tensor::ones(&shape))
    }

    /// Backward from any node with an explicit seed gradient of its shape.
    #[track_caller]
    pub fn backward_with(&mut self, out: Var, seed: Tensor) -> Gradients {
        assert_eq!(
            seed.shape(),
            self.shape(out),
            "backward_with: seed shape {:?} differs from output shape {:?}",
            seed.shape(),
            self.shape(out)
        );
        let n = out.0 + 1;
        let mut grads: Vec<Option<Tensor>> = Vec::with_capacity(n);
        grads.resize_with(n, || None);
        let mut result = Gradients::default();
        if self.nodes[out.0].requires_grad {
            grads[out.0] = Some(seed);
        }
        let Tape {
            nodes,
            pool,
            grad_leaves,
            ..
        } = self;
        let leaf_set: std::collections::HashSet<usize> = grad_leaves.iter().map(|v| v.0).collect();
        for i in (0..n).rev() {
            let Some(g) = grads[i].take() else { continue };
            let op = &nodes[i].op;
            match op {
                Op::Leaf => {
                    if leaf_set.contains(&i) {
                        result.leaves.insert(Var(i), g);
                    } else {
                        pool.put(g.into_vec());
                    }
                    continue;
                }
                Op::Param(id) => {
                    result.params.insert(*id, g);
                    continue;
                }
                _ => {}
            }
            let mut ctx = BackwardCtx {
                nodes: &nodes[..],
                grads: &mut grads[..],
                pool,
            };
            let out = Var(i);
            match op {
                Op::Leaf | Op::Param(_) => unreachable!("handled above"),
                Op::Elementwise(o) => ops::elementwise::backward(&mut ctx, out, o, &g),
                Op::Matmul(o) => ops::matmul::backward(&mut ctx, out, o, &g),
                Op::Reduce(o) => ops::reduce::backward(&mut ctx, out, o, &g),
                Op::Shape(o) => ops::shape::backward(&mut ctx, out, o, &g),
                Op::Loss(o) => ops::loss::backward(&mut ctx, out, o, &g),
                Op::Conv(o) => ops::conv::backward(&mut ctx, out, o, &g),
                Op::Norm(o) => ops::norm::backward(&mut ctx, o, &g),
                Op::Rnn(o) => ops::rnn::backward(&mut ctx, out, o, &g),
                Op::Random(o) => ops::random::backward(&mut ctx, out, o, &g),
                Op::Testing(o) => ops::testing::backward(&mut ctx, out, o, &g),
            }
            pool.put(g.into_vec());
        }
        result
    }
}
