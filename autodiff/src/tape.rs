//! The tape: nodes in creation order, `Var` handles, the closed `Op` enum.

use crate::ops;
use crate::params::{ParamId, ParamKind, Params};
use std::collections::HashMap;
use std::sync::Arc;
use tensor::{Pool, Tensor};

/// Handle to a node of a [`Tape`]: an index, valid until `clear()`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Var(pub(crate) usize);

impl Var {
    /// Position of the node on its tape.
    pub fn index(self) -> usize {
        self.0
    }
}

/// What produced a node. One variant per op family; each family's enum (in
/// `ops/<family>.rs`) holds the parents and the context its backward needs.
#[derive(Debug, Clone)]
pub enum Op {
    /// An input or constant (or any node recorded without gradient).
    Leaf,
    /// The leaf of a trainable parameter.
    Param(ParamId),
    Elementwise(ops::elementwise::ElementwiseOp),
    Matmul(ops::matmul::MatmulOp),
    Reduce(ops::reduce::ReduceOp),
    Shape(ops::shape::ShapeOp),
    Loss(ops::loss::LossOp),
    Conv(ops::conv::ConvOp),
    Norm(ops::norm::NormOp),
    Rnn(ops::rnn::RnnOp),
    Random(ops::random::RandomOp),
    /// Ops that exist only to test the gradient checker.
    Testing(ops::testing::TestingOp),
}

/// One recorded value.
#[derive(Debug)]
pub struct Node {
    pub value: Arc<Tensor>,
    pub op: Op,
    pub requires_grad: bool,
}

/// A Wengert list of recorded ops.
///
/// Buffers of cleared nodes go to an internal [`Pool`] and are handed out
/// again by [`Tape::alloc`], so a tape reused across steps stops allocating.
#[derive(Debug)]
pub struct Tape {
    pub(crate) nodes: Vec<Node>,
    pub(crate) pool: Pool,
    grad_enabled: bool,
    param_leaves: HashMap<ParamId, Var>,
    /// Leaves created with `input_with_grad`, reported back by `backward`.
    pub(crate) grad_leaves: Vec<Var>,
    /// Batch statistics of BatchNorm layers run in train mode, to be folded into
    /// the running-stat buffers by the caller (see `nn::BatchNorm`).
    pub bn_updates: Vec<BnUpdate>,
}

/// Batch statistics recorded by a train-mode batch norm: the caller folds
/// them into the running buffers with its momentum.
#[derive(Debug, Clone)]
pub struct BnUpdate {
    pub running_mean: ParamId,
    pub running_var: ParamId,
    pub batch_mean: Vec<f32>,
    /// Unbiased (divide by N − 1) batch variance, as PyTorch uses for the running stat.
    pub batch_var_unbiased: Vec<f32>,
}

impl Default for Tape {
    fn default() -> Self {
        Self::new()
    }
}

impl Tape {
    /// A tape that records gradients.
    pub fn new() -> Self {
        Self {
            nodes: Vec::new(),
            pool: Pool::new(),
            grad_enabled: true,
            param_leaves: HashMap::new(),
            grad_leaves: Vec::new(),
            bn_updates: Vec::new(),
        }
    }

    /// A tape that records no gradient context (actors, evaluation).
    pub fn no_grad() -> Self {
        let mut t = Self::new();
        t.grad_enabled = false;
        t
    }

    pub fn grad_enabled(&self) -> bool {
        self.grad_enabled
    }

    /// Turn gradient recording on or off for the nodes pushed from now on.
    pub fn set_grad_enabled(&mut self, on: bool) {
        self.grad_enabled = on;
    }

    pub fn len(&self) -> usize {
        self.nodes.len()
    }

    pub fn is_empty(&self) -> bool {
        self.nodes.is_empty()
    }

    /// Forget every node, keeping their buffers for reuse.
    pub fn clear(&mut self) {
        for node in self.nodes.drain(..) {
            if let Ok(t) = Arc::try_unwrap(node.value) {
                self.pool.put(t.into_vec());
            }
        }
        self.param_leaves.clear();
        self.grad_leaves.clear();
        self.bn_updates.clear();
        self.pool.end_cycle();
    }

    /// Keep the buffers of a backward pass's gradients for reuse, once they
    /// have been applied: the next backward takes them again instead of
    /// allocating (and page-faulting) every parameter's gradient afresh.
    pub fn recycle(&mut self, grads: crate::backward::Gradients) {
        for t in grads.params.into_values().chain(grads.leaves.into_values()) {
            self.pool.put(t.into_vec());
        }
    }

    /// Value of a node.
    #[track_caller]
    pub fn value(&self, v: Var) -> &Tensor {
        match self.nodes.get(v.0) {
            Some(n) => &n.value,
            None => panic!(
                "stale Var {} on a tape of {} nodes (was the tape cleared?)",
                v.0,
                self.nodes.len()
            ),
        }
    }

    /// Shape of a node's value.
    #[track_caller]
    pub fn shape(&self, v: Var) -> &[usize] {
        self.value(v).shape()
    }

    pub fn requires_grad(&self, v: Var) -> bool {
        self.nodes[v.0].requires_grad
    }

    pub fn node(&self, v: Var) -> &Node {
        &self.nodes[v.0]
    }

    /// A tensor of `shape` with unspecified contents, from the pool.
    pub fn alloc(&mut self, shape: &[usize]) -> Tensor {
        self.pool.tensor_uninit(shape)
    }

    /// A tensor of zeros of `shape`, from the pool.
    pub fn alloc_zeroed(&mut self, shape: &[usize]) -> Tensor {
        self.pool.tensor_zeroed(shape)
    }

    /// A copy of the value of `v` in a pooled buffer (to modify in place).
    pub fn alloc_copy(&mut self, v: Var) -> Tensor {
        let src = Arc::clone(&self.nodes[v.0].value);
        let mut t = self.alloc(src.shape());
        t.data_mut().copy_from_slice(src.data());
        t
    }

    /// Record a node computed from `parents`. It requires a gradient when
    /// recording is on and any parent does; otherwise the op (and its saved
    /// context) is dropped and the node is a plain leaf.
    pub fn push(&mut self, value: Tensor, op: Op, parents: &[Var]) -> Var {
        let rg = self.grad_enabled && parents.iter().any(|p| self.nodes[p.0].requires_grad);
        let op = if rg { op } else { Op::Leaf };
        self.push_raw(Arc::new(value), op, rg)
    }

    /// Whether a node computed from `parents` would require a gradient; ops use
    /// it to skip saving context that backward will never read.
    pub fn any_requires_grad(&self, parents: &[Var]) -> bool {
        self.grad_enabled && parents.iter().any(|p| self.nodes[p.0].requires_grad)
    }

    fn push_raw(&mut self, value: Arc<Tensor>, op: Op, requires_grad: bool) -> Var {
        self.nodes.push(Node {
            value,
            op,
            requires_grad,
        });
        Var(self.nodes.len() - 1)
    }

    /// A constant input (no gradient). Pass an `Arc<Tensor>` to share a
    /// large input across steps without copying it.
    pub fn input(&mut self, value: impl Into<Arc<Tensor>>) -> Var {
        self.push_raw(value.into(), Op::Leaf, false)
    }

    /// An input whose gradient `backward` reports (gradient checks, probes).
    pub fn input_with_grad(&mut self, value: impl Into<Arc<Tensor>>) -> Var {
        let rg = self.grad_enabled;
        let v = self.push_raw(value.into(), Op::Leaf, rg);
        if rg {
            self.grad_leaves.push(v);
        }
        v
    }

    /// The leaf of parameter `id` (one per parameter per tape, so uses at every
    /// time step accumulate into one gradient). Buffers give constant leaves.
    pub fn param(&mut self, params: &Params, id: ParamId) -> Var {
        if let Some(&v) = self.param_leaves.get(&id) {
            return v;
        }
        let trainable = params.kind(id) == ParamKind::Trainable;
        let rg = self.grad_enabled && trainable;
        let op = if rg { Op::Param(id) } else { Op::Leaf };
        let v = self.push_raw(params.get_arc(id), op, rg);
        self.param_leaves.insert(id, v);
        v
    }

    /// The parameter's value as a constant leaf (no gradient), e.g. for a
    /// target network read through the same model code.
    pub fn param_const(&mut self, params: &Params, id: ParamId) -> Var {
        self.push_raw(params.get_arc(id), Op::Leaf, false)
    }

    /// Stop gradients: same value, no parents.
    pub fn detach(&mut self, x: Var) -> Var {
        let value = Arc::clone(&self.nodes[x.0].value);
        self.push_raw(value, Op::Leaf, false)
    }
}
