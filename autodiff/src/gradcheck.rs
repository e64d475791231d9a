//! The shared gradient checker: central finite differences against the tape.
//!
//! The output is scalarised with a fixed random projection `L = Σ w ⊙ y`
//! (w ~ U[−1, 1], seeded) accumulated in f64, so every output element is
//! checked at once. Two modes:
//! - [`check`]: per element of every input and every trainable parameter
//!   (a seeded random subset of at most `max_elems` elements per tensor);
//! - [`check_directional`]: one random direction per input tensor and per
//!   trainable parameter tensor (for whole modules: a wrong gradient of a
//!   small tensor — a bias, a BatchNorm β, an embedding — is not diluted by
//!   the big ones).
//!
//! Numeric derivatives are Richardson-extrapolated central differences,
//! `(4·D(h) − D(2h)) / 3` with `D(h) = (L(x+h) − L(x−h)) / 2h`: the h²
//! error cancels, so the step can be 1e-2 (the f32 rounding noise of
//! the outputs, ~1e-7·|y| / h, drops 10× against h = 1e-3) while staying
//! 2h clear of the kinks the tests keep their inputs away from.
//!
//! Error measure: `|a − n| / max(|a|, |n|, 1e-3 · s)`, where `s` is the
//! largest |analytic| or |numeric| value of the tensor (per-element mode) or
//! of all directional derivatives of the check (directional mode), so a small
//! gradient is judged relative to its tensor, not against an absolute 1
//! (a test may add an explicit absolute floor, [`CheckOptions::abs_floor`]). A
//! non-finite analytic or numeric value is an error of +∞, a trainable
//! parameter without a gradient and a check that compared nothing fail too.
//! The closure must be a pure function of its inputs and parameters (pass
//! fixed noise in).

use crate::params::{ParamId, Params};
use crate::tape::{Tape, Var};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tensor::Tensor;

/// The floor of the error measure is this fraction of the tensor's largest
/// gradient.
pub const SCALE_FLOOR: f64 = 1e-3;

/// Settings of a gradient check.
#[derive(Clone, Debug)]
pub struct CheckOptions {
    /// Finite-difference step h (the stencil reaches ±2h).
    pub eps: f32,
    /// Largest accepted relative error.
    pub tol: f64,
    /// At most this many elements are perturbed per tensor ([`check`] only).
    pub max_elems: usize,
    /// Seed of the projection, the element subset and the direction.
    pub seed: u64,
    /// An absolute floor of the error measure, 0 by default. A test whose
    /// numeric slopes carry a known absolute noise (a scalar loss whose f32
    /// rounding over the step exceeds its smallest gradients) sets it, and
    /// says why.
    pub abs_floor: f64,
}

impl Default for CheckOptions {
    fn default() -> Self {
        Self {
            eps: 1e-2,
            tol: 1e-3,
            max_elems: 64,
            seed: 0x5eed,
            abs_floor: 0.0,
        }
    }
}

/// Outcome of a check.
#[derive(Clone, Debug)]
pub struct CheckReport {
    /// Worst relative error over everything checked (+∞ if any analytic or
    /// numeric value was not finite).
    pub max_rel_err: f64,
    /// Where the worst error was, e.g. `input 1 [17]: analytic .. numeric ..`.
    pub worst: String,
    /// Worst relative error per checked tensor (inputs first, then parameters).
    pub per_tensor: Vec<(String, f64)>,
    /// Number of scalar comparisons made.
    pub comparisons: usize,
    /// Trainable parameters the backward gave no gradient at all.
    pub missing: Vec<String>,
    pub tol: f64,
}

impl CheckReport {
    fn new(tol: f64) -> Self {
        Self {
            max_rel_err: 0.0,
            worst: "nothing checked".into(),
            per_tensor: vec![],
            comparisons: 0,
            missing: vec![],
            tol,
        }
    }

    /// Every comparison below `tol` (NaN is not), at least one comparison,
    /// and a gradient for every trainable parameter.
    pub fn passed(&self) -> bool {
        self.max_rel_err < self.tol && self.comparisons > 0 && self.missing.is_empty()
    }

    /// Keep `e` if it is the worst so far; NaN counts as +∞.
    fn record(&mut self, e: f64, at: impl FnOnce() -> String) {
        let e = if e.is_nan() { f64::INFINITY } else { e };
        self.comparisons += 1;
        if e >= self.max_rel_err {
            self.max_rel_err = e;
            self.worst = at();
        }
    }

    /// Print `GRADCHECK <what> <max rel err>` to stderr (collected for the
    /// per-op error table with `cargo test -- --nocapture | grep GRADCHECK`),
    /// then panic with the report unless it passed.
    #[track_caller]
    pub fn assert_ok(&self, what: &str) {
        eprintln!(
            "GRADCHECK {what} {:.3e} ({} comparisons)",
            self.max_rel_err, self.comparisons
        );
        assert!(
            self.comparisons > 0,
            "gradcheck `{what}` compared nothing (no inputs, no trainable parameters)"
        );
        assert!(
            self.missing.is_empty(),
            "gradcheck `{what}` failed: no gradient for trainable parameter(s) {:?}",
            self.missing
        );
        assert!(
            self.passed(),
            "gradcheck `{what}` failed: max rel err {:.3e} >= {:.1e} at {}; per tensor {:?}",
            self.max_rel_err,
            self.tol,
            self.worst,
            self.per_tensor
        );
    }
}

/// `|a − n| / max(|a|, |n|, floor)`; +∞ when either value is not finite,
/// 0 when they are equal (including both 0).
pub fn rel_err(a: f64, n: f64, floor: f64) -> f64 {
    if !a.is_finite() || !n.is_finite() {
        return f64::INFINITY;
    }
    let d = (a - n).abs();
    if d == 0.0 {
        return 0.0;
    }
    d / a.abs().max(n.abs()).max(floor)
}

/// The larger of two errors with NaN counted as +∞ (`f64::max` drops NaN).
pub fn worst_of(acc: f64, e: f64) -> f64 {
    if e.is_nan() || acc.is_nan() {
        f64::INFINITY
    } else {
        acc.max(e)
    }
}

/// Largest finite |v| over `vs` (non-finite values are caught separately).
fn max_abs(vs: impl IntoIterator<Item = f64>) -> f64 {
    vs.into_iter()
        .filter(|v| v.is_finite())
        .fold(0.0, |m, v| m.max(v.abs()))
}

/// Index and value of the first non-finite element of `g`, if any.
fn first_non_finite(g: &Tensor) -> Option<(usize, f32)> {
    g.data()
        .iter()
        .enumerate()
        .find(|(_, v)| !v.is_finite())
        .map(|(j, &v)| (j, v))
}

/// Evaluate `L = Σ w·y` in f64 on a fresh no-grad tape.
fn loss<F>(f: &F, params: &Params, inputs: &[Tensor], w: &mut Option<Tensor>, seed: u64) -> f64
where
    F: Fn(&mut Tape, &Params, &[Var]) -> Var,
{
    let mut tape = Tape::no_grad();
    let vars: Vec<Var> = inputs.iter().map(|t| tape.input(t.clone())).collect();
    let out = f(&mut tape, params, &vars);
    let y = tape.value(out);
    let w = w.get_or_insert_with(|| projection(y.shape(), seed));
    y.data()
        .iter()
        .zip(w.data())
        .map(|(&a, &b)| a as f64 * b as f64)
        .sum()
}

fn projection(shape: &[usize], seed: u64) -> Tensor {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x9e37_79b9);
    Tensor::uniform(shape, -1.0, 1.0, &mut rng)
}

/// Projection, input gradients and parameter gradients of one analytic pass.
type Analytic = (Tensor, Vec<Option<Tensor>>, Vec<(ParamId, Option<Tensor>)>);

/// Analytic gradients of `L = Σ w·y` w.r.t. every input and trainable parameter.
fn analytic<F>(f: &F, params: &Params, inputs: &[Tensor], seed: u64) -> Analytic
where
    F: Fn(&mut Tape, &Params, &[Var]) -> Var,
{
    let mut tape = Tape::new();
    let vars: Vec<Var> = inputs
        .iter()
        .map(|t| tape.input_with_grad(t.clone()))
        .collect();
    let out = f(&mut tape, params, &vars);
    let w = projection(tape.shape(out), seed);
    let grads = tape.backward_with(out, w.clone());
    let gi = vars.iter().map(|v| grads.leaf(*v).cloned()).collect();
    let gp = params
        .trainable_ids()
        .map(|id| (id, grads.param(id).cloned()))
        .collect();
    (w, gi, gp)
}

fn pick(n: usize, max: usize, rng: &mut ChaCha8Rng) -> Vec<usize> {
    if n <= max {
        return (0..n).collect();
    }
    let mut idx: Vec<usize> = (0..n).collect();
    for i in 0..max {
        let j = rng.random_range(i..n);
        idx.swap(i, j);
    }
    idx.truncate(max);
    idx.sort_unstable();
    idx
}

/// Per-element check of every input and every trainable parameter.
pub fn check<F>(params: &Params, inputs: &[Tensor], f: F, opts: &CheckOptions) -> CheckReport
where
    F: Fn(&mut Tape, &Params, &[Var]) -> Var,
{
    let (w, gi, gp) = analytic(&f, params, inputs, opts.seed);
    let mut w = Some(w);
    let mut rng = ChaCha8Rng::seed_from_u64(opts.seed);
    let mut rep = CheckReport::new(opts.tol);
    let abs_floor = opts.abs_floor;
    // Analytic and numeric values of one tensor's checked elements, judged
    // together so the floor scales with the tensor.
    let judge = |rep: &mut CheckReport, label: String, g: &Tensor, pairs: Vec<(usize, f64)>| {
        let mut worst_t = 0.0;
        if let Some((j, v)) = first_non_finite(g) {
            worst_t = f64::INFINITY;
            rep.record(f64::INFINITY, || {
                format!("{label} [{j}]: analytic {v} (not finite)")
            });
        }
        let scale =
            max_abs(g.data().iter().map(|&v| v as f64)).max(max_abs(pairs.iter().map(|p| p.1)));
        let floor = (SCALE_FLOOR * scale).max(abs_floor);
        for (j, n) in pairs {
            let a = g.data()[j] as f64;
            let e = rel_err(a, n, floor);
            worst_t = worst_of(worst_t, e);
            rep.record(e, || {
                format!("{label} [{j}]: analytic {a:.6e}, numeric {n:.6e} (floor {floor:.1e})")
            });
        }
        rep.per_tensor.push((label, worst_t));
    };
    for (i, input) in inputs.iter().enumerate() {
        let zeros = Tensor::zeros(input.shape());
        let g = gi[i].as_ref().unwrap_or(&zeros);
        let mut pairs = vec![];
        for j in pick(input.numel(), opts.max_elems, &mut rng) {
            let mut xs = inputs.to_vec();
            let x0 = xs[i].data()[j];
            let n = richardson(x0, opts.eps, |x| {
                xs[i].data_mut()[j] = x;
                loss(&f, params, &xs, &mut w, opts.seed)
            });
            pairs.push((j, n));
        }
        judge(&mut rep, format!("input {i}"), g, pairs);
    }
    for (id, g) in gp {
        let name = params.name(id).to_string();
        let Some(g) = g else {
            rep.missing.push(name);
            continue;
        };
        let mut p = params.clone();
        let mut pairs = vec![];
        for j in pick(g.numel(), opts.max_elems, &mut rng) {
            let x0 = params.get(id).data()[j];
            let n = richardson(x0, opts.eps, |x| {
                p.get_mut(id).data_mut()[j] = x;
                loss(&f, &p, inputs, &mut w, opts.seed)
            });
            p.get_mut(id).data_mut()[j] = x0;
            pairs.push((j, n));
        }
        judge(&mut rep, format!("param {name}"), &g, pairs);
    }
    rep
}

/// Directional-derivative check: one random direction per input tensor and
/// per trainable parameter tensor, each compared on its own against the
/// central difference along it.
pub fn check_directional<F>(
    params: &Params,
    inputs: &[Tensor],
    f: F,
    opts: &CheckOptions,
) -> CheckReport
where
    F: Fn(&mut Tape, &Params, &[Var]) -> Var,
{
    let (w, gi, gp) = analytic(&f, params, inputs, opts.seed);
    let mut w = Some(w);
    let mut rng = ChaCha8Rng::seed_from_u64(opts.seed ^ 0xd1ec);
    let mut rep = CheckReport::new(opts.tol);
    // (label, analytic, numeric) per tensor.
    let mut dds: Vec<(String, f64, f64)> = vec![];
    for (i, x) in inputs.iter().enumerate() {
        let d = Tensor::uniform(x.shape(), -1.0, 1.0, &mut rng);
        let label = format!("input {i}");
        let a = match &gi[i] {
            Some(g) => {
                if let Some((j, v)) = first_non_finite(g) {
                    rep.record(f64::INFINITY, || format!("{label} [{j}]: analytic {v}"));
                }
                dot(g, &d)
            }
            None => 0.0,
        };
        let mut xs = inputs.to_vec();
        let n = richardson(0.0, opts.eps, |s| {
            xs[i] = axpy(x, &d, s);
            loss(&f, params, &xs, &mut w, opts.seed)
        });
        dds.push((label, a, n));
    }
    for (id, g) in &gp {
        let name = params.name(*id).to_string();
        let d = Tensor::uniform(params.get(*id).shape(), -1.0, 1.0, &mut rng);
        let Some(g) = g else {
            rep.missing.push(name);
            continue;
        };
        let label = format!("param {name}");
        if let Some((j, v)) = first_non_finite(g) {
            rep.record(f64::INFINITY, || format!("{label} [{j}]: analytic {v}"));
        }
        let mut p = params.clone();
        let n = richardson(0.0, opts.eps, |s| {
            p.set(*id, axpy(params.get(*id), &d, s));
            loss(&f, &p, inputs, &mut w, opts.seed)
        });
        dds.push((label, dot(g, &d), n));
    }
    let scale = max_abs(dds.iter().flat_map(|(_, a, n)| [*a, *n]));
    let floor = (SCALE_FLOOR * scale).max(opts.abs_floor);
    for (label, a, n) in dds {
        let e = rel_err(a, n, floor);
        rep.record(e, || {
            format!("{label} direction: analytic {a:.6e}, numeric {n:.6e} (floor {floor:.1e})")
        });
        rep.per_tensor
            .push((label, if e.is_nan() { f64::INFINITY } else { e }));
    }
    rep
}

/// `(4·D(h) − D(2h)) / 3` of `l` at `x0`, each central difference over the
/// step actually taken in f32.
fn richardson(x0: f32, h: f32, mut l: impl FnMut(f32) -> f64) -> f64 {
    let mut central = |h: f32| {
        let (xp, xm) = (x0 + h, x0 - h);
        let step = xp as f64 - xm as f64;
        let step = if step != 0.0 { step } else { 2.0 * h as f64 };
        (l(xp) - l(xm)) / step
    };
    let (d1, d2) = (central(h), central(2.0 * h));
    (4.0 * d1 - d2) / 3.0
}

fn dot(a: &Tensor, b: &Tensor) -> f64 {
    a.data()
        .iter()
        .zip(b.data())
        .map(|(&x, &y)| x as f64 * y as f64)
        .sum()
}

fn axpy(x: &Tensor, d: &Tensor, s: f32) -> Tensor {
    let data = x
        .data()
        .iter()
        .zip(d.data())
        .map(|(a, b)| a + s * b)
        .collect();
    Tensor::from_vec(x.shape(), data)
}
