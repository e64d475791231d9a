//! When to go parallel. Every kernel that may use rayon asks here, so the
//! thresholds live in one place and can be tuned by measurement.
//!
//! Rules: rayon only over the batch or output-channel dimension, never nested
//! inside a kernel already called from a parallel loop; reductions that must be
//! reproducible use [`CHUNK`]-sized pieces combined in index order.

/// Below this many f32 elements an elementwise kernel stays on one thread.
pub const ELEMENTWISE_MIN: usize = 1 << 16;

/// Fixed chunk length for deterministic parallel reductions: the partial sums
/// of chunks are always combined in index order, whatever the thread count.
pub const CHUNK: usize = 1 << 14;

/// Number of threads rayon will use (respects `RAYON_NUM_THREADS`).
pub fn threads() -> usize {
    rayon::current_num_threads()
}

/// Threads a faer parallelism stands for (1 for `Par::Seq`), for kernels
/// of ours that take a thread count instead.
pub fn par_threads(par: faer::Par) -> usize {
    match par {
        faer::Par::Seq => 1,
        faer::Par::Rayon(t) => t.get(),
    }
}

/// faer parallelism matching rayon's pool, or sequential for small work.
/// Call sites already inside a rayon parallel loop must pass `Par::Seq`.
pub fn faer_par(flops: usize) -> faer::Par {
    let t = threads();
    if t <= 1 || flops < (1 << 18) {
        faer::Par::Seq
    } else {
        faer::Par::rayon(t)
    }
}
