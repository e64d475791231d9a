//! Ops that exist to test the gradient checker itself: `square_for_test`
//! (y = x², correct backward) and `broken_square_for_test` (same forward, a
//! deliberately wrong backward dy/dx = x), and `square_with_backward_factor_for_test`
//! (same forward, backward dy/dx = k·x for a chosen k: 1.9 is 5 % wrong, NaN
//! or ∞ a non-finite gradient). A checker that passes a wrong one cannot be
//! trusted.

use crate::backward::BackwardCtx;
use crate::tape::{Op, Tape, Var};
use tensor::Tensor;

/// Recorded ops of this family.
#[derive(Debug, Clone)]
pub enum TestingOp {
    Square { x: Var, k: f32 },
}

impl Tape {
    /// y = x² (elementwise). Test helper.
    #[doc(hidden)]
    pub fn square_for_test(&mut self, x: Var) -> Var {
        self.square_impl(x, 2.0)
    }

    /// y = x² with a wrong backward (returns x·g instead of 2x·g). Test helper.
    #[doc(hidden)]
    pub fn broken_square_for_test(&mut self, x: Var) -> Var {
        self.square_impl(x, 1.0)
    }

    /// y = x² with the backward k·x·g (k = 2 is right). Test helper.
    #[doc(hidden)]
    pub fn square_with_backward_factor_for_test(&mut self, x: Var, k: f32) -> Var {
        self.square_impl(x, k)
    }

    fn square_impl(&mut self, x: Var, k: f32) -> Var {
        let mut out = self.alloc_copy(x);
        for v in out.data_mut() {
            *v *= *v;
        }
        self.push(out, Op::Testing(TestingOp::Square { x, k }), &[x])
    }
}

pub(crate) fn backward(ctx: &mut BackwardCtx, _out: Var, op: &TestingOp, g: &Tensor) {
    match *op {
        TestingOp::Square { x, k } => {
            let xv = ctx.value(x).data();
            if let Some(dx) = ctx.grad_mut(x) {
                for ((d, &xi), &gi) in dx.iter_mut().zip(xv).zip(g.data()) {
                    *d += k * xi * gi;
                }
            }
        }
    }
}
