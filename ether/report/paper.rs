//! The paper's numbers, embedded so the binary needs no file beside it.
//!
//! Source: `shared/spec/ether-algorithms.md` §9 "Reference numbers to
//! reproduce (paper; 200 k observations)" — Table 1 (success ratio with
//! burn-in), Table 2 (alignment), Table 3 (no burn-in ablation) — and the
//! random policy's success ratio of 14.2 % (issue 28; `ether env baseline`
//! measures ours). Percentages, mean ± std over seeds.

/// The random policy's training success ratio (%) drawn as the floor.
pub const RANDOM_FLOOR: f64 = 14.2;

/// Observations at which the paper reports its numbers.
pub const PAPER_BUDGET: u64 = 200_000;

/// One row of Table 1 or 3: (agent, HIGhER++'s n, burn-in, mean, std).
pub struct SuccessRow {
    pub agent: &'static str,
    pub n_neg: Option<usize>,
    pub burn_in: bool,
    pub mean: f64,
    pub std: f64,
}

const fn row(
    agent: &'static str,
    n_neg: Option<usize>,
    burn_in: bool,
    mean: f64,
    std: f64,
) -> SuccessRow {
    SuccessRow {
        agent,
        n_neg,
        burn_in,
        mean,
        std,
    }
}

/// Tables 1 (burn-in) and 3 (without burn-in).
pub const SUCCESS: [SuccessRow; 12] = [
    row("r2d2", None, true, 16.54, 1.37),
    row("higher+", None, true, 14.84, 1.40),
    row("higher++", Some(1), true, 15.89, 1.19),
    row("higher++", Some(2), true, 16.80, 2.07),
    row("higher++", Some(4), true, 18.10, 2.54),
    row("ether", None, true, 27.63, 1.20),
    row("ether+", None, true, 27.16, 2.57),
    row("r2d2", None, false, 13.02, 1.26),
    row("higher+", None, false, 16.02, 1.79),
    row("higher++", Some(1), false, 14.97, 1.19),
    row("higher++", Some(2), false, 15.89, 0.60),
    row("higher++", Some(4), false, 13.93, 2.29),
];

/// Table 2: (agent, Any-Colour mean, std, Any-Shape mean, std), %.
pub const ALIGNMENT: [(&str, f64, f64, f64, f64); 2] = [
    ("ether", 9.117, 1.676, 0.0, 0.0),
    ("ether+", 32.75, 6.29, 0.0, 0.0),
];

/// The paper's success row for an agent (HIGhER++ by n), with or without
/// burn-in; `None` where the paper has none (HIGhER, ETHER without burn-in).
pub fn success(agent: &str, n_neg: Option<usize>, burn_in: bool) -> Option<&'static SuccessRow> {
    let n = if agent == "higher++" {
        Some(n_neg.unwrap_or(1))
    } else {
        None
    };
    SUCCESS
        .iter()
        .find(|r| r.agent == agent && r.n_neg == n && r.burn_in == burn_in)
}

/// The paper's alignment row for an agent.
pub fn alignment(agent: &str) -> Option<(f64, f64, f64, f64)> {
    ALIGNMENT
        .iter()
        .find(|r| r.0 == agent)
        .map(|r| (r.1, r.2, r.3, r.4))
}
