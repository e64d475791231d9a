//! conv2d: any kernel size, stride and zero padding, optional bias (NCHW,
//! weight `[out, in, kh, kw]`, cross-correlation as in PyTorch).
//!
//! Derivatives (per image, with `col` the im2col matrix of the input):
//! `dW = Σ_n dY[n] · col(X[n])ᵀ`, `dX[n] = col2im(Wᵀ · dY[n])`,
//! `db = Σ_{n,y,x} dY`. The kernels live in `tensor::conv`; scratch comes from
//! the tape's pool. The input gradient is skipped when the input needs none
//! (e.g. the encoder's first convolution on images).
//!
//! To add an op (e.g. a fused conv + BN): a variant in [`ConvOp`], a `Tape`
//! method below, a `backward_<op>` and a check in `tests/suite/gradcheck_conv.rs`.

use crate::backward::BackwardCtx;
use crate::ops::norm::{backward_batch_norm, bn_stat_parents, saved_affine, BnArgs, BnSaved};
use crate::tape::{Op, Tape, Var};
use tensor::conv::{
    conv2d_backward_pre, conv2d_bias_grad, conv2d_forward, conv2d_forward_pre, Conv2dGeom,
    InputAffine,
};
use tensor::matmul::Acc;
use tensor::Tensor;

/// Recorded ops of this family.
#[derive(Debug, Clone)]
pub enum ConvOp {
    /// out = conv2d(x, w) (+ bias); the geometry is recomputed from the shapes.
    Conv2d {
        x: Var,
        w: Var,
        bias: Option<Var>,
        stride: usize,
        padding: usize,
    },
    /// out = conv2d(ReLU(BN(x)), w), no bias: the batch norm's statistics
    /// and backward are those of `NormOp::BatchNorm` with ReLU.
    BnReluConv2d {
        x: Var,
        gamma: Var,
        beta: Var,
        saved: BnSaved,
        w: Var,
        stride: usize,
        padding: usize,
    },
}

impl Tape {
    /// 2-d convolution: x `[N, C, H, W]`, w `[O, C, kh, kw]`, bias `[O]` →
    /// `[N, O, Ho, Wo]` with `Ho = (H + 2·padding − kh) / stride + 1`.
    ///
    /// Derivative: `dx = col2im(Wᵀ·dy)`, `dw = Σ dy·col(x)ᵀ`, `db = Σ dy`.
    ///
    /// # Panics
    /// On rank or channel mismatch, a zero stride, a kernel larger than the
    /// padded input, or a bias that is not `[O]`.
    #[track_caller]
    pub fn conv2d(
        &mut self,
        x: Var,
        w: Var,
        bias: Option<Var>,
        stride: usize,
        padding: usize,
    ) -> Var {
        let g = Conv2dGeom::new(self.shape(x), self.shape(w), stride, padding);
        if let Some(b) = bias {
            assert_eq!(
                self.shape(b),
                &[g.o],
                "conv2d: bias {:?} for weight {:?}",
                self.shape(b),
                self.shape(w)
            );
        }
        let mut out = self.alloc(&g.out_shape());
        let mut scratch = self.pool.take_uninit(g.scratch_len());
        conv2d_forward(
            out.data_mut(),
            self.value(x).data(),
            self.value(w).data(),
            bias.map(|b| self.value(b).data()),
            &g,
            &mut scratch,
        );
        self.pool.put(scratch);
        let op = ConvOp::Conv2d {
            x,
            w,
            bias,
            stride,
            padding,
        };
        let mut parents = vec![x, w];
        parents.extend(bias);
        self.push(out, Op::Conv(op), &parents)
    }
}

impl Tape {
    /// `conv2d(relu(batch_norm(x, γ, β)), w)` without a bias: a batch norm +
    /// ReLU folded into the convolution that reads it. The activation is
    /// applied image by image as the convolution reads x (and again in the
    /// backward's weight gradient), so it is never stored: one pass over a
    /// tensor of x's size is written and read fewer, and the tape holds one
    /// tensor fewer. Same values, bit for bit, as `batch_norm_relu` then
    /// `conv2d`; in train mode the batch statistics are recorded the same way.
    ///
    /// Derivative: that of the composition (the convolution's input gradient
    /// goes through `batch_norm_relu`'s backward).
    ///
    /// # Panics
    /// As [`Tape::batch_norm`] and [`Tape::conv2d`].
    #[track_caller]
    pub fn bn_relu_conv2d(
        &mut self,
        x: Var,
        bn: BnArgs,
        w: Var,
        stride: usize,
        padding: usize,
    ) -> Var {
        let g = Conv2dGeom::new(self.shape(x), self.shape(w), stride, padding);
        let (scale, shift, saved) = self.bn_prepare("bn_relu_conv2d", x, bn);
        let BnArgs {
            gamma, beta, mode, ..
        } = bn;
        let mut out = self.alloc(&g.out_shape());
        let mut scratch = self.pool.take_uninit(g.scratch_len_pre());
        conv2d_forward_pre(
            out.data_mut(),
            self.value(x).data(),
            Some(InputAffine {
                scale: &scale,
                shift: &shift,
            }),
            self.value(w).data(),
            None,
            &g,
            &mut scratch,
        );
        self.pool.put(scratch);
        let mut parents = vec![x, gamma, beta, w];
        parents.extend(bn_stat_parents(mode));
        let op = ConvOp::BnReluConv2d {
            x,
            gamma,
            beta,
            saved,
            w,
            stride,
            padding,
        };
        self.push(out, Op::Conv(op), &parents)
    }
}

pub(crate) fn backward(ctx: &mut BackwardCtx, _out: Var, op: &ConvOp, g: &Tensor) {
    match op {
        ConvOp::Conv2d {
            x,
            w,
            bias,
            stride,
            padding,
        } => backward_conv2d(ctx, g, *x, *w, *bias, *stride, *padding),
        ConvOp::BnReluConv2d {
            x,
            gamma,
            beta,
            saved,
            w,
            stride,
            padding,
        } => backward_bn_relu_conv2d(ctx, g, [*x, *gamma, *beta, *w], saved, *stride, *padding),
    }
}

/// Where a convolution's backward puts its input gradient.
enum DxTo<'t> {
    /// Nowhere (the input needs none).
    Skip,
    /// The input's own gradient slot.
    Slot(Var),
    /// A buffer of the input's shape, overwritten.
    Buffer(&'t mut Tensor),
}

/// A convolution's backward with scratch from the pool: dW accumulated into
/// w's gradient (when it needs one) and the input gradient into `dx`.
fn conv_grads(
    ctx: &mut BackwardCtx,
    dy: &Tensor,
    xv: &Tensor,
    w: Var,
    g: &Conv2dGeom,
    pre: Option<InputAffine<'_>>,
    dx: DxTo<'_>,
) {
    let wv = ctx.value(w);
    let need_w = ctx.needs(w);
    // dw is computed into its own pooled tensor (tiny) so that dx can borrow
    // its gradient slot at the same time; it is then moved or added in.
    let mut dw = need_w.then(|| ctx.alloc_zeroed(wv.shape()));
    let len = if pre.is_some() {
        g.scratch_len_pre()
    } else {
        g.scratch_len()
    };
    let mut scratch = ctx.alloc(&[len]);
    let mut partials = ctx.alloc(&[if need_w { g.partials_len() } else { 0 }]);
    let dx = match dx {
        DxTo::Skip => None,
        DxTo::Slot(x) => ctx.grad_slot(x),
        DxTo::Buffer(t) => Some((t.data_mut(), Acc::Replace)),
    };
    conv2d_backward_pre(
        dx,
        dw.as_mut().map(|t| t.data_mut()),
        dy.data(),
        xv.data(),
        pre,
        wv.data(),
        g,
        scratch.data_mut(),
        partials.data_mut(),
    );
    ctx.recycle(scratch);
    ctx.recycle(partials);
    if let Some(dw) = dw {
        ctx.accumulate(w, dw);
    }
}

/// The convolution's backward on the activation recomputed from x (weight
/// gradient, and the activation's gradient into a pooled buffer), then the
/// batch norm + ReLU backward with that gradient.
fn backward_bn_relu_conv2d(
    ctx: &mut BackwardCtx,
    dy: &Tensor,
    [x, gamma, beta, w]: [Var; 4],
    saved: &BnSaved,
    stride: usize,
    padding: usize,
) {
    let (xv, wv) = (ctx.value(x), ctx.value(w));
    let g = Conv2dGeom::new(xv.shape(), wv.shape(), stride, padding);
    let stats = match *saved {
        BnSaved::Eval { mean, var, .. } => ctx.needs(mean) || ctx.needs(var),
        BnSaved::Train { .. } => false,
    };
    let need_bn = stats || ctx.needs(x) || ctx.needs(gamma) || ctx.needs(beta);
    if !need_bn && !ctx.needs(w) {
        return;
    }
    let (_, _, scale, shift) = saved_affine(ctx, gamma, beta, saved);
    let pre = Some(InputAffine {
        scale: &scale,
        shift: &shift,
    });
    let mut dact = need_bn.then(|| ctx.alloc(xv.shape()));
    let to = dact.as_mut().map_or(DxTo::Skip, DxTo::Buffer);
    conv_grads(ctx, dy, xv, w, &g, pre, to);
    if let Some(dact) = dact {
        backward_batch_norm(ctx, &dact, [x, gamma, beta], saved, true);
        ctx.recycle(dact);
    }
}

fn backward_conv2d(
    ctx: &mut BackwardCtx,
    dy: &Tensor,
    x: Var,
    w: Var,
    bias: Option<Var>,
    stride: usize,
    padding: usize,
) {
    let (xv, wv) = (ctx.value(x), ctx.value(w));
    let g = Conv2dGeom::new(xv.shape(), wv.shape(), stride, padding);
    if let Some(b) = bias {
        if let Some(db) = ctx.grad_mut(b) {
            conv2d_bias_grad(db, dy.data(), &g);
        }
    }
    let need_x = ctx.needs(x);
    if !need_x && !ctx.needs(w) {
        return;
    }
    let to = if need_x { DxTo::Slot(x) } else { DxTo::Skip };
    conv_grads(ctx, dy, xv, w, &g, None, to);
}

#[cfg(test)]
mod tests {
    use crate::{BnMode, Params, Tape, Tensor};

    /// After one step a reused tape serves conv/BN outputs, scratch and
    /// gradient slots from its pool: the pool stops growing.
    #[test]
    fn reused_tape_stops_allocating() {
        let mut p = Params::new();
        let w = p.add("w", Tensor::full(&[4, 3, 3, 3], 0.1));
        let g = p.add("g", Tensor::ones(&[4]));
        let b = p.add("b", Tensor::zeros(&[4]));
        let rm = p.add_buffer("rm", Tensor::zeros(&[4]));
        let rv = p.add_buffer("rv", Tensor::ones(&[4]));
        let x = Tensor::from_vec(&[3, 3, 8, 8], (0..576).map(|i| (i % 7) as f32).collect());
        let mut t = Tape::new();
        let mut held = Vec::new();
        for _ in 0..3 {
            let xv = t.input_with_grad(x.clone());
            let (wv, gv, bv) = (t.param(&p, w), t.param(&p, g), t.param(&p, b));
            let h = t.conv2d(xv, wv, None, 2, 1);
            let mode = BnMode::Train {
                running_mean: rm,
                running_var: rv,
            };
            let y = t.batch_norm_relu(h, gv, bv, mode, 1e-5);
            // The seed comes from the pool too (it returns there after use).
            let mut seed = t.alloc(&[3, 4, 4, 4]);
            seed.data_mut().fill(1.0);
            drop(t.backward_with(y, seed));
            t.clear();
            held.push(t.pool.held_elements());
        }
        assert_eq!(held[1], held[2], "pool grew on the third step: {held:?}");
    }
}
