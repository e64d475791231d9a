//! The shared gradient checker: central finite differences against the tape.
//!
//! The output is scalarised with a fixed random projection `L = Σ w ⊙ y`
//! (w ~ U[−1, 1], seeded) accumulated in f64, so every output element is
//! checked at once. Two modes:
//! - [`check`]: per element of every input and every trainable parameter
//!   (a seeded random subset of at most `max_elems` elements per tensor);
//! - [`check_directional`]: one random direction over all inputs and
//!   parameters together (for whole modules).
//!
//! Error measure: `|a − n| / max(1, |a|, |n|)`. The closure must be a pure
//! function of its inputs and parameters (pass fixed noise in).

use crate::params::{ParamId, Params};
use crate::tape::{Tape, Var};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tensor::Tensor;

/// Settings of a gradient check.
#[derive(Clone, Debug)]
pub struct CheckOptions {
    /// Finite-difference step.
    pub eps: f32,
    /// Largest accepted relative error.
    pub tol: f64,
    /// At most this many elements are perturbed per tensor ([`check`] only).
    pub max_elems: usize,
    /// Seed of the projection, the element subset and the direction.
    pub seed: u64,
}

impl Default for CheckOptions {
    fn default() -> Self {
        Self {
            eps: 1e-3,
            tol: 1e-2,
            max_elems: 64,
            seed: 0x5eed,
        }
    }
}

/// Outcome of a check.
#[derive(Clone, Debug)]
pub struct CheckReport {
    /// Worst relative error over everything checked.
    pub max_rel_err: f64,
    /// Where the worst error was, e.g. `input 1 [17]: analytic .. numeric ..`.
    pub worst: String,
    /// Worst relative error per checked tensor (inputs first, then parameters).
    pub per_tensor: Vec<(String, f64)>,
    /// Number of scalar comparisons made.
    pub comparisons: usize,
    pub tol: f64,
}

impl CheckReport {
    pub fn passed(&self) -> bool {
        self.max_rel_err < self.tol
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
            self.passed(),
            "gradcheck `{what}` failed: max rel err {:.3e} >= {:.1e} at {}; per tensor {:?}",
            self.max_rel_err,
            self.tol,
            self.worst,
            self.per_tensor
        );
    }
}

fn rel_err(a: f64, n: f64) -> f64 {
    (a - n).abs() / 1f64.max(a.abs()).max(n.abs())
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
    let mut rep = CheckReport {
        max_rel_err: 0.0,
        worst: "nothing checked".into(),
        per_tensor: vec![],
        comparisons: 0,
        tol: opts.tol,
    };
    let eps = opts.eps as f64;
    let record =
        |rep: &mut CheckReport, label: String, j: usize, a: f64, n: f64, worst_t: &mut f64| {
            let e = rel_err(a, n);
            rep.comparisons += 1;
            *worst_t = worst_t.max(e);
            if e >= rep.max_rel_err {
                rep.max_rel_err = e;
                rep.worst = format!("{label} [{j}]: analytic {a:.6e}, numeric {n:.6e}");
            }
        };
    for (i, input) in inputs.iter().enumerate() {
        let zeros = Tensor::zeros(input.shape());
        let g = gi[i].as_ref().unwrap_or(&zeros);
        let mut worst_t = 0.0;
        for j in pick(input.numel(), opts.max_elems, &mut rng) {
            let mut xs = inputs.to_vec();
            let x0 = xs[i].data()[j];
            xs[i].data_mut()[j] = x0 + opts.eps;
            let lp = loss(&f, params, &xs, &mut w, opts.seed);
            xs[i].data_mut()[j] = x0 - opts.eps;
            let lm = loss(&f, params, &xs, &mut w, opts.seed);
            // The actual step in f32 may differ from eps; use it.
            let h = (x0 + opts.eps) as f64 - (x0 - opts.eps) as f64;
            let n = (lp - lm) / if h != 0.0 { h } else { 2.0 * eps };
            record(
                &mut rep,
                format!("input {i}"),
                j,
                g.data()[j] as f64,
                n,
                &mut worst_t,
            );
        }
        rep.per_tensor.push((format!("input {i}"), worst_t));
    }
    for (id, g) in gp {
        let name = params.name(id).to_string();
        let shape = params.get(id).shape().to_vec();
        let zeros = Tensor::zeros(&shape);
        let g = g.unwrap_or(zeros);
        let mut worst_t = 0.0;
        let mut p = params.clone();
        for j in pick(g.numel(), opts.max_elems, &mut rng) {
            let x0 = params.get(id).data()[j];
            p.get_mut(id).data_mut()[j] = x0 + opts.eps;
            let lp = loss(&f, &p, inputs, &mut w, opts.seed);
            p.get_mut(id).data_mut()[j] = x0 - opts.eps;
            let lm = loss(&f, &p, inputs, &mut w, opts.seed);
            p.get_mut(id).data_mut()[j] = x0;
            let h = (x0 + opts.eps) as f64 - (x0 - opts.eps) as f64;
            let n = (lp - lm) / h;
            record(
                &mut rep,
                format!("param {name}"),
                j,
                g.data()[j] as f64,
                n,
                &mut worst_t,
            );
        }
        rep.per_tensor.push((format!("param {name}"), worst_t));
    }
    rep
}

/// Directional-derivative check over all inputs and trainable parameters at once.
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
    let dir_in: Vec<Tensor> = inputs
        .iter()
        .map(|t| Tensor::uniform(t.shape(), -1.0, 1.0, &mut rng))
        .collect();
    let dir_p: Vec<Tensor> = gp
        .iter()
        .map(|(id, _)| Tensor::uniform(params.get(*id).shape(), -1.0, 1.0, &mut rng))
        .collect();
    let mut analytic_dd = 0.0f64;
    for (g, d) in gi.iter().zip(&dir_in) {
        if let Some(g) = g {
            analytic_dd += dot(g, d);
        }
    }
    for ((_, g), d) in gp.iter().zip(&dir_p) {
        if let Some(g) = g {
            analytic_dd += dot(g, d);
        }
    }
    let shifted = |s: f32| {
        let xs: Vec<Tensor> = inputs
            .iter()
            .zip(&dir_in)
            .map(|(x, d)| axpy(x, d, s))
            .collect();
        let mut p = params.clone();
        for ((id, _), d) in gp.iter().zip(&dir_p) {
            let v = axpy(params.get(*id), d, s);
            p.set(*id, v);
        }
        (xs, p)
    };
    let (xp, pp) = shifted(opts.eps);
    let lp = loss(&f, &pp, &xp, &mut w, opts.seed);
    let (xm, pm) = shifted(-opts.eps);
    let lm = loss(&f, &pm, &xm, &mut w, opts.seed);
    let numeric = (lp - lm) / (2.0 * opts.eps as f64);
    let e = rel_err(analytic_dd, numeric);
    CheckReport {
        max_rel_err: e,
        worst: format!("direction: analytic {analytic_dd:.6e}, numeric {numeric:.6e}"),
        per_tensor: vec![("direction".into(), e)],
        comparisons: 1,
        tol: opts.tol,
    }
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
