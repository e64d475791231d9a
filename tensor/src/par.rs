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

/// `f` over `dst` in [`CHUNK`]-sized pieces, on the threads when `dst` has
/// at least [`ELEMENTWISE_MIN`] elements. For elementwise work: any cut gives
/// the same bits.
pub fn pieces_mut(dst: &mut [f32], f: impl Fn(&mut [f32]) + Sync) {
    if dst.len() >= ELEMENTWISE_MIN {
        use rayon::prelude::*;
        dst.par_chunks_mut(CHUNK).for_each(&f);
    } else {
        f(dst);
    }
}

/// [`pieces_mut`] over `dst` and the matching pieces of `src`.
///
/// # Panics
/// If the lengths differ.
#[track_caller]
pub fn pieces_zip(dst: &mut [f32], src: &[f32], f: impl Fn(&mut [f32], &[f32]) + Sync) {
    assert_eq!(
        dst.len(),
        src.len(),
        "par::pieces_zip: destination of {} and source of {} elements",
        dst.len(),
        src.len()
    );
    if dst.len() >= ELEMENTWISE_MIN {
        use rayon::prelude::*;
        dst.par_chunks_mut(CHUNK)
            .zip(src.par_chunks(CHUNK))
            .for_each(|(d, s)| f(d, s));
    } else {
        f(dst, src);
    }
}

/// `dst.copy_from_slice(src)`, on the threads when it is large.
///
/// # Panics
/// If the lengths differ.
#[track_caller]
pub fn copy(dst: &mut [f32], src: &[f32]) {
    pieces_zip(dst, src, |d, s| d.copy_from_slice(s));
}

/// `dst.fill(v)`, on the threads when it is large.
pub fn fill(dst: &mut [f32], v: f32) {
    pieces_mut(dst, |d| d.fill(v));
}

/// Every `row.len()`-long row of `dst` set to `row` (on the threads when
/// `dst` is large).
///
/// # Panics
/// If `dst` is not whole rows.
#[track_caller]
pub fn fill_rows(dst: &mut [f32], row: &[f32]) {
    if row.is_empty() {
        assert!(
            dst.is_empty(),
            "par::fill_rows: {} elements in rows of 0",
            dst.len()
        );
        return;
    }
    assert!(
        dst.len().is_multiple_of(row.len()),
        "par::fill_rows: {} elements in rows of {}",
        dst.len(),
        row.len()
    );
    if dst.len() >= ELEMENTWISE_MIN && threads() > 1 {
        use rayon::prelude::*;
        let rows = CHUNK.div_ceil(row.len());
        dst.par_chunks_mut(rows * row.len()).for_each(|d| {
            d.chunks_exact_mut(row.len())
                .for_each(|r| r.copy_from_slice(row))
        });
    } else {
        dst.chunks_exact_mut(row.len())
            .for_each(|r| r.copy_from_slice(row));
    }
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
