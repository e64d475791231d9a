//! Elementwise arithmetic and activations: add, sub, mul, div (same shape and explicit broadcast), neg, scale, add_scalar, relu, sigmoid, tanh, exp, log, softplus, square, sqrt.
//!
//! Every forward computes into a pooled buffer with a kernel from
//! `tensor::elementwise`; every backward adds into the parents' gradient
//! slots with an `*_acc` kernel. Backwards that need the forward output
//! (sigmoid, tanh, exp, sqrt) read it from the tape (`ctx.value(out)`)
//! instead of saving a copy.
//!
//! Broadcasting is explicit: `broadcast_*` take `b` of `a`'s rank with every
//! dimension equal to `a`'s or 1; `b`'s gradient is reduced over the
//! broadcast dimensions in a fixed order.
//!
//! To add an op: a variant below, a `Tape` method (usually through
//! `unary`/`binary`), and a `backward_<op>` arm; then a gradient check in
//! `tests/suite/gradcheck_elementwise.rs`.

use crate::backward::BackwardCtx;
use crate::tape::{Op, Tape, Var};
use std::sync::Arc;
use tensor::elementwise::{self as ew, BinOp, Broadcast};
use tensor::Tensor;

/// Recorded ops of this family.
#[derive(Debug, Clone)]
pub enum ElementwiseOp {
    Add {
        a: Var,
        b: Var,
    },
    Sub {
        a: Var,
        b: Var,
    },
    Mul {
        a: Var,
        b: Var,
    },
    Div {
        a: Var,
        b: Var,
    },
    /// `a ∘ broadcast(b)`.
    Broadcast {
        op: BinOp,
        a: Var,
        b: Var,
    },
    Neg {
        x: Var,
    },
    Scale {
        x: Var,
        c: f32,
    },
    AddScalar {
        x: Var,
    },
    Relu {
        x: Var,
    },
    Sigmoid {
        x: Var,
    },
    Tanh {
        x: Var,
    },
    Exp {
        x: Var,
    },
    Log {
        x: Var,
    },
    Softplus {
        x: Var,
    },
    Square {
        x: Var,
    },
    Sqrt {
        x: Var,
    },
}

impl Tape {
    fn unary(&mut self, x: Var, op: ElementwiseOp, k: impl Fn(&mut [f32], &[f32])) -> Var {
        let src = Arc::clone(&self.nodes[x.0].value);
        let mut out = self.alloc(src.shape());
        k(out.data_mut(), src.data());
        self.push(out, Op::Elementwise(op), &[x])
    }

    #[track_caller]
    fn binary(
        &mut self,
        name: &str,
        a: Var,
        b: Var,
        op: ElementwiseOp,
        k: fn(&mut [f32], &[f32], &[f32]),
    ) -> Var {
        let (av, bv) = (
            Arc::clone(&self.nodes[a.0].value),
            Arc::clone(&self.nodes[b.0].value),
        );
        assert_eq!(
            av.shape(),
            bv.shape(),
            "{name}: shapes {:?} and {:?} differ (use broadcast_{name} to broadcast)",
            av.shape(),
            bv.shape()
        );
        let mut out = self.alloc(av.shape());
        k(out.data_mut(), av.data(), bv.data());
        self.push(out, Op::Elementwise(op), &[a, b])
    }

    /// `a + b`, same shape. d/da = 1, d/db = 1.
    ///
    /// # Panics
    /// If the shapes differ.
    #[track_caller]
    pub fn add(&mut self, a: Var, b: Var) -> Var {
        self.binary("add", a, b, ElementwiseOp::Add { a, b }, ew::add)
    }

    /// `a − b`, same shape. d/da = 1, d/db = −1.
    #[track_caller]
    pub fn sub(&mut self, a: Var, b: Var) -> Var {
        self.binary("sub", a, b, ElementwiseOp::Sub { a, b }, ew::sub)
    }

    /// `a ⊙ b`, same shape. d/da = b, d/db = a.
    #[track_caller]
    pub fn mul(&mut self, a: Var, b: Var) -> Var {
        self.binary("mul", a, b, ElementwiseOp::Mul { a, b }, ew::mul)
    }

    /// `a / b`, same shape. d/da = 1/b, d/db = −a/b².
    #[track_caller]
    pub fn div(&mut self, a: Var, b: Var) -> Var {
        self.binary("div", a, b, ElementwiseOp::Div { a, b }, ew::div)
    }

    #[track_caller]
    fn broadcast_binary(&mut self, name: &str, op: BinOp, a: Var, b: Var) -> Var {
        let (av, bv) = (
            Arc::clone(&self.nodes[a.0].value),
            Arc::clone(&self.nodes[b.0].value),
        );
        let bc = Broadcast::new(name, av.shape(), bv.shape());
        let mut out = self.alloc(av.shape());
        ew::broadcast_binary(out.data_mut(), av.data(), bv.data(), &bc, op);
        self.push(
            out,
            Op::Elementwise(ElementwiseOp::Broadcast { op, a, b }),
            &[a, b],
        )
    }

    /// `a + broadcast(b)`: `b` has `a`'s rank, each dim equal to `a`'s or 1
    /// (output has `a`'s shape). d/db sums over the broadcast dims.
    ///
    /// # Panics
    /// If `b` does not broadcast to `a`.
    #[track_caller]
    pub fn broadcast_add(&mut self, a: Var, b: Var) -> Var {
        self.broadcast_binary("broadcast_add", BinOp::Add, a, b)
    }

    /// `a − broadcast(b)` (see [`Tape::broadcast_add`]).
    #[track_caller]
    pub fn broadcast_sub(&mut self, a: Var, b: Var) -> Var {
        self.broadcast_binary("broadcast_sub", BinOp::Sub, a, b)
    }

    /// `a ⊙ broadcast(b)` (see [`Tape::broadcast_add`]).
    #[track_caller]
    pub fn broadcast_mul(&mut self, a: Var, b: Var) -> Var {
        self.broadcast_binary("broadcast_mul", BinOp::Mul, a, b)
    }

    /// `a / broadcast(b)` (see [`Tape::broadcast_add`]).
    #[track_caller]
    pub fn broadcast_div(&mut self, a: Var, b: Var) -> Var {
        self.broadcast_binary("broadcast_div", BinOp::Div, a, b)
    }

    /// `−x`. d/dx = −1.
    pub fn neg(&mut self, x: Var) -> Var {
        self.unary(x, ElementwiseOp::Neg { x }, ew::neg)
    }

    /// `c·x`. d/dx = c.
    pub fn scale(&mut self, x: Var, c: f32) -> Var {
        self.unary(x, ElementwiseOp::Scale { x, c }, |d, s| ew::scale(d, s, c))
    }

    /// `x + c`. d/dx = 1.
    pub fn add_scalar(&mut self, x: Var, c: f32) -> Var {
        self.unary(x, ElementwiseOp::AddScalar { x }, |d, s| {
            ew::add_scalar(d, s, c)
        })
    }

    /// `max(x, 0)`. d/dx = [x > 0].
    pub fn relu(&mut self, x: Var) -> Var {
        self.unary(x, ElementwiseOp::Relu { x }, ew::relu)
    }

    /// `σ(x) = 1/(1+e^−x)`. d/dx = σ(1−σ).
    pub fn sigmoid(&mut self, x: Var) -> Var {
        self.unary(x, ElementwiseOp::Sigmoid { x }, ew::sigmoid)
    }

    /// `tanh x`. d/dx = 1 − tanh².
    pub fn tanh(&mut self, x: Var) -> Var {
        self.unary(x, ElementwiseOp::Tanh { x }, ew::tanh)
    }

    /// `e^x`. d/dx = e^x.
    pub fn exp(&mut self, x: Var) -> Var {
        self.unary(x, ElementwiseOp::Exp { x }, ew::exp)
    }

    /// `ln x`. d/dx = 1/x.
    pub fn log(&mut self, x: Var) -> Var {
        self.unary(x, ElementwiseOp::Log { x }, ew::log)
    }

    /// `ln(1 + e^x)`, computed stably as `max(x,0) + ln1p(e^−|x|)`. d/dx = σ(x).
    pub fn softplus(&mut self, x: Var) -> Var {
        self.unary(x, ElementwiseOp::Softplus { x }, ew::softplus)
    }

    /// `x²`. d/dx = 2x.
    pub fn square(&mut self, x: Var) -> Var {
        self.unary(x, ElementwiseOp::Square { x }, ew::square)
    }

    /// `√x`. d/dx = 1/(2√x).
    pub fn sqrt(&mut self, x: Var) -> Var {
        self.unary(x, ElementwiseOp::Sqrt { x }, ew::sqrt)
    }
}

pub(crate) fn backward(ctx: &mut BackwardCtx, out: Var, op: &ElementwiseOp, g: &Tensor) {
    let gd = g.data();
    use ElementwiseOp as E;
    match *op {
        E::Add { a, b } => {
            for p in [a, b] {
                if let Some(d) = ctx.grad_mut(p) {
                    ew::add_assign(d, gd);
                }
            }
        }
        E::Sub { a, b } => {
            if let Some(d) = ctx.grad_mut(a) {
                ew::add_assign(d, gd);
            }
            if let Some(d) = ctx.grad_mut(b) {
                ew::sub_assign(d, gd);
            }
        }
        E::Mul { a, b } => {
            let (av, bv) = (ctx.value(a).data(), ctx.value(b).data());
            if let Some(d) = ctx.grad_mut(a) {
                ew::mul_acc(d, gd, bv);
            }
            if let Some(d) = ctx.grad_mut(b) {
                ew::mul_acc(d, gd, av);
            }
        }
        E::Div { a, b } => {
            let (av, bv) = (ctx.value(a).data(), ctx.value(b).data());
            if let Some(d) = ctx.grad_mut(a) {
                ew::div_acc(d, gd, bv);
            }
            if let Some(d) = ctx.grad_mut(b) {
                ew::div_rhs_acc(d, gd, av, bv);
            }
        }
        E::Broadcast { op, a, b } => backward_broadcast(ctx, g, op, a, b),
        E::Neg { x } => {
            if let Some(d) = ctx.grad_mut(x) {
                ew::sub_assign(d, gd);
            }
        }
        E::Scale { x, c } => {
            if let Some(d) = ctx.grad_mut(x) {
                ew::scaled_add_assign(d, gd, c);
            }
        }
        E::AddScalar { x } => {
            if let Some(d) = ctx.grad_mut(x) {
                ew::add_assign(d, gd);
            }
        }
        E::Relu { x } => with_saved(ctx, x, x, gd, ew::relu_backward_acc),
        E::Sigmoid { x } => with_saved(ctx, x, out, gd, ew::sigmoid_backward_acc),
        E::Tanh { x } => with_saved(ctx, x, out, gd, ew::tanh_backward_acc),
        E::Exp { x } => with_saved(ctx, x, out, gd, ew::mul_acc),
        E::Log { x } => with_saved(ctx, x, x, gd, ew::div_acc),
        E::Softplus { x } => with_saved(ctx, x, x, gd, ew::softplus_backward_acc),
        E::Square { x } => with_saved(ctx, x, x, gd, ew::square_backward_acc),
        E::Sqrt { x } => with_saved(ctx, x, out, gd, ew::sqrt_backward_acc),
    }
}

/// `dx += k(g, value of `saved`)` where `saved` is the input or the output.
fn with_saved(
    ctx: &mut BackwardCtx,
    x: Var,
    saved: Var,
    g: &[f32],
    k: fn(&mut [f32], &[f32], &[f32]),
) {
    let s = ctx.value(saved).data();
    if let Some(d) = ctx.grad_mut(x) {
        k(d, g, s);
    }
}

fn backward_broadcast(ctx: &mut BackwardCtx, g: &Tensor, op: BinOp, a: Var, b: Var) {
    let (av, bv) = (ctx.value(a), ctx.value(b));
    let bc = Broadcast::new("broadcast backward", av.shape(), bv.shape());
    let gd = g.data();
    if let Some(d) = ctx.grad_mut(a) {
        match op {
            BinOp::Add | BinOp::Sub => ew::add_assign(d, gd),
            BinOp::Mul => ew::broadcast_binary_acc(d, gd, bv.data(), &bc, BinOp::Mul),
            BinOp::Div => ew::broadcast_binary_acc(d, gd, bv.data(), &bc, BinOp::Div),
        }
    }
    if !ctx.needs(b) {
        return;
    }
    match op {
        BinOp::Add => {
            let d = ctx.grad_mut(b).expect("needs(b)");
            ew::broadcast_reduce_acc(d, gd, None, &bc);
        }
        BinOp::Mul => {
            let d = ctx.grad_mut(b).expect("needs(b)");
            ew::broadcast_reduce_acc(d, gd, Some(av.data()), &bc);
        }
        BinOp::Sub | BinOp::Div => {
            // Reduce into scratch first: sub needs the sum negated; div
            // needs −Σ g·a divided by b² per element of b.
            let mut s = ctx.alloc_zeroed(bv.shape());
            let with_a = (op == BinOp::Div).then(|| av.data());
            ew::broadcast_reduce_acc(s.data_mut(), gd, with_a, &bc);
            let d = ctx.grad_mut(b).expect("needs(b)");
            if op == BinOp::Sub {
                ew::sub_assign(d, s.data());
            } else {
                ew::zip::<true, _>("broadcast_div", d, s.data(), bv.data(), |s, b| -s / (b * b));
            }
            ctx.recycle(s);
        }
    }
}

#[cfg(test)]
mod tests {
    use crate::Tape;
    use tensor::Tensor;

    #[test]
    fn a_cleared_tape_reuses_its_buffers() {
        let mut tape = Tape::new();
        let x = tape.input_with_grad(Tensor::ones(&[64]));
        let y = tape.sigmoid(x);
        let z = tape.mul(y, x);
        let ptrs = [tape.value(y).data().as_ptr(), tape.value(z).data().as_ptr()];
        tape.clear();
        // Both op outputs are back in the pool. The input's buffer did not
        // come from it and is freed: kept, one would pile up every cycle.
        assert_eq!(tape.pool.held_elements(), 2 * 64);
        let x = tape.input(Tensor::ones(&[64]));
        let y = tape.sigmoid(x);
        let z = tape.mul(y, x);
        assert_eq!(tape.pool.held_elements(), 0);
        // Cycle after cycle, the pool holds the same two buffers.
        for _ in 0..3 {
            tape.clear();
            assert_eq!(tape.pool.held_elements(), 2 * 64);
            let x = tape.input(Tensor::ones(&[64]));
            let y = tape.sigmoid(x);
            tape.mul(y, x);
        }
        for v in [y, z] {
            assert!(
                ptrs.contains(&tape.value(v).data().as_ptr()),
                "fresh allocation"
            );
        }
    }
}
