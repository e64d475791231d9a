//! Ape-X style per-actor exploration (spec §3.1):
//! `ε_i(t) = e_i + (1 − e_i)·exp(−t / 10 000)`, `e_i = 0.4^(1 + 2·i/(N−1))`,
//! with t the env steps summed over all actors.

/// Floor ε of actor `i` out of `n` actors (`0.4` for the first, `0.064` for the last).
pub fn epsilon_floor(i: usize, n: usize) -> f64 {
    let frac = if n > 1 {
        i as f64 / (n - 1) as f64
    } else {
        0.0
    };
    0.4f64.powf(1.0 + 2.0 * frac)
}

/// ε of actor `i` after `t` total env steps, with decay constant `decay_steps`.
pub fn epsilon(i: usize, n: usize, t: u64, decay_steps: f64) -> f64 {
    let e = epsilon_floor(i, n);
    e + (1.0 - e) * (-(t as f64) / decay_steps).exp()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn floors_and_decay_match_the_formula() {
        assert!((epsilon_floor(0, 32) - 0.4).abs() < 1e-12);
        assert!((epsilon_floor(31, 32) - 0.064).abs() < 1e-12);
        assert_eq!(epsilon(5, 32, 0, 10_000.0), 1.0);
        let e = epsilon_floor(5, 32);
        let want = e + (1.0 - e) * (-1.0f64).exp();
        assert!((epsilon(5, 32, 10_000, 10_000.0) - want).abs() < 1e-12);
    }
}
