//! Fused recurrent cells: LSTM and GRU gates (PyTorch conventions, spec §4.5).
//!
//! A cell is its projections (`linear` from the matmul family: `gi = x W_ihᵀ + b_ih`,
//! `gh = h W_hhᵀ + b_hh`) followed by one fused gate op that applies every
//! nonlinearity and the state update in a single pass (`tensor::rnn`). The
//! gate op takes `gi` and `gh` separately and sums them on the fly, so the
//! cell never materialises `gi + gh`; a sequence unroll can compute `gi` for
//! all time steps as one GEMM and call the gate op per step.
//!
//! Two outputs (LSTM): the forward kernel writes `c'` and `h'` together; the
//! tape records them as two nodes, `c' = LstmC(pre, c)` then
//! `h' = LstmH(pre, c')`, each with its own local derivative. Backward runs
//! `h'` first (it is later on the tape), which adds into `∂L/∂c'` before the
//! `c'` node is reached. No gate activations are saved: backward recomputes
//! them from the pre-activations, which the tape holds anyway.
//!
//! Whole sequences: [`Tape::lstm_seq`] and [`Tape::gru_seq`] run all T steps
//! in one node (time-major rows t·B + b) on the input projection computed
//! beforehand as one `linear` over T·B rows. Their context (gate activations,
//! cell states, the previous hidden states) is kept as constant leaves on the
//! tape, so its buffers return to the tape's pool on `clear()`. Backward runs
//! BPTT in one call and gets ∂W_hh as one GEMM over all steps. The LSTM's
//! final cell state is a second node (`LstmSeqC`) whose backward runs the
//! BPTT seeded by ∂L/∂c_T alone (BPTT is linear in its seeds, so the two
//! nodes' contributions simply add); the final hidden state is a `narrow`.
//!
//! To add a cell variant: kernels in `tensor/src/rnn.rs`, a variant here, a
//! `Tape` method, an arm in [`backward`], a 3-step unroll gradcheck in
//! `tests/suite/gradcheck_rnn.rs` and a composed reference in `tests/suite/fused_vs_composed.rs`.

use crate::backward::BackwardCtx;
use crate::tape::{Op, Tape, Var};
use tensor::rnn as k;
use tensor::rnn::SeqDims;
use tensor::Tensor;

/// Recorded ops of this family.
#[derive(Debug, Clone)]
pub enum RnnOp {
    /// `c' = σ(f) ⊙ c + σ(i) ⊙ tanh(g)` with `pre = gi (+ gh)` `[B, 4H]`.
    LstmC { gi: Var, gh: Option<Var>, c: Var },
    /// `h' = σ(o) ⊙ tanh(c')`, the companion node of an `LstmC`.
    LstmH {
        gi: Var,
        gh: Option<Var>,
        c_new: Var,
    },
    /// `h' = (1 − z) ⊙ n + z ⊙ h`, `n = tanh(gi_n + r ⊙ gh_n)` (`[B, 3H]` pre-activations).
    Gru { gi: Var, gh: Var, h: Var },
    /// All hidden states `[T·B, H]` of an LSTM over T steps ([`Tape::lstm_seq`]).
    LstmSeq(Box<LstmSeqCtx>),
    /// The final cell state `[B, H]` of the `LstmSeq` node `seq`.
    LstmSeqC { seq: Var },
    /// All hidden states `[T·B, H]` of a GRU over T steps ([`Tape::gru_seq`]).
    GruSeq(Box<GruSeqCtx>),
}

/// Parents and saved context of an `LstmSeq` node.
#[derive(Debug, Clone)]
pub struct LstmSeqCtx {
    pub gi: Var,
    pub w_hh: Var,
    pub b_hh: Option<Var>,
    pub h0: Var,
    pub c0: Var,
    /// Constant leaves: reset mask `[T·B]`, cell states `[T·B, H]`, gate
    /// activations `[T·B, 4H]`, previous hidden states `[T·B, H]`.
    pub keep: Option<Var>,
    pub cs: Var,
    pub act: Var,
    pub hprev: Var,
    pub dims: SeqDims,
}

/// Parents and saved context of a `GruSeq` node.
#[derive(Debug, Clone)]
pub struct GruSeqCtx {
    pub gi: Var,
    pub w_hh: Var,
    pub b_hh: Option<Var>,
    pub h0: Var,
    /// Constant leaves: gate activations `[T·B, 3H]`, the n block of the
    /// recurrent projection `[T·B, H]`, previous hidden states `[T·B, H]`.
    pub act: Var,
    pub ghn: Var,
    pub hprev: Var,
    pub dims: SeqDims,
}

/// The four weights of a recurrent cell as PyTorch names them: w_ih
/// `[G·H, I]`, w_hh `[G·H, H]`, b_ih, b_hh `[G·H]` (G = 4 for the LSTM,
/// 3 for the GRU). From `[w_ih, w_hh, b_ih, b_hh]`.
#[derive(Clone, Copy, Debug)]
pub struct CellWeights {
    pub w_ih: Var,
    pub w_hh: Var,
    pub b_ih: Var,
    pub b_hh: Var,
}

impl From<[Var; 4]> for CellWeights {
    fn from([w_ih, w_hh, b_ih, b_hh]: [Var; 4]) -> Self {
        Self {
            w_ih,
            w_hh,
            b_ih,
            b_hh,
        }
    }
}

impl Tape {
    /// LSTM gates on precomputed pre-activations `pre = x W_ihᵀ + b_ih + h W_hhᵀ + b_hh`
    /// `[B, 4H]` (blocks i, f, g, o) and cell state `c` `[B, H]` → `(h', c')`.
    ///
    /// Derivative: `∂c'/∂c = σ(f)`; `∂h'/∂c' = σ(o)(1 − tanh²c')`; gate
    /// derivatives `σ' = σ(1−σ)`, `tanh' = 1 − tanh²`.
    ///
    /// # Panics
    /// If `pre` is not `[B, 4H]` for `c` `[B, H]`.
    #[track_caller]
    pub fn lstm_gates(&mut self, pre: Var, c: Var) -> (Var, Var) {
        self.lstm_impl("lstm_gates", pre, None, c)
    }

    /// [`Tape::lstm_gates`] with the pre-activation given as two terms
    /// `gi + gh` (each `[B, 4H]`), summed inside the fused pass.
    #[track_caller]
    pub fn lstm_gates_split(&mut self, gi: Var, gh: Var, c: Var) -> (Var, Var) {
        self.lstm_impl("lstm_gates_split", gi, Some(gh), c)
    }

    /// One LSTM step (PyTorch `LSTMCell`): x `[B, I]`, h, c `[B, H]`,
    /// weights w_ih `[4H, I]`, w_hh `[4H, H]`, b_ih, b_hh `[4H]` → `(h', c')`.
    ///
    /// # Panics
    /// On any shape mismatch (the message lists every shape).
    #[track_caller]
    pub fn lstm_cell(&mut self, x: Var, h: Var, c: Var, w: CellWeights) -> (Var, Var) {
        let (gi, gh) = self.cell_projections("lstm_cell", 4, x, h, Some(c), w);
        self.lstm_impl("lstm_cell", gi, Some(gh), c)
    }

    /// A cell step's two projections `x W_ihᵀ + b_ih` and `h W_hhᵀ + b_hh`,
    /// after checking every shape (`gates` blocks of H; `c` the LSTM's cell
    /// state).
    #[track_caller]
    fn cell_projections(
        &mut self,
        op: &str,
        gates: usize,
        x: Var,
        h: Var,
        c: Option<Var>,
        w: CellWeights,
    ) -> (Var, Var) {
        let CellWeights {
            w_ih,
            w_hh,
            b_ih,
            b_hh,
        } = w;
        self.check_cell(op, gates, [x, h, w_ih, w_hh, b_ih, b_hh], c);
        let gi = self.linear(x, w_ih, Some(b_ih));
        let gh = self.linear(h, w_hh, Some(b_hh));
        (gi, gh)
    }

    /// GRU gates on precomputed `gi = x W_ihᵀ + b_ih`, `gh = h W_hhᵀ + b_hh`
    /// (`[B, 3H]`, blocks r, z, n) and state `h` `[B, H]` → `h'` `[B, H]`.
    /// The reset gate multiplies `gh_n` after its matmul and bias (spec §4.5).
    ///
    /// Derivative: `∂h'/∂h = z` (direct term); `∂h'/∂z = h − n`,
    /// `∂h'/∂n = 1 − z`, `∂n_pre/∂r = gh_n`, `∂n_pre/∂gh_n = r`.
    ///
    /// # Panics
    /// If `gi`, `gh` are not `[B, 3H]` for `h` `[B, H]`.
    #[track_caller]
    pub fn gru_gates(&mut self, gi: Var, gh: Var, h: Var) -> Var {
        let (b, hs) = state_dims("gru_gates", self.shape(h));
        for (name, v) in [("gi", gi), ("gh", gh)] {
            assert_eq!(
                self.shape(v),
                &[b, 3 * hs],
                "gru_gates: {name} {:?} does not fit h {:?} (need [B, 3H])",
                self.shape(v),
                self.shape(h)
            );
        }
        let mut out = self.alloc(&[b, hs]);
        let (giv, ghv, hv) = (self.value(gi), self.value(gh), self.value(h));
        k::gru_fwd(out.data_mut(), giv.data(), ghv.data(), hv.data(), b, hs);
        self.push(out, Op::Rnn(RnnOp::Gru { gi, gh, h }), &[gi, gh, h])
    }

    /// One GRU step (PyTorch `GRUCell`): x `[B, I]`, h `[B, H]`, weights
    /// w_ih `[3H, I]`, w_hh `[3H, H]`, b_ih, b_hh `[3H]` → `h'`.
    ///
    /// # Panics
    /// On any shape mismatch (the message lists every shape).
    #[track_caller]
    pub fn gru_cell(&mut self, x: Var, h: Var, w: CellWeights) -> Var {
        let (gi, gh) = self.cell_projections("gru_cell", 3, x, h, None, w);
        self.gru_gates(gi, gh, h)
    }

    /// An LSTM over T steps in one node: `gi` `[T·B, 4H]` (the input
    /// projection `x W_ihᵀ + b_ih` of all steps, time-major rows t·B + b),
    /// `w_hh` `[4H, H]`, optional `b_hh` `[4H]`, `h0`, `c0` `[B, H]` →
    /// `(hs [T·B, H], h_T [B, H], c_T [B, H])`. With `keep` `[T·B]` (0 or 1),
    /// row b's state is multiplied by `keep[t·B + b]` before step t (0 = the
    /// state is reset to zero there).
    ///
    /// Derivative: per step as [`Tape::lstm_gates_split`], with `gh = keep ⊙
    /// h_{t−1} W_hhᵀ + b_hh`; BPTT inside the node.
    ///
    /// # Panics
    /// If the shapes do not fit (the message lists them).
    #[track_caller]
    pub fn lstm_seq(
        &mut self,
        gi: Var,
        w_hh: Var,
        b_hh: Option<Var>,
        h0: Var,
        c0: Var,
        keep: Option<&[f32]>,
    ) -> (Var, Var, Var) {
        let d = self.check_seq(gi, w_hh, b_hh, h0, Some(c0));
        if let Some(k) = keep {
            assert_eq!(
                k.len(),
                d.steps * d.batch,
                "lstm_seq: keep has {} entries for T {} · B {} rows",
                k.len(),
                d.steps,
                d.batch
            );
        }
        let (rows, h) = (d.steps * d.batch, d.hidden);
        let mut hs = self.alloc(&[rows, h]);
        let mut cs = self.alloc(&[rows, h]);
        let mut act = self.alloc(&[rows, 4 * h]);
        let mut hprev = self.alloc(&[rows, h]);
        let mut scratch = self.alloc(&[d.batch, 4 * h]);
        k::lstm_seq_fwd(
            k::LstmSeqOut {
                hs: hs.data_mut(),
                cs: cs.data_mut(),
                act: act.data_mut(),
                hprev: hprev.data_mut(),
                scratch: scratch.data_mut(),
            },
            k::LstmSeqIn {
                gi: self.value(gi).data(),
                w_hh: self.value(w_hh).data(),
                b_hh: b_hh.map(|b| self.value(b).data()),
                h0: self.value(h0).data(),
                c0: self.value(c0).data(),
                keep,
            },
            d,
        );
        self.pool.put(scratch.into_vec());
        let mut c_last = self.alloc(&[d.batch, h]);
        c_last
            .data_mut()
            .copy_from_slice(&cs.data()[(rows - d.batch) * h..]);
        let keep = keep.map(|k| {
            let mut t = self.alloc(&[rows]);
            t.data_mut().copy_from_slice(k);
            self.input(t)
        });
        let (cs, act, hprev) = (self.input(cs), self.input(act), self.input(hprev));
        let mut parents = vec![gi, w_hh, h0, c0];
        parents.extend(b_hh);
        let ctx = LstmSeqCtx {
            gi,
            w_hh,
            b_hh,
            h0,
            c0,
            keep,
            cs,
            act,
            hprev,
            dims: d,
        };
        let hs = self.push(hs, Op::Rnn(RnnOp::LstmSeq(Box::new(ctx))), &parents);
        let c_t = self.push(c_last, Op::Rnn(RnnOp::LstmSeqC { seq: hs }), &[hs]);
        let h_t = self.narrow(hs, 0, rows - d.batch, d.batch);
        (hs, h_t, c_t)
    }

    /// A GRU over T steps in one node: `gi` `[T·B, 3H]` (`x W_ihᵀ + b_ih`
    /// of all steps, time-major), `w_hh` `[3H, H]`, optional `b_hh` `[3H]`,
    /// `h0` `[B, H]` → `(hs [T·B, H], h_T [B, H])`.
    ///
    /// Derivative: per step as [`Tape::gru_gates`]; BPTT inside the node.
    ///
    /// # Panics
    /// If the shapes do not fit (the message lists them).
    #[track_caller]
    pub fn gru_seq(&mut self, gi: Var, w_hh: Var, b_hh: Option<Var>, h0: Var) -> (Var, Var) {
        let d = self.check_seq(gi, w_hh, b_hh, h0, None);
        let (rows, h) = (d.steps * d.batch, d.hidden);
        let mut hs = self.alloc(&[rows, h]);
        let mut act = self.alloc(&[rows, 3 * h]);
        let mut ghn = self.alloc(&[rows, h]);
        let mut hprev = self.alloc(&[rows, h]);
        let mut gh = self.alloc(&[2 * d.batch, 3 * h]);
        k::gru_seq_fwd(
            k::GruSeqOut {
                hs: hs.data_mut(),
                act: act.data_mut(),
                ghn: ghn.data_mut(),
                hprev: hprev.data_mut(),
                gh: gh.data_mut(),
            },
            k::GruSeqIn {
                gi: self.value(gi).data(),
                w_hh: self.value(w_hh).data(),
                b_hh: b_hh.map(|b| self.value(b).data()),
                h0: self.value(h0).data(),
            },
            d,
        );
        self.pool.put(gh.into_vec());
        let (act, ghn, hprev) = (self.input(act), self.input(ghn), self.input(hprev));
        let mut parents = vec![gi, w_hh, h0];
        parents.extend(b_hh);
        let ctx = GruSeqCtx {
            gi,
            w_hh,
            b_hh,
            h0,
            act,
            ghn,
            hprev,
            dims: d,
        };
        let hs = self.push(hs, Op::Rnn(RnnOp::GruSeq(Box::new(ctx))), &parents);
        let h_t = self.narrow(hs, 0, rows - d.batch, d.batch);
        (hs, h_t)
    }

    /// Shape check of a sequence op, the LSTM's (with its cell state `c0`,
    /// 4 gates) or the GRU's (3 gates); returns its dims.
    #[track_caller]
    fn check_seq(
        &self,
        gi: Var,
        w_hh: Var,
        b_hh: Option<Var>,
        h0: Var,
        c0: Option<Var>,
    ) -> SeqDims {
        let (op, gates) = match c0 {
            Some(_) => ("lstm_seq", 4),
            None => ("gru_seq", 3),
        };
        let (sg, sw, sh) = (self.shape(gi), self.shape(w_hh), self.shape(h0));
        let sb = b_hh.map(|b| self.shape(b));
        let sc = c0.map(|c| self.shape(c));
        let ok = sh.len() == 2 && sg.len() == 2 && sh[0] > 0 && {
            let (b, h) = (sh[0], sh[1]);
            sg[1] == gates * h
                && sg[0].is_multiple_of(b)
                && sg[0] > 0
                && sw == [gates * h, h]
                && sb.is_none_or(|s| s == [gates * h])
                && sc.is_none_or(|s| s == sh)
        };
        assert!(
            ok,
            "{op}: shapes do not fit: gi {sg:?}, w_hh {sw:?}, b_hh {sb:?}, h0 {sh:?}{} \
             (need gi [T·B, {gates}H], w_hh [{gates}H, H], b_hh [{gates}H], h0 [B, H])",
            sc.map(|s| format!(", c0 {s:?}")).unwrap_or_default()
        );
        SeqDims {
            steps: sg[0] / sh[0],
            batch: sh[0],
            hidden: sh[1],
        }
    }

    #[track_caller]
    fn lstm_impl(&mut self, op: &str, gi: Var, gh: Option<Var>, c: Var) -> (Var, Var) {
        let (b, hs) = state_dims(op, self.shape(c));
        for v in std::iter::once(gi).chain(gh) {
            assert_eq!(
                self.shape(v),
                &[b, 4 * hs],
                "{op}: pre-activation {:?} does not fit c {:?} (need [B, 4H])",
                self.shape(v),
                self.shape(c)
            );
        }
        let (mut c_new, mut h_new) = (self.alloc(&[b, hs]), self.alloc(&[b, hs]));
        {
            let ghv = gh.map(|v| self.value(v).data());
            let (giv, cv) = (self.value(gi).data(), self.value(c).data());
            let pre = k::Pre { gi: giv, gh: ghv };
            k::lstm_fwd(c_new.data_mut(), h_new.data_mut(), pre, cv, b, hs);
        }
        let mut parents = vec![gi];
        parents.extend(gh);
        parents.push(c);
        let cv = self.push(c_new, Op::Rnn(RnnOp::LstmC { gi, gh, c }), &parents);
        *parents.last_mut().expect("c is a parent") = cv;
        let op = RnnOp::LstmH { gi, gh, c_new: cv };
        let hv = self.push(h_new, Op::Rnn(op), &parents);
        (hv, cv)
    }

    /// Shape check of a whole cell up front, so a mismatch names the cell and
    /// every operand rather than failing inside one of its `linear`s.
    #[track_caller]
    fn check_cell(&self, op: &str, gates: usize, v: [Var; 6], c: Option<Var>) {
        let s: Vec<&[usize]> = v.iter().map(|&x| self.shape(x)).collect();
        let (x, h, w_ih, w_hh, b_ih, b_hh) = (s[0], s[1], s[2], s[3], s[4], s[5]);
        let ok = x.len() == 2 && h.len() == 2 && x[0] == h[0] && {
            let (i, hs) = (x[1], h[1]);
            w_ih == [gates * hs, i]
                && w_hh == [gates * hs, hs]
                && b_ih == [gates * hs]
                && b_hh == [gates * hs]
                && c.is_none_or(|c| self.shape(c) == h)
        };
        assert!(
            ok,
            "{op}: shapes do not fit: x {x:?}, h {h:?}{}, w_ih {w_ih:?}, w_hh {w_hh:?}, \
             b_ih {b_ih:?}, b_hh {b_hh:?} (need x [B, I], h [B, H], w_ih [{gates}H, I], \
             w_hh [{gates}H, H], biases [{gates}H])",
            c.map(|c| format!(", c {:?}", self.shape(c)))
                .unwrap_or_default()
        );
    }
}

#[track_caller]
fn state_dims(op: &str, shape: &[usize]) -> (usize, usize) {
    assert_eq!(shape.len(), 2, "{op}: state must be [B, H], got {shape:?}");
    (shape[0], shape[1])
}

pub(crate) fn backward(ctx: &mut BackwardCtx, _out: Var, op: &RnnOp, g: &Tensor) {
    match *op {
        RnnOp::LstmC { gi, gh, c } => backward_lstm_c(ctx, g, gi, gh, c),
        RnnOp::LstmH { gi, gh, c_new } => backward_lstm_h(ctx, g, gi, gh, c_new),
        RnnOp::Gru { gi, gh, h } => backward_gru(ctx, g, gi, gh, h),
        RnnOp::LstmSeq(ref s) => backward_lstm_seq(ctx, s, Some(g.data()), None),
        RnnOp::LstmSeqC { seq } => {
            let nodes = ctx.nodes;
            match &nodes[seq.0].op {
                Op::Rnn(RnnOp::LstmSeq(s)) => backward_lstm_seq(ctx, s, None, Some(g.data())),
                other => unreachable!("LstmSeqC of a non-LstmSeq node: {other:?}"),
            }
        }
        RnnOp::GruSeq(ref s) => backward_gru_seq(ctx, s, g.data()),
    }
}

/// `∂W_hh += dpreᵀ · hprev` (one GEMM over all T·B rows), `∂b_hh += Σ_rows dpre`.
fn recurrent_weight_grads(
    ctx: &mut BackwardCtx,
    dpre: &Tensor,
    hprev: Var,
    w_hh: Var,
    b_hh: Option<Var>,
) {
    let (rows, g) = (dpre.shape()[0], dpre.shape()[1]);
    let hp = ctx.value(hprev);
    let h = hp.shape()[1];
    if ctx.needs(w_hh) {
        // Always materialised for faer: it runs the plain orientation ~1.7× faster.
        super::matmul::add_weight_grad(ctx, w_hh, dpre.data(), hp.data(), (rows, g, h), 0);
    }
    if let Some(db) = b_hh.and_then(|b| ctx.grad_mut(b)) {
        k::col_sums_add(db, dpre.data(), g);
    }
}

fn add_into(ctx: &mut BackwardCtx, v: Var, src: &Tensor) {
    if let Some(d) = ctx.grad_mut(v) {
        tensor::elementwise::add_assign(d, src.data());
    }
}

fn backward_lstm_seq(
    ctx: &mut BackwardCtx,
    s: &LstmSeqCtx,
    ghs: Option<&[f32]>,
    gc: Option<&[f32]>,
) {
    let d = s.dims;
    let (rows, b, h) = (d.steps * d.batch, d.batch, d.hidden);
    let mut dgates = ctx.alloc(&[rows, 4 * h]);
    let mut dh0 = ctx.alloc(&[b, h]);
    let mut dc0 = ctx.alloc(&[b, h]);
    let mut carry = ctx.alloc(&[b, h]);
    let mut partials = ctx.alloc(&[k::SEQ_PIECES_MAX * b, h]);
    let keep = s.keep.map(|k| ctx.value(k).data());
    k::lstm_seq_bwd(
        k::LstmSeqGrads {
            dgates: dgates.data_mut(),
            dh0: dh0.data_mut(),
            dc0: dc0.data_mut(),
            carry: carry.data_mut(),
            partials: partials.data_mut(),
        },
        k::LstmSeqBwdIn {
            ghs,
            gc_last: gc,
            act: ctx.value(s.act).data(),
            cs: ctx.value(s.cs).data(),
            c0: ctx.value(s.c0).data(),
            w_hh: ctx.value(s.w_hh).data(),
            keep,
        },
        d,
    );
    recurrent_weight_grads(ctx, &dgates, s.hprev, s.w_hh, s.b_hh);
    add_into(ctx, s.h0, &dh0);
    add_into(ctx, s.c0, &dc0);
    for t in [dh0, dc0, carry, partials] {
        ctx.recycle(t);
    }
    ctx.accumulate(s.gi, dgates);
}

fn backward_gru_seq(ctx: &mut BackwardCtx, s: &GruSeqCtx, ghs: &[f32]) {
    let d = s.dims;
    let (rows, b, h) = (d.steps * d.batch, d.batch, d.hidden);
    let mut dgi = ctx.alloc(&[rows, 3 * h]);
    let mut dgh = ctx.alloc(&[rows, 3 * h]);
    let mut dh0 = ctx.alloc(&[b, h]);
    let mut partials = ctx.alloc(&[k::SEQ_PIECES_MAX * b, h]);
    k::gru_seq_bwd(
        k::GruSeqGrads {
            dgi: dgi.data_mut(),
            dgh: dgh.data_mut(),
            dh0: dh0.data_mut(),
            partials: partials.data_mut(),
        },
        k::GruSeqBwdIn {
            ghs,
            act: ctx.value(s.act).data(),
            ghn: ctx.value(s.ghn).data(),
            hprev: ctx.value(s.hprev).data(),
            w_hh: ctx.value(s.w_hh).data(),
        },
        d,
    );
    recurrent_weight_grads(ctx, &dgh, s.hprev, s.w_hh, s.b_hh);
    add_into(ctx, s.h0, &dh0);
    ctx.recycle(dh0);
    ctx.recycle(partials);
    ctx.recycle(dgh);
    ctx.accumulate(s.gi, dgi);
}

/// Add a gradient of some gate blocks (`[B, w]`) into columns `off..off+w`
/// of every pre-activation parent.
fn scatter_pre(ctx: &mut BackwardCtx, src: Tensor, pre: [Option<Var>; 2], off: usize) {
    let w = src.shape()[1];
    for p in pre.into_iter().flatten() {
        let cols = ctx.value(p).shape()[1];
        if let Some(d) = ctx.grad_mut(p) {
            k::add_cols(d, cols, off, src.data(), w);
        }
    }
    ctx.recycle(src);
}

fn backward_lstm_c(ctx: &mut BackwardCtx, g: &Tensor, gi: Var, gh: Option<Var>, c: Var) {
    let (b, hs) = (g.shape()[0], g.shape()[1]);
    let (giv, cv) = (ctx.value(gi).data(), ctx.value(c).data());
    let ghv = gh.map(|v| ctx.value(v).data());
    let mut d_ifg = ctx.alloc(&[b, 3 * hs]);
    let dc = ctx.grad_mut(c);
    let pre = k::Pre { gi: giv, gh: ghv };
    k::lstm_bwd_c(d_ifg.data_mut(), dc, g.data(), pre, cv, b, hs);
    scatter_pre(ctx, d_ifg, [Some(gi), gh], 0);
}

fn backward_lstm_h(ctx: &mut BackwardCtx, g: &Tensor, gi: Var, gh: Option<Var>, c_new: Var) {
    let (b, hs) = (g.shape()[0], g.shape()[1]);
    let (giv, cn) = (ctx.value(gi).data(), ctx.value(c_new).data());
    let ghv = gh.map(|v| ctx.value(v).data());
    let mut d_o = ctx.alloc(&[b, hs]);
    let dcn = ctx.grad_mut(c_new);
    let pre = k::Pre { gi: giv, gh: ghv };
    k::lstm_bwd_h(d_o.data_mut(), dcn, g.data(), pre, cn, b, hs);
    scatter_pre(ctx, d_o, [Some(gi), gh], 3 * hs);
}

fn backward_gru(ctx: &mut BackwardCtx, g: &Tensor, gi: Var, gh: Var, h: Var) {
    let (b, hs) = (g.shape()[0], g.shape()[1]);
    let (giv, ghv, hv) = (ctx.value(gi), ctx.value(gh), ctx.value(h));
    let (mut dgi, mut dgh) = (ctx.alloc(giv.shape()), ctx.alloc(ghv.shape()));
    let dh = ctx.grad_mut(h);
    let grads = k::GruGrads {
        dgi: dgi.data_mut(),
        dgh: dgh.data_mut(),
        dh,
    };
    k::gru_bwd(grads, g.data(), giv.data(), ghv.data(), hv.data(), b, hs);
    ctx.accumulate(gi, dgi);
    ctx.accumulate(gh, dgh);
}
