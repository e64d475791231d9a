//! Ops that exist to test the gradient checker itself: `square_for_test`
//! (y = x², correct backward) and `broken_square_for_test` (same forward, a
//! deliberately wrong backward dy/dx = x). A checker that passes the second
//! one cannot be trusted.

use crate::backward::BackwardCtx;
use crate::tape::{Op, Tape, Var};
use tensor::Tensor;

/// Recorded ops of this family.
#[derive(Debug, Clone)]
pub enum TestingOp {
    Square { x: Var, broken: bool },
}

impl Tape {
    /// y = x² (elementwise). Test helper.
    #[doc(hidden)]
    pub fn square_for_test(&mut self, x: Var) -> Var {
        self.square_impl(x, false)
    }

    /// y = x² with a wrong backward (returns x·g instead of 2x·g). Test helper.
    #[doc(hidden)]
    pub fn broken_square_for_test(&mut self, x: Var) -> Var {
        self.square_impl(x, true)
    }

    fn square_impl(&mut self, x: Var, broken: bool) -> Var {
        let mut out = self.alloc_copy(x);
        for v in out.data_mut() {
            *v *= *v;
        }
        self.push(out, Op::Testing(TestingOp::Square { x, broken }), &[x])
    }
}

pub(crate) fn backward(ctx: &mut BackwardCtx, _out: Var, op: &TestingOp, g: &Tensor) {
    match *op {
        TestingOp::Square { x, broken } => {
            let k = if broken { 1.0 } else { 2.0 };
            let xv = ctx.value(x).data();
            if let Some(dx) = ctx.grad_mut(x) {
                for ((d, &xi), &gi) in dx.iter_mut().zip(xv).zip(g.data()) {
                    *d += k * xi * gi;
                }
            }
        }
    }
}
