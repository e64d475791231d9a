//! Matrix products: `matmul` (2-d with any transposes, and batched 3-d) and
//! `linear` (y = x Wᵀ + b, PyTorch's convention, W [out, in]).
//!
//! Derivatives: for C = A·B, dA = dC·Bᵀ and dB = Aᵀ·dC; transposed operands
//! swap these through the transpose flags of the GEMM, never by copying.

use crate::backward::BackwardCtx;
use crate::tape::{Op, Tape, Var};
use tensor::matmul::{gemm, Acc};
use tensor::par::faer_par;
use tensor::Tensor;

/// Recorded ops of this family.
#[derive(Debug, Clone)]
pub enum MatmulOp {
    /// out[b] = op(a[b]) · op(b[b]); `batch` = 1 for 2-d operands.
    Matmul {
        a: Var,
        b: Var,
        ta: bool,
        tb: bool,
        batch: usize,
        m: usize,
        k: usize,
        n: usize,
    },
    /// out = x Wᵀ (+ bias), x [N, in], W [out, in].
    Linear { x: Var, w: Var, bias: Option<Var> },
}

/// Dimensions of `op(A)` for a stored `[r, c]`.
fn logical(shape: &[usize], t: bool) -> (usize, usize) {
    let (r, c) = (shape[shape.len() - 2], shape[shape.len() - 1]);
    if t {
        (c, r)
    } else {
        (r, c)
    }
}

impl Tape {
    /// `op(a) · op(b)` for 2-d `[m,k]·[k,n]` or batched 3-d `[B,m,k]·[B,k,n]`;
    /// `ta`/`tb` use the transpose of the stored matrix.
    ///
    /// # Panics
    /// If ranks differ, are not 2 or 3, batches differ or inner sizes differ.
    #[track_caller]
    pub fn matmul_t(&mut self, a: Var, ta: bool, b: Var, tb: bool) -> Var {
        let (sa, sb) = (self.shape(a).to_vec(), self.shape(b).to_vec());
        assert!(
            sa.len() == sb.len() && (sa.len() == 2 || sa.len() == 3),
            "matmul: operands {sa:?} and {sb:?} must both be 2-d or both 3-d"
        );
        let batch = if sa.len() == 3 { sa[0] } else { 1 };
        assert!(
            sa.len() == 2 || sa[0] == sb[0],
            "matmul: batch sizes of {sa:?} and {sb:?} differ"
        );
        let (m, k) = logical(&sa, ta);
        let (k2, n) = logical(&sb, tb);
        assert_eq!(
            k, k2,
            "matmul: inner sizes differ, {sa:?} (t={ta}) · {sb:?} (t={tb})"
        );
        let mut shape = if sa.len() == 3 { vec![batch] } else { vec![] };
        shape.extend([m, n]);
        let mut out = self.alloc(&shape);
        {
            let (av, bv) = (self.value(a).data(), self.value(b).data());
            let par = faer_par(batch * m * k * n / batch.max(1));
            for i in 0..batch {
                gemm(
                    &mut out.data_mut()[i * m * n..(i + 1) * m * n],
                    Acc::Replace,
                    &av[i * m * k..(i + 1) * m * k],
                    ta,
                    &bv[i * k * n..(i + 1) * k * n],
                    tb,
                    m,
                    k,
                    n,
                    1.0,
                    par,
                );
            }
        }
        let op = MatmulOp::Matmul {
            a,
            b,
            ta,
            tb,
            batch,
            m,
            k,
            n,
        };
        self.push(out, Op::Matmul(op), &[a, b])
    }

    /// `a · b` (no transposes).
    #[track_caller]
    pub fn matmul(&mut self, a: Var, b: Var) -> Var {
        self.matmul_t(a, false, b, false)
    }

    /// `x Wᵀ + bias`: x [N, in], w [out, in], bias [out] → [N, out].
    ///
    /// # Panics
    /// On rank or size mismatch.
    #[track_caller]
    pub fn linear(&mut self, x: Var, w: Var, bias: Option<Var>) -> Var {
        let (sx, sw) = (self.shape(x).to_vec(), self.shape(w).to_vec());
        assert!(
            sx.len() == 2 && sw.len() == 2 && sx[1] == sw[1],
            "linear: input {sx:?} does not fit weight {sw:?} (need [N, in] and [out, in])"
        );
        let (nrow, fin, fout) = (sx[0], sx[1], sw[0]);
        if let Some(b) = bias {
            assert_eq!(
                self.shape(b),
                &[fout],
                "linear: bias {:?} for weight {sw:?}",
                self.shape(b)
            );
        }
        let mut out = self.alloc(&[nrow, fout]);
        if let Some(b) = bias {
            tensor::par::fill_rows(out.data_mut(), self.value(b).data());
        }
        let acc = if bias.is_some() {
            Acc::Add
        } else {
            Acc::Replace
        };
        gemm(
            out.data_mut(),
            acc,
            self.value(x).data(),
            false,
            self.value(w).data(),
            true,
            nrow,
            fin,
            fout,
            1.0,
            faer_par(nrow * fin * fout),
        );
        let mut parents = vec![x, w];
        parents.extend(bias);
        self.push(out, Op::Matmul(MatmulOp::Linear { x, w, bias }), &parents)
    }
}

pub(crate) fn backward(ctx: &mut BackwardCtx, _out: Var, op: &MatmulOp, g: &Tensor) {
    match *op {
        MatmulOp::Matmul {
            a,
            b,
            ta,
            tb,
            batch,
            m,
            k,
            n,
        } => backward_matmul(ctx, g, (a, ta), (b, tb), batch, (m, k, n)),
        MatmulOp::Linear { x, w, bias } => backward_linear(ctx, g, x, w, bias),
    }
}

/// Backward of `op(A) · op(B)` over `batch` products `[m, k] · [k, n]`,
/// each operand with whether it is stored transposed.
fn backward_matmul(
    ctx: &mut BackwardCtx,
    g: &Tensor,
    (a, ta): (Var, bool),
    (b, tb): (Var, bool),
    batch: usize,
    (m, k, n): (usize, usize, usize),
) {
    let par = faer_par(m * k * n);
    let gd = g.data();
    if ctx.needs(a) {
        // d op(A) = G · op(B)ᵀ  [m,k]; when A is stored transposed, dA = op(B) · Gᵀ [k,m].
        let bv = ctx.value(b).data();
        let da = ctx.grad_mut(a).expect("needs(a)");
        for i in 0..batch {
            let gi = &gd[i * m * n..(i + 1) * m * n];
            let bi = &bv[i * k * n..(i + 1) * k * n];
            let dai = &mut da[i * m * k..(i + 1) * m * k];
            if !ta {
                gemm(dai, Acc::Add, gi, false, bi, !tb, m, n, k, 1.0, par);
            } else {
                gemm(dai, Acc::Add, bi, tb, gi, true, k, n, m, 1.0, par);
            }
        }
    }
    if ctx.needs(b) {
        // d op(B) = op(A)ᵀ · G [k,n]; when B is stored transposed, dB = Gᵀ · op(A) [n,k].
        let av = ctx.value(a).data();
        let db = ctx.grad_mut(b).expect("needs(b)");
        for i in 0..batch {
            let gi = &gd[i * m * n..(i + 1) * m * n];
            let ai = &av[i * m * k..(i + 1) * m * k];
            let dbi = &mut db[i * k * n..(i + 1) * k * n];
            if !tb {
                gemm(dbi, Acc::Add, ai, !ta, gi, false, k, m, n, 1.0, par);
            } else {
                gemm(dbi, Acc::Add, gi, true, ai, ta, n, m, k, 1.0, par);
            }
        }
    }
}

/// Multiply-adds above which `backward_linear` transposes G before the
/// weight-gradient GEMM (measured win at 1280×4096×321 and up; below, the
/// copy is not worth a pass).
const TRANSPOSE_FIRST_MIN: usize = 1 << 24;

fn backward_linear(ctx: &mut BackwardCtx, g: &Tensor, x: Var, w: Var, bias: Option<Var>) {
    let (nrow, fout) = (g.shape()[0], g.shape()[1]);
    let fin = ctx.value(x).shape()[1];
    let par = faer_par(nrow * fin * fout);
    if let Some(b) = bias {
        if let Some(db) = ctx.grad_mut(b) {
            for row in g.data().chunks_exact(fout) {
                for (d, v) in db.iter_mut().zip(row) {
                    *d += v;
                }
            }
        }
    }
    if ctx.needs(x) {
        // dx = G · W   [N, in]
        let wv = ctx.value(w).data();
        let dx = ctx.grad_mut(x).expect("needs(x)");
        gemm(
            dx,
            Acc::Add,
            g.data(),
            false,
            wv,
            false,
            nrow,
            fout,
            fin,
            1.0,
            par,
        );
    }
    if ctx.needs(w) {
        // dW = Gᵀ · x  [out, in].
        let xv = ctx.value(x).data();
        add_weight_grad(ctx, w, g.data(), xv, (nrow, fout, fin), TRANSPOSE_FIRST_MIN);
    }
}

/// `∂w += Gᵀ · X` for a weight `w` `[out, inp]` from `g` `[rows, out]` and
/// `x` `[rows, inp]`. Our kernel reads G transposed in place (it packs A
/// anyway); for faer, products of at least `materialise_min` multiply-adds
/// transpose G first, since faer runs a transposed long-k left operand at
/// about half speed (see `tensor::matmul::transpose`).
pub(crate) fn add_weight_grad(
    ctx: &mut BackwardCtx,
    w: Var,
    g: &[f32],
    x: &[f32],
    (rows, out, inp): (usize, usize, usize),
    materialise_min: usize,
) {
    let par = faer_par(rows * out * inp);
    if rows * out * inp >= materialise_min && !tensor::matmul::uses_sgemm(out, rows, inp, true) {
        let mut gt = ctx.alloc(&[out, rows]);
        tensor::matmul::transpose(gt.data_mut(), g, rows, out);
        let dw = ctx
            .grad_mut(w)
            .expect("add_weight_grad: w needs a gradient");
        gemm(
            dw,
            Acc::Add,
            gt.data(),
            false,
            x,
            false,
            out,
            rows,
            inp,
            1.0,
            par,
        );
        ctx.recycle(gt);
    } else {
        let dw = ctx
            .grad_mut(w)
            .expect("add_weight_grad: w needs a gradient");
        gemm(dw, Acc::Add, g, true, x, false, out, rows, inp, 1.0, par);
    }
}
