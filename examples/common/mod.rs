//! Helpers shared by the examples' command lines and timings.

/// Whole-number argument `i` of the command line, or `default`; exits with
/// a message on anything else.
pub fn arg(i: usize, default: usize) -> usize {
    std::env::args().nth(i).map_or(default, |s| {
        s.parse().unwrap_or_else(|_| {
            eprintln!("argument {i} ({s:?}) is not a whole number");
            std::process::exit(2)
        })
    })
}

/// The median (upper middle for an even count) of `v`.
pub fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// The process's kernel policy from `ETHER_KERNELS`
/// ([`ether::kernels::set_from_env`]).
pub fn set_kernels() {
    ether::kernels::set_from_env();
}
