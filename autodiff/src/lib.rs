//! `autodiff` — reverse-mode automatic differentiation on a tape.
//!
//! A [`Tape`] is a Wengert list: it owns its nodes in creation order and a
//! [`Var`] is a `Copy` index into it. Creation order is a topological order,
//! so [`Tape::backward`] is one reverse loop. Each node records a closed
//! [`Op`] (grouped by family) holding its parents and the small context its
//! backward needs; input values are read back from the tape.
//!
//! Parameters live outside the tape in [`Params`] (named, `Arc`-shared so an
//! actor snapshot is a cheap clone and the optimiser copies on write).
//! `tape.param(&params, id)` gives one leaf per parameter per tape; backward
//! returns [`Gradients`] keyed by [`ParamId`] (and by `Var` for leaves created
//! with [`Tape::input_with_grad`]).
//!
//! Adding an op (see STYLE.md §3): a kernel in `tensor`, a variant in the
//! family enum of `ops/<family>.rs`, a `Tape` method and a `backward_<op>`
//! beside it, then a gradient check in `tests/gradcheck_<family>.rs`.

pub mod backward;
pub mod gradcheck;
pub mod ops;
pub mod params;
pub mod tape;

pub use backward::Gradients;
pub use ops::norm::{BnArgs, BnMode};
pub use ops::rnn::CellWeights;
pub use params::{ParamId, ParamKind, Params};
pub use tape::{Node, Op, Tape, Var};
pub use tensor::Tensor;
