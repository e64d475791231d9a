//! Our own single-precision GEMM (BLIS-style blocking), with an AVX-512 and
//! an AVX2 + FMA register kernel.
//!
//! `C (+)= alpha · A · B` with arbitrary element strides for `A` and `B` and a
//! row-major `C`. `A` is packed first, whole ([`PackedA`]: a weight matrix can
//! be packed once and reused for every image or time step); then
//!
//! ```text
//! for each KC-deep block of the inner dimension       (pc)
//!   for each NC-wide block of columns of C            (jc)   pack B[pc, jc] into NR-wide panels (L2)
//!     for each MR panel of A (L1), for each NR panel of B:  the register tile
//! ```
//!
//! The AVX-512 micro-kernel holds a 12×32 tile of C in 24 zmm registers; per
//! step of the inner dimension it loads two vectors of packed B and
//! broadcasts twelve values of packed A. The AVX2 kernel is the same with a
//! 6×16 tile in 12 ymm registers (the most that leaves room for the two B
//! vectors and the broadcast), and smaller blocks for a 512 KiB L2. Row tails
//! use the same kernel with fewer rows (a const parameter), column tails
//! partial vectors (masked stores on AVX-512; masked loads and 4/2/1-lane
//! plain stores on AVX2, where a masked store is slow on AMD Zen 3).
//!
//! Threads: the product is cut into contiguous blocks of C rows or columns
//! (the longer side), one per thread, each a sequential GEMM with its own
//! packing buffers. Every element of C is summed over the inner dimension in
//! the same order whatever the cut, so the result does not depend on the
//! thread count.
//!
//! Which kernel runs is the process's [`crate::policy::KernelPolicy`]
//! ([`isa`]): automatically AVX-512F where the CPU has it, else AVX2 + FMA,
//! else none (then [`available`] is false and [`crate::matmul::gemm`] sends
//! every product to faer); `gemm=faer` turns ours off, `gemm=avx2` runs the
//! AVX2 kernel on an AVX-512 CPU. [`sgemm_isa`] and [`PackedA::for_isa`]
//! take the kernel explicitly (tests run both in one process); a packed A
//! remembers its kernel, whose tile sizes it was packed for.

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;
use std::cell::Cell;

#[cfg(target_arch = "x86_64")]
use crate::lanes::{load_lanes, store_lanes};

/// A register kernel.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Isa {
    /// 12×32 tile in zmm registers.
    Avx512,
    /// 6×16 tile in ymm registers (AVX2 + FMA).
    Avx2,
    /// bf16 operands, f32 accumulation: 12×32 tile in zmm registers,
    /// `vdpbf16ps` on k-pairs (AVX512-BF16).
    Avx512Bf16,
    /// The same numerics as [`Isa::Avx512Bf16`] in portable code (two f32
    /// FMAs per k-pair, [`crate::bf16::dot2`]): bit-identical results on
    /// inputs without denormals, on any CPU, far slower.
    Bf16Portable,
}

impl Isa {
    /// Whether this kernel multiplies bf16 operands (packed as k-pairs).
    pub fn is_bf16(self) -> bool {
        matches!(self, Isa::Avx512Bf16 | Isa::Bf16Portable)
    }
}

/// Tile and block sizes of a kernel: MR × NR register tile, KC-deep blocks
/// of the inner dimension, NC-wide blocks of packed B.
#[derive(Clone, Copy, Debug)]
struct Geom {
    isa: Isa,
    mr: usize,
    nr: usize,
    kc: usize,
    nc: usize,
}

impl Geom {
    /// AVX-512: an A panel (KC·MR floats = 24 KiB) stays in L1, a packed B
    /// block (KC·NC floats = 1 MiB) in L2.
    const AVX512: Geom = Geom {
        isa: Isa::Avx512,
        mr: 12,
        nr: 32,
        kc: 512,
        nc: 16 * 32,
    };
    /// AVX2: A panel 6 KiB, B block 256 KiB (half of a Zen 3 core's L2).
    const AVX2: Geom = Geom {
        isa: Isa::Avx2,
        mr: 6,
        nr: 16,
        kc: 256,
        nc: 16 * 16,
    };

    /// bf16 (both kernels: the same KC, so the same rounding of C per
    /// block): an A panel (KC/2 · MR words = 12 KiB) in L1, a packed B
    /// block (KC/2 · NC words = 512 KiB) in L2.
    const BF16_AVX512: Geom = Geom {
        isa: Isa::Avx512Bf16,
        kc: BF16_KC,
        ..Geom::AVX512
    };
    const BF16_PORTABLE: Geom = Geom {
        isa: Isa::Bf16Portable,
        ..Geom::BF16_AVX512
    };

    fn of(isa: Isa) -> Geom {
        match isa {
            Isa::Avx512 => Geom::AVX512,
            Isa::Avx2 => Geom::AVX2,
            Isa::Avx512Bf16 => Geom::BF16_AVX512,
            Isa::Bf16Portable => Geom::BF16_PORTABLE,
        }
    }
}

/// The inner-dimension block of the bf16 kernels (both): every element of
/// C is summed in blocks of `BF16_KC / 2` k-pairs, each block from zero and
/// then added to C. The direct bf16 convolution ([`crate::direct`]) sums in
/// the same blocks, so it gives the im2col GEMM's bits.
pub(crate) const BF16_KC: usize = 512;

/// How many k-steps ahead the micro-kernels prefetch packed B.
#[cfg(target_arch = "x86_64")]
const PF: usize = 16;

/// How many k-steps ahead a tile that reads its A panel for the first time
/// (the first column tile of a block) prefetches A.
#[cfg(target_arch = "x86_64")]
const PF_A: usize = 48;

/// The kernel of the process's policy ([`crate::policy::Kernels::current`]),
/// `None` where faer does every product (no AVX2 + FMA, or `gemm=faer`).
pub fn isa() -> Option<Isa> {
    crate::policy::Kernels::current().isa()
}

/// Whether this process runs one of our kernels.
pub fn available() -> bool {
    isa().is_some()
}

/// Panics unless this CPU can execute `isa` (an explicit kernel choice that
/// did not come through the policy, which admits only what the CPU runs).
#[track_caller]
fn check_runs(op: &str, isa: Isa) {
    assert!(
        cpu_runs_isa(isa),
        "sgemm::{op}: this CPU cannot execute the {isa:?} kernel"
    );
}

/// Whether this CPU can execute a register kernel.
pub fn cpu_runs_isa(isa: Isa) -> bool {
    match isa {
        Isa::Avx512 => crate::policy::cpu_runs(crate::policy::Gemm::Avx512),
        Isa::Avx2 => crate::policy::cpu_runs(crate::policy::Gemm::Avx2),
        Isa::Avx512Bf16 => crate::bf16::cpu_has_avx512bf16(),
        Isa::Bf16Portable => true,
    }
}

/// A strided read-only matrix: element `(i, j)` at `ptr[i·rs + j·cs]`.
#[derive(Clone, Copy)]
pub struct Strided {
    pub ptr: *const f32,
    pub rs: usize,
    pub cs: usize,
}
// SAFETY: a Strided is only read, and the caller keeps the memory alive and
// unaliased by writers for the duration of the call.
unsafe impl Send for Strided {}
unsafe impl Sync for Strided {}

#[derive(Clone, Copy)]
struct OutPtr(*mut f32);
// SAFETY: threads write disjoint row or column blocks of C.
unsafe impl Send for OutPtr {}
unsafe impl Sync for OutPtr {}

thread_local! {
    static A_BUF: Cell<Vec<f32>> = const { Cell::new(Vec::new()) };
    static B_BUF: Cell<Vec<f32>> = const { Cell::new(Vec::new()) };
    static A16_BUF: Cell<Vec<u32>> = const { Cell::new(Vec::new()) };
    static B16_BUF: Cell<Vec<u32>> = const { Cell::new(Vec::new()) };
}

/// Runs `f` with this thread's buffer taken out of `slot` (a nested call on
/// the same thread, e.g. from a task rayon steals while we wait, finds an
/// empty buffer and allocates its own instead of aliasing ours).
fn with_buf<T, R>(
    slot: &'static std::thread::LocalKey<Cell<Vec<T>>>,
    f: impl FnOnce(&mut Vec<T>) -> R,
) -> R {
    let mut v = slot.with(|c| c.take());
    let r = f(&mut v);
    slot.with(|c| c.set(v));
    r
}

/// A 64-byte aligned window of at least `len` 4-byte values inside `v`.
fn aligned<T: Copy + Default>(v: &mut Vec<T>, len: usize) -> &mut [T] {
    if v.len() < len + 16 {
        v.resize(len + 16, T::default());
    }
    let off = v.as_ptr().align_offset(64).min(15);
    &mut v[off..off + len]
}

/// The left operand packed once for many products (a weight matrix used for
/// every image of a batch, or every step of a sequence).
///
/// Layout: for each KC-deep block of the inner dimension, the MR-tall panels
/// of all `m` rows, each `kc × h` with the panel's column contiguous (`h` =
/// MR, the last panel `m mod MR`). Block `pc` starts at `pc · m`. For a bf16
/// kernel the same in `data16` with k-pairs ([`crate::bf16`]) in place of
/// single values: panels `⌈kc/2⌉ × h` words, block `pc` at `pc/2 · m`.
#[derive(Default)]
pub struct PackedA {
    m: usize,
    k: usize,
    data: Vec<f32>,
    data16: Vec<u32>,
    /// The kernel every packing uses ([`PackedA::for_isa`]); `None`: the
    /// process's.
    want: Option<Isa>,
    /// The kernel the current contents were packed for.
    isa: Option<Isa>,
}

impl PackedA {
    /// An empty buffer that packs for the process's kernel ([`isa`]).
    pub fn new() -> Self {
        Self::default()
    }

    /// An empty buffer that packs for `isa`, whatever the process's policy.
    ///
    /// # Panics
    /// If this CPU cannot execute `isa`.
    #[track_caller]
    pub fn for_isa(isa: Isa) -> Self {
        check_runs("PackedA::for_isa", isa);
        Self {
            want: Some(isa),
            ..Self::default()
        }
    }

    /// The kernel the contents were packed for (`None` before the first packing).
    pub fn isa(&self) -> Option<Isa> {
        self.isa
    }

    /// A row-major `a` `[m, k]`, packed.
    ///
    /// # Panics
    /// If `a` does not hold `m · k` elements.
    #[track_caller]
    pub fn from_row_major(a: &[f32], m: usize, k: usize) -> Self {
        Self::from_slice("from_row_major", a, m, k, true)
    }

    /// `A` `[m, k]` stored column-major (i.e. `a` is `Aᵀ` `[k, m]`
    /// row-major), packed: a row-major weight `W` `[k, m]` packed as `Wᵀ`.
    ///
    /// # Panics
    /// If `a` does not hold `m · k` elements.
    #[track_caller]
    pub fn from_col_major(a: &[f32], m: usize, k: usize) -> Self {
        Self::from_slice("from_col_major", a, m, k, false)
    }

    #[track_caller]
    fn from_slice(op: &str, a: &[f32], m: usize, k: usize, row_major: bool) -> Self {
        let mut pa = Self::new();
        pa.pack_slice(op, a, m, k, row_major, 1);
        pa
    }

    /// Packs a row-major (`row_major`) or column-major `a` `[m, k]` into
    /// this buffer on up to `threads` threads, reusing its memory: a weight
    /// repacked on every call (an LSTM's W_hh per sequence) costs no
    /// allocation and no zero-fill once the buffer is large enough.
    ///
    /// # Panics
    /// If `a` does not hold `m · k` elements.
    #[track_caller]
    pub fn repack(&mut self, a: &[f32], m: usize, k: usize, row_major: bool, threads: usize) {
        self.pack_slice("repack", a, m, k, row_major, threads);
    }

    /// [`PackedA::repack`], naming `op` in the length check's message.
    #[track_caller]
    fn pack_slice(
        &mut self,
        op: &str,
        a: &[f32],
        m: usize,
        k: usize,
        row_major: bool,
        threads: usize,
    ) {
        assert_eq!(
            a.len(),
            m * k,
            "PackedA::{op}: {} elements for [{m}, {k}]",
            a.len()
        );
        let (rs, cs) = if row_major { (k, 1) } else { (1, m) };
        // SAFETY: `a` holds exactly the `m · k` elements of `[m, k]` in the
        // layout `(rs, cs)` describes (checked above).
        unsafe {
            self.pack_par(
                Strided {
                    ptr: a.as_ptr(),
                    rs,
                    cs,
                },
                m,
                k,
                threads.max(1),
            )
        };
    }

    /// Rows and inner dimension of the packed matrix.
    pub fn shape(&self) -> (usize, usize) {
        (self.m, self.k)
    }

    /// Packs `A[m, k]` into this buffer (reusing its memory).
    ///
    /// # Safety
    /// `a` must be valid for every element of `[m, k]`.
    pub unsafe fn pack(&mut self, a: Strided, m: usize, k: usize) {
        self.pack_par(a, m, k, 1)
    }

    /// [`PackedA::pack`] on up to `threads` threads (whole panels each).
    ///
    /// # Safety
    /// As [`PackedA::pack`].
    ///
    /// # Panics
    /// Where the buffer was made by [`PackedA::new`] and [`available`] is false.
    pub unsafe fn pack_par(&mut self, a: Strided, m: usize, k: usize, threads: usize) {
        let isa = self
            .want
            .or_else(isa)
            .expect("PackedA::pack: no kernel in this process (sgemm::available() is false)");
        self.m = m;
        self.k = k;
        self.isa = Some(isa);
        if isa.is_bf16() {
            self.pack_bf16(a, m, k, threads);
            return;
        }
        if self.data.len() < m * k {
            self.data.resize(m * k, 0.0);
        }
        let g = Geom::of(isa);
        let parts = threads.min(m.div_ceil(g.mr)).max(1);
        let rows = m.div_ceil(g.mr).div_ceil(parts) * g.mr;
        for pc in (0..k).step_by(g.kc) {
            let kc = (k - pc).min(g.kc);
            let block = &mut self.data[pc * m..pc * m + kc * m];
            if parts == 1 {
                pack_a(block, a, g.mr, 0, m, pc, kc);
            } else {
                use rayon::prelude::*;
                block
                    .par_chunks_mut(rows * kc)
                    .enumerate()
                    .for_each(|(i, d)| {
                        pack_a(d, a, g.mr, i * rows, d.len() / kc, pc, kc);
                    });
            }
        }
    }

    fn block(&self, pc: usize, row0: usize, kc: usize) -> &[f32] {
        &self.data[pc * self.m + row0 * kc..pc * self.m + self.m * kc]
    }

    /// [`PackedA::pack_par`] for a bf16 kernel: k-pairs rounded to bf16.
    unsafe fn pack_bf16(&mut self, a: Strided, m: usize, k: usize, threads: usize) {
        let g = Geom::of(self.isa.expect("set by pack_par"));
        let words = m * k.div_ceil(2);
        if self.data16.len() < words {
            self.data16.resize(words, 0);
        }
        let parts = threads.min(m.div_ceil(g.mr)).max(1);
        let rows = m.div_ceil(g.mr).div_ceil(parts) * g.mr;
        for pc in (0..k).step_by(g.kc) {
            let kc = (k - pc).min(g.kc);
            let kp = kc.div_ceil(2);
            let block = &mut self.data16[pc / 2 * m..pc / 2 * m + kp * m];
            if parts == 1 {
                pack_a_bf16(block, a, g.mr, 0, m, pc, kc, simd_packing());
            } else {
                use rayon::prelude::*;
                block
                    .par_chunks_mut(rows * kp)
                    .enumerate()
                    .for_each(|(i, d)| {
                        pack_a_bf16(d, a, g.mr, i * rows, d.len() / kp, pc, kc, simd_packing());
                    });
            }
        }
    }

    fn block16(&self, pc: usize, row0: usize, kc: usize) -> &[u32] {
        let kp = kc.div_ceil(2);
        let base = pc / 2 * self.m;
        &self.data16[base + row0 * kp..base + self.m * kp]
    }
}

/// `C[m, n] (+)= alpha · A[m, k] · B[k, n]`, `C` row-major with row stride
/// `ldc`; `accumulate = false` overwrites C. `threads` ≥ 1. The process's
/// kernel ([`isa`]).
///
/// # Safety
/// `available()` must be true; `a`, `b` must be valid for every element of
/// their shapes, `c` for `m` rows of `ldc ≥ n` floats, and `c` must not
/// overlap `a` or `b`.
#[allow(clippy::too_many_arguments)]
pub unsafe fn sgemm(
    m: usize,
    n: usize,
    k: usize,
    alpha: f32,
    a: Strided,
    b: Strided,
    c: *mut f32,
    ldc: usize,
    accumulate: bool,
    threads: usize,
) {
    let isa = isa().expect("sgemm: no kernel in this process (sgemm::available() is false)");
    sgemm_isa(isa, m, n, k, alpha, a, b, c, ldc, accumulate, threads)
}

/// [`sgemm`] on the kernel `isa`, whatever the process's policy.
///
/// # Safety
/// As [`sgemm`], with this CPU able to execute `isa` (checked: panics).
#[allow(clippy::too_many_arguments)]
pub unsafe fn sgemm_isa(
    isa: Isa,
    m: usize,
    n: usize,
    k: usize,
    alpha: f32,
    a: Strided,
    b: Strided,
    c: *mut f32,
    ldc: usize,
    accumulate: bool,
    threads: usize,
) {
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            for i in 0..m {
                std::ptr::write_bytes(c.add(i * ldc), 0, n);
            }
        }
        return;
    }
    check_runs("sgemm_isa", isa);
    let mut pa = PackedA {
        m: 0,
        k: 0,
        data: A_BUF.with(|c| c.take()),
        data16: A16_BUF.with(|c| c.take()),
        want: Some(isa),
        isa: None,
    };
    pa.pack_par(a, m, k, threads);
    sgemm_packed(&pa, n, alpha, b, c, ldc, accumulate, threads);
    A_BUF.with(|c| c.set(pa.data));
    A16_BUF.with(|c| c.set(pa.data16));
}

/// `C[m, n] (+)= alpha · A · B[k, n]` with `A[m, k]` already packed.
///
/// # Safety
/// As [`sgemm`]; `b` valid for `[k, n]` with `k` the packed inner dimension.
#[allow(clippy::too_many_arguments)]
pub unsafe fn sgemm_packed(
    pa: &PackedA,
    n: usize,
    alpha: f32,
    b: Strided,
    c: *mut f32,
    ldc: usize,
    accumulate: bool,
    threads: usize,
) {
    let m = pa.m;
    if m == 0 || n == 0 {
        return;
    }
    let c = OutPtr(c);
    let g = Geom::of(pa.isa.expect("sgemm_packed: A was never packed"));
    // Cut along the longer side, in whole register tiles.
    let (tiles, unit, by_cols) = if n >= m {
        (n.div_ceil(g.nr), g.nr, true)
    } else {
        (m.div_ceil(g.mr), g.mr, false)
    };
    let parts = threads.min(tiles).max(1);
    if parts == 1 {
        seq(pa, 0, m, n, alpha, b, c, ldc, accumulate);
        return;
    }
    let per = tiles.div_ceil(parts) * unit;
    rayon::scope(|s| {
        for p in 0..parts {
            let lo = p * per;
            let hi = ((p + 1) * per).min(if by_cols { n } else { m });
            if lo >= hi {
                continue;
            }
            s.spawn(move |_| {
                let c = c;
                if by_cols {
                    let bp = Strided {
                        ptr: b.ptr.add(lo * b.cs),
                        ..b
                    };
                    seq(
                        pa,
                        0,
                        m,
                        hi - lo,
                        alpha,
                        bp,
                        OutPtr(c.0.add(lo)),
                        ldc,
                        accumulate,
                    );
                } else {
                    seq(
                        pa,
                        lo,
                        hi - lo,
                        n,
                        alpha,
                        b,
                        OutPtr(c.0.add(lo * ldc)),
                        ldc,
                        accumulate,
                    );
                }
            });
        }
    });
}

/// Columns of a packed bf16 B panel (the register tile's width).
pub(crate) const BF16_NR: usize = 32;

/// Words of a bf16 `B` `[k, n]` packed ahead for [`sgemm_bf16_prepacked`]:
/// `⌈n / 32⌉` panels of `⌈k / 2⌉ × 32` words.
pub(crate) fn bf16_packed_b_len(k: usize, n: usize) -> usize {
    k.div_ceil(2) * n.div_ceil(BF16_NR) * BF16_NR
}

/// Where word `(q, j)` (k-pair `q`, column `j`) of a bf16 `B` with `kp`
/// k-pairs sits in its packed form (module doc of [`crate::bf16`]): panel
/// `j / 32`, row `q`, lane `j mod 32`: what `pack_b_bf16` writes for one
/// k-block and one column block.
#[inline(always)]
pub(crate) fn bf16_packed_b_at(kp: usize, q: usize, j: usize) -> usize {
    (j / BF16_NR) * kp * BF16_NR + q * BF16_NR + j % BF16_NR
}

/// `C[m, n] = A · B` (overwritten, C row-major with row stride `ldc`) on
/// one thread, with `A` packed for a bf16 kernel and `B` `[k, n]` already
/// in the packed layout ([`bf16_packed_b_at`]; the padding columns of the
/// last panel may hold anything, NaN included: their lanes are never
/// stored) by its producer, so nothing is rounded or
/// copied here. One k-block and one column block (`k ≤ BF16_KC`, `n ≤` the
/// block width 512): the bits of [`sgemm_isa`] on the same operands.
///
/// # Safety
/// `c` valid for `m` rows of `ldc ≥ n` floats, not overlapping `bp`.
///
/// # Panics
/// If `pa` is not packed for a bf16 kernel, the block limits are exceeded,
/// or `bp` is shorter than [`bf16_packed_b_len`].
pub(crate) unsafe fn sgemm_bf16_prepacked(
    pa: &PackedA,
    bp: &[u32],
    n: usize,
    c: *mut f32,
    ldc: usize,
) {
    let g = Geom::of(pa.isa.expect("sgemm_bf16_prepacked: A was never packed"));
    let (m, k) = (pa.m, pa.k);
    assert!(
        g.isa.is_bf16()
            && (1..=g.kc).contains(&k)
            && n <= g.nc
            && bp.len() >= bf16_packed_b_len(k, n),
        "sgemm_bf16_prepacked: A [{m}, {k}] on {:?}, B of {} words for n = {n} (one block of 1 ≤ k ≤ {}, n ≤ {})",
        g.isa,
        bp.len(),
        g.kc,
        g.nc
    );
    if m == 0 || n == 0 {
        return;
    }
    block_bf16(g, pa.block16(0, 0, k), bp, m, n, k, 1.0, c, ldc, false);
}

/// One thread's share: rows `row0..row0 + rows` of C (`c` points at row
/// `row0`; `row0` a multiple of the tile's MR), all `n` columns.
#[allow(clippy::too_many_arguments)]
unsafe fn seq(
    pa: &PackedA,
    row0: usize,
    rows: usize,
    n: usize,
    alpha: f32,
    b: Strided,
    c: OutPtr,
    ldc: usize,
    accumulate: bool,
) {
    let k = pa.k;
    let g = Geom::of(pa.isa.expect("sgemm: A was never packed"));
    if g.isa.is_bf16() {
        with_buf(&B16_BUF, |vb| {
            let nc_max = n.min(g.nc).div_ceil(g.nr) * g.nr;
            let bpack = aligned(vb, k.min(g.kc).div_ceil(2) * nc_max);
            for pc in (0..k).step_by(g.kc) {
                let kc = (k - pc).min(g.kc);
                let ablock = pa.block16(pc, row0, kc);
                let add = accumulate || pc > 0;
                for jc in (0..n).step_by(g.nc) {
                    let nc = (n - jc).min(g.nc);
                    pack_b_bf16(bpack, b, g.nr, pc, kc, jc, nc, simd_packing());
                    block_bf16(g, ablock, bpack, rows, nc, kc, alpha, c.0.add(jc), ldc, add);
                }
            }
        });
        return;
    }
    with_buf(&B_BUF, |vb| {
        let nc_max = n.min(g.nc).div_ceil(g.nr) * g.nr;
        let bpack = aligned(vb, k.min(g.kc) * nc_max);
        for pc in (0..k).step_by(g.kc) {
            let kc = (k - pc).min(g.kc);
            let ablock = pa.block(pc, row0, kc);
            let add = accumulate || pc > 0;
            for jc in (0..n).step_by(g.nc) {
                let nc = (n - jc).min(g.nc);
                pack_b(bpack, b, g.nr, pc, kc, jc, nc);
                block(g, ablock, bpack, rows, nc, kc, alpha, c.0.add(jc), ldc, add);
            }
        }
    });
}

/// `dst[c·ds + r] = src[r·ss + c]` for `r < rows`, `c < cols`: on x86-64,
/// 4×4 blocks transposed in SSE registers; the edges (and everything on
/// other targets, where this is never on the hot path, see [`available`])
/// element by element.
unsafe fn transpose_into(
    dst: *mut f32,
    ds: usize,
    src: *const f32,
    ss: usize,
    rows: usize,
    cols: usize,
) {
    #[cfg(target_arch = "x86_64")]
    let (r4, c4) = (rows / 4 * 4, cols / 4 * 4);
    #[cfg(not(target_arch = "x86_64"))]
    let (r4, c4) = (0, 0);
    #[cfg(target_arch = "x86_64")]
    for r in (0..r4).step_by(4) {
        for c in (0..c4).step_by(4) {
            let s = src.add(r * ss + c);
            let x0 = _mm_loadu_ps(s);
            let x1 = _mm_loadu_ps(s.add(ss));
            let x2 = _mm_loadu_ps(s.add(2 * ss));
            let x3 = _mm_loadu_ps(s.add(3 * ss));
            let t0 = _mm_unpacklo_ps(x0, x1);
            let t1 = _mm_unpacklo_ps(x2, x3);
            let t2 = _mm_unpackhi_ps(x0, x1);
            let t3 = _mm_unpackhi_ps(x2, x3);
            let d = dst.add(c * ds + r);
            _mm_storeu_ps(d, _mm_movelh_ps(t0, t1));
            _mm_storeu_ps(d.add(ds), _mm_movehl_ps(t1, t0));
            _mm_storeu_ps(d.add(2 * ds), _mm_movelh_ps(t2, t3));
            _mm_storeu_ps(d.add(3 * ds), _mm_movehl_ps(t3, t2));
        }
    }
    // Columns past the blocks for the blocked rows, then the remaining rows.
    for r in 0..r4 {
        for c in c4..cols {
            *dst.add(c * ds + r) = *src.add(r * ss + c);
        }
    }
    for r in r4..rows {
        for c in 0..cols {
            *dst.add(c * ds + r) = *src.add(r * ss + c);
        }
    }
}

/// Packs `B[p0..p0+kc, j0..j0+nc]` as `nr`-wide panels, each `kc × nr`
/// row-major, the last one zero-padded.
unsafe fn pack_b(
    dst: &mut [f32],
    b: Strided,
    nr: usize,
    p0: usize,
    kc: usize,
    j0: usize,
    nc: usize,
) {
    for (jp, panel) in (0..nc).step_by(nr).zip(dst.chunks_exact_mut(kc * nr)) {
        let w = (nc - jp).min(nr);
        let base = b.ptr.add(p0 * b.rs + (j0 + jp) * b.cs);
        if b.cs == 1 {
            for p in 0..kc {
                let src = std::slice::from_raw_parts(base.add(p * b.rs), w);
                let row = &mut panel[p * nr..p * nr + nr];
                row[..w].copy_from_slice(src);
                row[w..].fill(0.0);
            }
        } else {
            if w < nr {
                panel.fill(0.0);
            }
            if b.rs == 1 {
                transpose_into(panel.as_mut_ptr(), nr, base, b.cs, w, kc);
            } else {
                for j in 0..w {
                    for p in 0..kc {
                        *panel.get_unchecked_mut(p * nr + j) = *base.add(j * b.cs + p * b.rs);
                    }
                }
            }
        }
    }
}

/// Packs `A[i0..i0+mc, p0..p0+kc]` as `mr`-tall panels, each `kc × h`
/// (column of the panel contiguous); the last panel has `h = mc mod mr` rows.
unsafe fn pack_a(
    dst: &mut [f32],
    a: Strided,
    mr: usize,
    i0: usize,
    mc: usize,
    p0: usize,
    kc: usize,
) {
    let mut off = 0;
    for ip in (0..mc).step_by(mr) {
        let h = (mc - ip).min(mr);
        let panel = &mut dst[off..off + kc * h];
        let base = a.ptr.add((i0 + ip) * a.rs + p0 * a.cs);
        if a.rs == 1 {
            for p in 0..kc {
                let src = std::slice::from_raw_parts(base.add(p * a.cs), h);
                panel[p * h..p * h + h].copy_from_slice(src);
            }
        } else if a.cs == 1 {
            transpose_into(panel.as_mut_ptr(), h, base, a.rs, h, kc);
        } else {
            for r in 0..h {
                for p in 0..kc {
                    *panel.get_unchecked_mut(p * h + r) = *base.add(r * a.rs + p * a.cs);
                }
            }
        }
        off += kc * h;
    }
}

/// Whether the bf16 packing runs its AVX-512F code (the same bits as the
/// scalar [`crate::bf16::pair`]; used where the CPU has AVX-512F, whatever
/// the bf16 kernel).
fn simd_packing() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512f")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// [`pack_b`] for a bf16 kernel: `B[p0..p0+kc, j0..j0+nc]` as `nr`-wide
/// panels of k-pairs, each `⌈kc/2⌉ × nr` words, rounded to bf16
/// ([`crate::bf16::pair`]); the last panel and an odd `kc`'s last high
/// halves zero-padded.
#[allow(clippy::too_many_arguments)]
unsafe fn pack_b_bf16(
    dst: &mut [u32],
    b: Strided,
    nr: usize,
    p0: usize,
    kc: usize,
    j0: usize,
    nc: usize,
    simd: bool,
) {
    use crate::bf16::pair;
    let kp = kc.div_ceil(2);
    // `simd` ([`simd_packing`]): the AVX-512 rounding, which computes the
    // same bits as `pair` (integer ops only).
    #[cfg(not(target_arch = "x86_64"))]
    let _ = simd;
    for (jp, panel) in (0..nc).step_by(nr).zip(dst.chunks_exact_mut(kp * nr)) {
        let w = (nc - jp).min(nr);
        let base = b.ptr.add(p0 * b.rs + (j0 + jp) * b.cs);
        if b.rs == 1 && b.cs != 1 {
            // k contiguous in memory: each column's pairs are adjacent values.
            if w < nr {
                panel.fill(0);
            }
            let mut j0 = 0;
            #[cfg(target_arch = "x86_64")]
            if simd {
                // 16 columns × 16 pairs at a time, rounded and transposed in
                // registers; the pairs past the last whole block of 32
                // values go to the scalar loop below.
                let qs = kc / 32 * 16;
                while j0 < w {
                    let cols = (w - j0).min(16);
                    for q0 in (0..qs).step_by(16) {
                        pairs_transposed(
                            panel.as_mut_ptr().add(q0 * nr + j0),
                            nr,
                            base.add(j0 * b.cs + 2 * q0),
                            b.cs,
                            cols,
                        );
                    }
                    for j in j0..j0 + cols {
                        let col = base.add(j * b.cs);
                        for q in qs..kp {
                            let x1 = if 2 * q + 1 < kc {
                                *col.add(2 * q + 1)
                            } else {
                                0.0
                            };
                            *panel.get_unchecked_mut(q * nr + j) = pair(*col.add(2 * q), x1);
                        }
                    }
                    j0 += cols;
                }
            }
            for j in j0..w {
                let col = base.add(j * b.cs);
                for q in 0..kp {
                    let x1 = if 2 * q + 1 < kc {
                        *col.add(2 * q + 1)
                    } else {
                        0.0
                    };
                    *panel.get_unchecked_mut(q * nr + j) = pair(*col.add(2 * q), x1);
                }
            }
            continue;
        }
        for q in 0..kp {
            let row = &mut panel[q * nr..q * nr + nr];
            let r0 = base.add(2 * q * b.rs);
            if 2 * q + 1 < kc {
                let r1 = r0.add(b.rs);
                if b.cs == 1 {
                    let (s0, s1) = (
                        std::slice::from_raw_parts(r0, w),
                        std::slice::from_raw_parts(r1, w),
                    );
                    #[cfg(target_arch = "x86_64")]
                    if simd {
                        pair_rows_avx512(&mut row[..w], s0, s1);
                        row[w..].fill(0);
                        continue;
                    }
                    for ((d, &x0), &x1) in row[..w].iter_mut().zip(s0).zip(s1) {
                        *d = pair(x0, x1);
                    }
                } else {
                    for (j, d) in row[..w].iter_mut().enumerate() {
                        *d = pair(*r0.add(j * b.cs), *r1.add(j * b.cs));
                    }
                }
            } else {
                for (j, d) in row[..w].iter_mut().enumerate() {
                    *d = pair(*r0.add(j * b.cs), 0.0);
                }
            }
            row[w..].fill(0);
        }
    }
}

/// `d[j] = pair(s0[j], s1[j])` ([`crate::bf16::pair`], bit for bit), 16
/// columns per step: RNE by integer addition, NaN made quiet, zero and
/// denormals to a signed zero, as [`crate::bf16::round`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
pub(crate) unsafe fn pair_rows_avx512(d: &mut [u32], s0: &[f32], s1: &[f32]) {
    let n = d.len();
    assert!(
        s0.len() >= n && s1.len() >= n,
        "pair_rows_avx512: short source"
    );
    let mut j = 0;
    while j + 16 <= n {
        let x0 = _mm512_loadu_si512(s0.as_ptr().add(j).cast());
        let x1 = _mm512_loadu_si512(s1.as_ptr().add(j).cast());
        let w = _mm512_or_si512(round16(x0), _mm512_slli_epi32::<16>(round16(x1)));
        _mm512_storeu_si512(d.as_mut_ptr().add(j).cast(), w);
        j += 16;
    }
    if j < n {
        // The tail (a 12-row panel, a 12-column B panel): masked lanes.
        let m = ((1u32 << (n - j)) - 1) as __mmask16;
        let x0 = _mm512_maskz_loadu_epi32(m, s0.as_ptr().add(j).cast());
        let x1 = _mm512_maskz_loadu_epi32(m, s1.as_ptr().add(j).cast());
        let w = _mm512_or_si512(round16(x0), _mm512_slli_epi32::<16>(round16(x1)));
        _mm512_mask_storeu_epi32(d.as_mut_ptr().add(j).cast(), m, w);
    }
}

/// `d[q] = pair(x[2q], x[2q+1])` for `q < 16` (32 contiguous values).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[cfg(test)]
unsafe fn pairs_of_row_avx512(d: &mut [u32; 16], x: *const f32) {
    _mm512_storeu_si512(d.as_mut_ptr().cast(), pairs16(x));
}

/// Lane `q` = `pair(x[2q], x[2q+1])` for `q < 16` (32 contiguous values).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn pairs16(x: *const f32) -> __m512i {
    // Rounded values in the low 16 bits of each 32-bit lane; two lanes
    // (one 64-bit lane) per pair: word = lo | hi << 16.
    let pack = |v: __m512i| -> __m256i {
        let lo = _mm512_and_si512(v, _mm512_set1_epi64(0xffff));
        let hi = _mm512_and_si512(_mm512_srli_epi64::<16>(v), _mm512_set1_epi64(0xffff_0000));
        _mm512_cvtepi64_epi32(_mm512_or_si512(lo, hi))
    };
    let r0 = pack(round16(_mm512_loadu_si512(x.cast())));
    let r1 = pack(round16(_mm512_loadu_si512(x.add(16).cast())));
    _mm512_inserti64x4::<1>(_mm512_castsi256_si512(r0), r1)
}

/// `r[q]` lane `j` ← `r[j]` lane `q`: a 16 × 16 transpose of 32-bit lanes
/// (pairs of rows, then 64-bit pairs, inside 128-bit blocks; then a 4 × 4
/// transpose of the blocks).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn transpose16(r: &mut [__m512i; 16]) {
    let mut t = [_mm512_setzero_si512(); 16];
    for i in 0..8 {
        t[2 * i] = _mm512_unpacklo_epi32(r[2 * i], r[2 * i + 1]);
        t[2 * i + 1] = _mm512_unpackhi_epi32(r[2 * i], r[2 * i + 1]);
    }
    // u[4i + s], block L: lane q = 4L + s of rows 4i..4i + 4.
    let mut u = [_mm512_setzero_si512(); 16];
    for i in 0..4 {
        u[4 * i] = _mm512_unpacklo_epi64(t[4 * i], t[4 * i + 2]);
        u[4 * i + 1] = _mm512_unpackhi_epi64(t[4 * i], t[4 * i + 2]);
        u[4 * i + 2] = _mm512_unpacklo_epi64(t[4 * i + 1], t[4 * i + 3]);
        u[4 * i + 3] = _mm512_unpackhi_epi64(t[4 * i + 1], t[4 * i + 3]);
    }
    // Output 4L + s: block L of u[s], u[4 + s], u[8 + s], u[12 + s].
    for s in 0..4 {
        let v0 = _mm512_shuffle_i32x4::<0x88>(u[s], u[4 + s]);
        let v1 = _mm512_shuffle_i32x4::<0xdd>(u[s], u[4 + s]);
        let v2 = _mm512_shuffle_i32x4::<0x88>(u[8 + s], u[12 + s]);
        let v3 = _mm512_shuffle_i32x4::<0xdd>(u[8 + s], u[12 + s]);
        r[s] = _mm512_shuffle_i32x4::<0x88>(v0, v2);
        r[4 + s] = _mm512_shuffle_i32x4::<0x88>(v1, v3);
        r[8 + s] = _mm512_shuffle_i32x4::<0xdd>(v0, v2);
        r[12 + s] = _mm512_shuffle_i32x4::<0xdd>(v1, v3);
    }
}

/// `dst[q·ld + j] = pair(src[j·ss + 2q], src[j·ss + 2q + 1])` for
/// `q < 16`, `j < rows ≤ 16`: 16 k-pairs of `rows` k-contiguous lines,
/// rounded ([`crate::bf16::pair`]'s bits) and transposed in registers.
/// Stores of fewer than 16 lanes are masked.
///
/// # Safety
/// `src + j·ss + 0..32` readable for `j < rows`; `dst + q·ld + 0..rows`
/// writable for `q < 16`; AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn pairs_transposed(dst: *mut u32, ld: usize, src: *const f32, ss: usize, rows: usize) {
    let mut r = [_mm512_setzero_si512(); 16];
    for (j, v) in r.iter_mut().enumerate().take(rows) {
        *v = pairs16(src.add(j * ss));
    }
    transpose16(&mut r);
    if rows == 16 {
        for (q, v) in r.iter().enumerate() {
            _mm512_storeu_si512(dst.add(q * ld).cast(), *v);
        }
    } else {
        let m = ((1u32 << rows) - 1) as __mmask16;
        for (q, v) in r.iter().enumerate() {
            _mm512_mask_storeu_epi32(dst.add(q * ld).cast(), m, *v);
        }
    }
}

/// [`crate::bf16::round`] of 16 f32 (as bits), in the low 16 bits of each lane.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn round16(x: __m512i) -> __m512i {
    {
        let one = _mm512_set1_epi32(1);
        let lsb = _mm512_and_si512(_mm512_srli_epi32::<16>(x), one);
        let rounded = _mm512_srli_epi32::<16>(_mm512_add_epi32(
            x,
            _mm512_add_epi32(_mm512_set1_epi32(0x7fff), lsb),
        ));
        let top = _mm512_srli_epi32::<16>(x);
        let absx = _mm512_and_si512(x, _mm512_set1_epi32(0x7fff_ffff));
        let nan = _mm512_cmpgt_epi32_mask(absx, _mm512_set1_epi32(0x7f80_0000));
        let r = _mm512_mask_mov_epi32(
            rounded,
            nan,
            _mm512_or_si512(top, _mm512_set1_epi32(0x0040)),
        );
        let zero = _mm512_testn_epi32_mask(x, _mm512_set1_epi32(0x7f80_0000));
        _mm512_mask_mov_epi32(r, zero, _mm512_and_si512(top, _mm512_set1_epi32(0x8000)))
    }
}

/// [`pack_a`] for a bf16 kernel: `mr`-tall panels of k-pairs, each
/// `⌈kc/2⌉ × h` words (a panel's column of pairs contiguous).
#[allow(clippy::too_many_arguments)]
unsafe fn pack_a_bf16(
    dst: &mut [u32],
    a: Strided,
    mr: usize,
    i0: usize,
    mc: usize,
    p0: usize,
    kc: usize,
    simd: bool,
) {
    use crate::bf16::pair;
    let kp = kc.div_ceil(2);
    // As in `pack_b_bf16`: the AVX-512 rounding gives `pair`'s bits.
    #[cfg(not(target_arch = "x86_64"))]
    let _ = simd;
    let mut off = 0;
    for ip in (0..mc).step_by(mr) {
        let h = (mc - ip).min(mr);
        let panel = &mut dst[off..off + kp * h];
        let base = a.ptr.add((i0 + ip) * a.rs + p0 * a.cs);
        if a.cs == 1 {
            // k contiguous: 16 pairs of the panel's h rows at a time,
            // rounded and transposed in registers, then the rest row by row.
            let mut q0 = 0;
            #[cfg(target_arch = "x86_64")]
            if simd {
                while 2 * q0 + 32 <= kc {
                    pairs_transposed(panel.as_mut_ptr().add(q0 * h), h, base.add(2 * q0), a.rs, h);
                    q0 += 16;
                }
            }
            for r in 0..h {
                let row = base.add(r * a.rs);
                for q in q0..kp {
                    let x1 = if 2 * q + 1 < kc {
                        *row.add(2 * q + 1)
                    } else {
                        0.0
                    };
                    *panel.get_unchecked_mut(q * h + r) = pair(*row.add(2 * q), x1);
                }
            }
        } else {
            for q in 0..kp {
                let c0 = base.add(2 * q * a.cs);
                let odd = 2 * q + 1 < kc;
                #[cfg(target_arch = "x86_64")]
                if simd && odd && a.rs == 1 {
                    let (s0, s1) = (
                        std::slice::from_raw_parts(c0, h),
                        std::slice::from_raw_parts(c0.add(a.cs), h),
                    );
                    pair_rows_avx512(&mut panel[q * h..q * h + h], s0, s1);
                    continue;
                }
                for r in 0..h {
                    let x1 = if odd { *c0.add(r * a.rs + a.cs) } else { 0.0 };
                    *panel.get_unchecked_mut(q * h + r) = pair(*c0.add(r * a.rs), x1);
                }
            }
        }
        off += kp * h;
    }
}

/// [`block`] for a bf16 kernel (`kc` values, `⌈kc/2⌉` pairs).
#[allow(clippy::too_many_arguments)]
unsafe fn block_bf16(
    g: Geom,
    ap: &[u32],
    bp: &[u32],
    mc: usize,
    nc: usize,
    kc: usize,
    alpha: f32,
    c: *mut f32,
    ldc: usize,
    add: bool,
) {
    let kp = kc.div_ceil(2);
    let mut off = 0;
    for ip in (0..mc).step_by(g.mr) {
        let h = (mc - ip).min(g.mr);
        let apanel = ap.as_ptr().add(off);
        for jp in (0..nc).step_by(g.nr) {
            let w = (nc - jp).min(g.nr);
            let bpanel = bp.as_ptr().add(jp * kp);
            let cp = c.add(ip * ldc + jp);
            macro_rules! go {
                ($($r:literal)*) => {
                    match (g.isa, h, jp == 0) {
                        #[cfg(target_arch = "x86_64")]
                        $((Isa::Avx512Bf16, $r, true) => kernel_bf16::<$r, true>(kp, apanel, bpanel, cp, ldc, alpha, add, w),)*
                        #[cfg(target_arch = "x86_64")]
                        $((Isa::Avx512Bf16, $r, false) => kernel_bf16::<$r, false>(kp, apanel, bpanel, cp, ldc, alpha, add, w),)*
                        $((Isa::Bf16Portable, $r, _) => kernel_bf16_portable::<$r>(kp, apanel, bpanel, cp, ldc, alpha, add, w),)*
                        _ => unreachable!("sgemm bf16 tile of {h} rows ({:?})", g.isa),
                    }
                };
            }
            go!(1 2 3 4 5 6 7 8 9 10 11 12);
        }
        off += kp * h;
    }
}

/// The AVX512-BF16 register tile: `C[0..R, 0..w] (+)= alpha · Apanel ·
/// Bpanel` over `kp` k-pairs, one `vdpbf16ps` per 16 columns and pair.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16")]
#[allow(clippy::too_many_arguments)]
unsafe fn kernel_bf16<const R: usize, const PFA: bool>(
    kp: usize,
    ap: *const u32,
    bp: *const u32,
    c: *mut f32,
    ldc: usize,
    alpha: f32,
    add: bool,
    w: usize,
) {
    let mut lo = [_mm512_setzero_ps(); R];
    let mut hi = [_mm512_setzero_ps(); R];
    let mut a = ap;
    let mut b = bp;
    for _ in 0..kp {
        // SAFETY (transmutes): __m512i and __m512bh are both 64 bytes of lanes.
        let b0: __m512bh = std::mem::transmute(_mm512_loadu_si512(b.cast()));
        let b1: __m512bh = std::mem::transmute(_mm512_loadu_si512(b.add(16).cast()));
        _mm_prefetch::<_MM_HINT_T0>(b.add(PF * 32) as *const i8);
        _mm_prefetch::<_MM_HINT_T0>(b.add(PF * 32 + 16) as *const i8);
        if PFA {
            _mm_prefetch::<_MM_HINT_T0>(a.add(PF_A * R) as *const i8);
        }
        for r in 0..R {
            let x: __m512bh = std::mem::transmute(_mm512_set1_epi32(*a.add(r) as i32));
            lo[r] = _mm512_dpbf16_ps(lo[r], x, b0);
            hi[r] = _mm512_dpbf16_ps(hi[r], x, b1);
        }
        a = a.add(R);
        b = b.add(32);
    }
    store_tile::<R>(c, ldc, alpha, add, w, &lo, &hi);
}

/// The portable bf16 register tile (32-wide B panels): [`kernel_bf16`]'s
/// arithmetic, lane by lane ([`crate::bf16::dot2`], then `acc·alpha + C`
/// as one FMA), so its result is the hardware's bit for bit.
#[allow(clippy::too_many_arguments)]
unsafe fn kernel_bf16_portable<const R: usize>(
    kp: usize,
    ap: *const u32,
    bp: *const u32,
    c: *mut f32,
    ldc: usize,
    alpha: f32,
    add: bool,
    w: usize,
) {
    const NR: usize = 32;
    let mut acc = [[0.0f32; NR]; R];
    let a = std::slice::from_raw_parts(ap, kp * R);
    let b = std::slice::from_raw_parts(bp, kp * NR);
    for (ar, br) in a.chunks_exact(R).zip(b.chunks_exact(NR)) {
        for (acc_r, &x) in acc.iter_mut().zip(ar) {
            for (s, &y) in acc_r.iter_mut().zip(br) {
                *s = crate::bf16::dot2(*s, x, y);
            }
        }
    }
    for (r, acc_r) in acc.iter().enumerate() {
        let row = std::slice::from_raw_parts_mut(c.add(r * ldc), w);
        for (d, &s) in row.iter_mut().zip(acc_r) {
            *d = if add { s.mul_add(alpha, *d) } else { s * alpha };
        }
    }
}

/// All register tiles of one packed `mc × nc` block.
#[allow(clippy::too_many_arguments)]
unsafe fn block(
    g: Geom,
    ap: &[f32],
    bp: &[f32],
    mc: usize,
    nc: usize,
    kc: usize,
    alpha: f32,
    c: *mut f32,
    ldc: usize,
    add: bool,
) {
    let mut off = 0;
    for ip in (0..mc).step_by(g.mr) {
        let h = (mc - ip).min(g.mr);
        let apanel = ap.as_ptr().add(off);
        for jp in (0..nc).step_by(g.nr) {
            let w = (nc - jp).min(g.nr);
            let bpanel = bp.as_ptr().add(jp * kc);
            tile(
                g.isa,
                h,
                jp == 0,
                kc,
                apanel,
                bpanel,
                c.add(ip * ldc + jp),
                ldc,
                alpha,
                add,
                w,
            );
        }
        off += kc * h;
    }
}

/// One register tile of `h ≤ MR` rows. Without x86-64 there is no kernel:
/// [`available`] is false there, so the products go to faer and this is
/// never reached.
#[allow(clippy::too_many_arguments)]
unsafe fn tile(
    isa: Isa,
    h: usize,
    first: bool,
    kc: usize,
    ap: *const f32,
    bp: *const f32,
    c: *mut f32,
    ldc: usize,
    alpha: f32,
    add: bool,
    w: usize,
) {
    #[cfg(target_arch = "x86_64")]
    {
        macro_rules! go {
            ($kernel:ident: $($r:literal)*) => {
                match (h, first) {
                    $(($r, true) => $kernel::<$r, true>(kc, ap, bp, c, ldc, alpha, add, w),)*
                    $(($r, false) => $kernel::<$r, false>(kc, ap, bp, c, ldc, alpha, add, w),)*
                    _ => unreachable!("sgemm tile of {h} rows ({isa:?})"),
                }
            };
        }
        match isa {
            Isa::Avx512 => go!(kernel: 1 2 3 4 5 6 7 8 9 10 11 12),
            Isa::Avx2 => go!(kernel_avx2: 1 2 3 4 5 6),
            Isa::Avx512Bf16 | Isa::Bf16Portable => {
                unreachable!("sgemm::tile: {isa:?} tiles run in tile_bf16")
            }
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (isa, h, first, kc, ap, bp, c, ldc, alpha, add, w);
        unreachable!("sgemm::tile without x86-64: sgemm::available() is false here");
    }
}

/// The end of an AVX-512 register tile (fp32 and bf16 kernels): row r's
/// columns 0..16 in `lo[r]`, 16..32 in `hi[r]`, written as `C[r, 0..w] =
/// alpha · acc`, or `C += alpha · acc` with `add`, masked to `w` ≤ 32 columns.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn store_tile<const R: usize>(
    c: *mut f32,
    ldc: usize,
    alpha: f32,
    add: bool,
    w: usize,
    lo: &[__m512; R],
    hi: &[__m512; R],
) {
    let va = _mm512_set1_ps(alpha);
    let m0: __mmask16 = if w >= 16 {
        0xffff
    } else {
        (1u32 << w) as u16 - 1
    };
    let m1: __mmask16 = if w >= 32 {
        0xffff
    } else if w <= 16 {
        0
    } else {
        (1u32 << (w - 16)) as u16 - 1
    };
    for r in 0..R {
        let row = c.add(r * ldc);
        let (x0, x1) = if add {
            (
                _mm512_fmadd_ps(lo[r], va, _mm512_maskz_loadu_ps(m0, row)),
                _mm512_fmadd_ps(hi[r], va, _mm512_maskz_loadu_ps(m1, row.add(16))),
            )
        } else {
            (_mm512_mul_ps(lo[r], va), _mm512_mul_ps(hi[r], va))
        };
        _mm512_mask_storeu_ps(row, m0, x0);
        _mm512_mask_storeu_ps(row.add(16), m1, x1);
    }
}

/// The AVX-512 register tile: `C[0..R, 0..w] (+)= alpha · Apanel · Bpanel`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
unsafe fn kernel<const R: usize, const PFA: bool>(
    kc: usize,
    ap: *const f32,
    bp: *const f32,
    c: *mut f32,
    ldc: usize,
    alpha: f32,
    add: bool,
    w: usize,
) {
    let mut lo = [_mm512_setzero_ps(); R];
    let mut hi = [_mm512_setzero_ps(); R];
    let mut a = ap;
    let mut b = bp;
    for _ in 0..kc {
        let b0 = _mm512_loadu_ps(b);
        let b1 = _mm512_loadu_ps(b.add(16));
        _mm_prefetch::<_MM_HINT_T0>(b.add(PF * 32) as *const i8);
        _mm_prefetch::<_MM_HINT_T0>(b.add(PF * 32 + 16) as *const i8);
        if PFA {
            _mm_prefetch::<_MM_HINT_T0>(a.add(PF_A * R) as *const i8);
        }
        for r in 0..R {
            let x = _mm512_set1_ps(*a.add(r));
            lo[r] = _mm512_fmadd_ps(x, b0, lo[r]);
            hi[r] = _mm512_fmadd_ps(x, b1, hi[r]);
        }
        a = a.add(R);
        b = b.add(32);
    }
    store_tile::<R>(c, ldc, alpha, add, w, &lo, &hi);
}

/// The AVX2 register tile: `C[0..R, 0..w] (+)= alpha · Apanel · Bpanel`
/// (`R ≤ 6`, `w ≤ 16`; B panels 16 wide).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn kernel_avx2<const R: usize, const PFA: bool>(
    kc: usize,
    ap: *const f32,
    bp: *const f32,
    c: *mut f32,
    ldc: usize,
    alpha: f32,
    add: bool,
    w: usize,
) {
    let mut lo = [_mm256_setzero_ps(); R];
    let mut hi = [_mm256_setzero_ps(); R];
    let mut a = ap;
    let mut b = bp;
    for _ in 0..kc {
        let b0 = _mm256_loadu_ps(b);
        let b1 = _mm256_loadu_ps(b.add(8));
        _mm_prefetch::<_MM_HINT_T0>(b.add(PF * 16) as *const i8);
        if PFA {
            _mm_prefetch::<_MM_HINT_T0>(a.add(PF_A * R) as *const i8);
        }
        for r in 0..R {
            let x = _mm256_broadcast_ss(&*a.add(r));
            lo[r] = _mm256_fmadd_ps(x, b0, lo[r]);
            hi[r] = _mm256_fmadd_ps(x, b1, hi[r]);
        }
        a = a.add(R);
        b = b.add(16);
    }
    let va = _mm256_set1_ps(alpha);
    // Full tiles load and store plainly. A column tail uses lanes j < w of
    // the two vectors: loaded masked, stored as 4-, 2- and 1-lane plain
    // stores (`lanes::store_lanes`; a masked store costs tens of cycles on
    // AMD Zen 3, and conv1's [32, 108] weight gradient ends every row tile
    // on a 12-column tail).
    let full = w == 16;
    let (n0, n1) = (w.min(8), w.saturating_sub(8));
    for r in 0..R {
        let (p0, p1) = (c.add(r * ldc), c.add(r * ldc + 8));
        let (x0, x1) = if add {
            let (c0, c1) = if full {
                (_mm256_loadu_ps(p0), _mm256_loadu_ps(p1))
            } else {
                (load_lanes(p0, n0), load_lanes(p1, n1))
            };
            (
                _mm256_fmadd_ps(lo[r], va, c0),
                _mm256_fmadd_ps(hi[r], va, c1),
            )
        } else {
            (_mm256_mul_ps(lo[r], va), _mm256_mul_ps(hi[r], va))
        };
        if full {
            _mm256_storeu_ps(p0, x0);
            _mm256_storeu_ps(p1, x1);
        } else {
            store_lanes(p0, x0, n0);
            store_lanes(p1, x1, n1);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// Our kernels this CPU executes, each named on stderr (shown with
    /// `--nocapture`) so a log says what was covered.
    fn isas_here(test: &str) -> Vec<Isa> {
        let cpu = &crate::policy::KernelPolicy::current().cpu;
        let isas: Vec<Isa> = crate::policy::Kernels::gemm_variants(cpu)
            .into_iter()
            .filter_map(|g| g.isa())
            .collect();
        eprintln!("{test}: sgemm kernels run on this CPU: {isas:?}");
        isas
    }

    #[test]
    fn repack_matches_fresh_packing_on_any_thread_count() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        for isa in isas_here("repack_matches_fresh_packing") {
            // One buffer reused across shapes, larger then smaller, so stale
            // contents from an earlier packing would show.
            let mut pa = PackedA::for_isa(isa);
            for &(m, k) in &[(300, 700), (37, 1030), (12, 5), (1, 1)] {
                let a: Vec<f32> = (0..m * k).map(|_| rng.random_range(-1.0..1.0)).collect();
                for row_major in [true, false] {
                    let mut fresh = PackedA::for_isa(isa);
                    fresh.repack(&a, m, k, row_major, 1);
                    assert_eq!(fresh.isa(), Some(isa));
                    for threads in [1, 2, 3] {
                        pa.repack(&a, m, k, row_major, threads);
                        assert_eq!(pa.shape(), (m, k));
                        assert!(
                            pa.data[..m * k] == fresh.data[..m * k],
                            "{isa:?} [{m}, {k}] row_major={row_major} threads={threads}: packing differs"
                        );
                    }
                }
            }
        }
    }

    /// The bf16 kernels this CPU executes (hardware first), named on stderr.
    fn bf16_isas_here(test: &str) -> Vec<Isa> {
        let isas: Vec<Isa> = [Isa::Avx512Bf16, Isa::Bf16Portable]
            .into_iter()
            .filter(|&i| cpu_runs_isa(i))
            .collect();
        eprintln!("{test}: bf16 kernels run on this CPU: {isas:?}");
        isas
    }

    /// `C = 0.5 + 2·op(A)·op(B)` into a `ldc = n + 3` buffer on `isa`.
    #[allow(clippy::too_many_arguments)]
    fn run(
        isa: Isa,
        a: &[f32],
        ta: bool,
        b: &[f32],
        tb: bool,
        (m, k, n): (usize, usize, usize),
        threads: usize,
        packed_once: bool,
    ) -> Vec<f32> {
        let (ars, acs) = if ta { (1, m) } else { (k, 1) };
        let (brs, bcs) = if tb { (1, k) } else { (n, 1) };
        let sa = Strided {
            ptr: a.as_ptr(),
            rs: ars,
            cs: acs,
        };
        let sb = Strided {
            ptr: b.as_ptr(),
            rs: brs,
            cs: bcs,
        };
        let ldc = n + 3;
        let mut c = vec![0.5f32; m * ldc];
        unsafe {
            if packed_once {
                let mut pa = PackedA::for_isa(isa);
                pa.pack_par(sa, m, k, threads);
                sgemm_packed(&pa, n, 2.0, sb, c.as_mut_ptr(), ldc, true, threads);
            } else {
                sgemm_isa(
                    isa,
                    m,
                    n,
                    k,
                    2.0,
                    sa,
                    sb,
                    c.as_mut_ptr(),
                    ldc,
                    true,
                    threads,
                );
            }
        }
        c
    }

    /// The bf16 GEMM against an f64 reference. With `u = 2^-8` (bf16) and
    /// `e = 2^-24` (f32), `â = a(1+δ)`, `|δ| ≤ u`, so each product is off by
    /// at most `(2u + u²)|a||b|`, and the f32 sums (exact products, `k`
    /// additions, then `alpha·s + C` as one FMA) add at most `(k+1)·e` of
    /// `Σ|â||b̂|` plus `e·|C|`:
    ///
    /// ```text
    /// |C − C_ref| ≤ |alpha|·(2u + u² + (k+1)·e·(1+u)²)·Σ|a||b| + e·|C_ref|
    /// ```
    ///
    /// i.e. `c·2^-8·Σ|a||b|` with `c = 2 + u + (k+1)(1+u)²·2^-16`, ≈ 2.02 at
    /// k = 1030. The second check is sharper: against the f64 product of the
    /// bf16-rounded operands only the f32 accumulation term remains, which
    /// fails if the rounding at packing were not to nearest even (or absent).
    #[test]
    fn bf16_matches_f64_reference_over_tails_strides_and_threads() {
        use crate::bf16::{quantise, UNIT_ROUNDOFF as U};
        const E: f64 = 1.0 / 16_777_216.0;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(13);
        let isas = bf16_isas_here("bf16_matches_f64_reference");
        for &(m, k, n) in &[
            (1, 1, 1),
            (13, 7, 33),
            (25, 300, 70),
            (200, 513, 31),
            (5, 1, 1100),
            (37, 1030, 129),
        ] {
            let a: Vec<f32> = (0..m * k).map(|_| rng.random_range(-1.0..1.0)).collect();
            let b: Vec<f32> = (0..k * n).map(|_| rng.random_range(-1.0..1.0)).collect();
            let (qa, qb): (Vec<f32>, Vec<f32>) = (
                a.iter().map(|&x| quantise(x)).collect(),
                b.iter().map(|&x| quantise(x)).collect(),
            );
            for ta in [false, true] {
                for tb in [false, true] {
                    let at = |x: &[f32], i: usize, p: usize| {
                        if ta {
                            x[p * m + i]
                        } else {
                            x[i * k + p]
                        }
                    };
                    let bt = |x: &[f32], p: usize, j: usize| {
                        if tb {
                            x[j * k + p]
                        } else {
                            x[p * n + j]
                        }
                    };
                    let mut first: Option<Vec<f32>> = None;
                    for &isa in &isas {
                        for (threads, once) in [(1, false), (2, false), (3, true)] {
                            let c = run(isa, &a, ta, &b, tb, (m, k, n), threads, once);
                            for i in 0..m {
                                for j in 0..n {
                                    let (mut s, mut sq, mut abs) = (0.0f64, 0.0f64, 0.0f64);
                                    for p in 0..k {
                                        let (x, y) = (at(&a, i, p) as f64, bt(&b, p, j) as f64);
                                        s += x * y;
                                        sq += at(&qa, i, p) as f64 * bt(&qb, p, j) as f64;
                                        abs += (x * y).abs();
                                    }
                                    let (want, wantq) = (0.5 + 2.0 * s, 0.5 + 2.0 * sq);
                                    let g = c[i * (n + 3) + j] as f64;
                                    let bound = 2.0
                                        * (2.0 * U
                                            + U * U
                                            + (k + 1) as f64 * E * (1.0 + U).powi(2))
                                        * abs
                                        + E * want.abs();
                                    assert!(
                                        (g - want).abs() <= bound,
                                        "{isa:?} {m}x{k}x{n} ta={ta} tb={tb} t={threads} ({i},{j}): {g} vs {want} (bound {bound:e})"
                                    );
                                    let boundq = 2.0 * (k + 1) as f64 * E * (1.0 + U).powi(2) * abs
                                        + E * wantq.abs();
                                    assert!(
                                        (g - wantq).abs() <= boundq,
                                        "{isa:?} {m}x{k}x{n} ta={ta} tb={tb} ({i},{j}): {g} vs {wantq} on the rounded operands (bound {boundq:e})"
                                    );
                                }
                                for j in n..n + 3 {
                                    assert_eq!(c[i * (n + 3) + j], 0.5, "wrote past column {n}");
                                }
                            }
                            // Same bits whatever the thread count, the packing
                            // path, and the kernel (hardware vs portable).
                            match &first {
                                None => first = Some(c),
                                Some(f) => assert!(
                                    f.iter().zip(&c).all(|(x, y)| x.to_bits() == y.to_bits()),
                                    "{isa:?} {m}x{k}x{n} ta={ta} tb={tb} t={threads}: bits differ from {:?} t=1",
                                    isas[0]
                                ),
                            }
                        }
                    }
                }
            }
        }
    }

    /// The AVX-512 packing rounds exactly as `bf16::pair`: random bit
    /// patterns (every exponent, NaNs, infinities, denormals, ties).
    #[test]
    fn avx512_pair_rounding_equals_the_scalar_one() {
        if !cpu_runs_isa(Isa::Avx512) {
            eprintln!("avx512_pair_rounding: no AVX-512F, skipped");
            return;
        }
        #[cfg(target_arch = "x86_64")]
        {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(19);
            let bits = |r: &mut rand_chacha::ChaCha8Rng| -> f32 {
                let b: u32 = r.random();
                f32::from_bits(match r.random_range(0..4) {
                    0 => b & 0xffff_8000 | 0x8000, // ties
                    1 => b & 0x807f_ffff,          // zero / denormal
                    2 => b | 0x7f80_0000,          // inf / NaN
                    _ => b,
                })
            };
            for n in [0, 1, 15, 16, 17, 33, 1000] {
                let s0: Vec<f32> = (0..n).map(|_| bits(&mut rng)).collect();
                let s1: Vec<f32> = (0..n).map(|_| bits(&mut rng)).collect();
                let mut d = vec![0u32; n];
                unsafe { pair_rows_avx512(&mut d, &s0, &s1) };
                for j in 0..n {
                    assert_eq!(
                        d[j],
                        crate::bf16::pair(s0[j], s1[j]),
                        "{:#x} {:#x}",
                        s0[j].to_bits(),
                        s1[j].to_bits()
                    );
                }
                if n >= 32 {
                    let mut w = [0u32; 16];
                    unsafe { pairs_of_row_avx512(&mut w, s0.as_ptr()) };
                    for q in 0..16 {
                        assert_eq!(
                            w[q],
                            crate::bf16::pair(s0[2 * q], s0[2 * q + 1]),
                            "pair {q}"
                        );
                    }
                }
            }
        }
    }

    /// The AVX-512 bf16 packing (rounding, and the in-register transpose of
    /// k-contiguous operands) writes the scalar packing's words, on both
    /// operands, both layouts, every tail of rows, columns and pairs.
    #[test]
    fn bf16_simd_packing_equals_the_scalar_packing() {
        if !simd_packing() {
            eprintln!("bf16_simd_packing: no AVX-512F, skipped");
            return;
        }
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(23);
        let g = Geom::BF16_AVX512;
        for &(rows, kc, cols) in &[
            (12, 64, 32),
            (13, 65, 47),
            (5, 31, 16),
            (30, 100, 95),
            (1, 33, 1),
            (24, 512, 64),
        ] {
            // Enough for every stride pair below (at most (m + 5)·(kc + 5)).
            let x: Vec<f32> = (0..(rows.max(cols) + 5) * (kc + 5))
                .map(|_| rng.random_range(-4.0..4.0))
                .collect();
            for (rs, cs) in [(kc + 3, 1), (1, rows + 5)] {
                // A[rows, kc] at stride (rs, cs).
                let a = Strided {
                    ptr: x.as_ptr(),
                    rs,
                    cs,
                };
                let len = rows * kc.div_ceil(2);
                let (mut v, mut s) = (vec![7u32; len], vec![9u32; len]);
                unsafe {
                    pack_a_bf16(&mut v, a, g.mr, 0, rows, 0, kc, true);
                    pack_a_bf16(&mut s, a, g.mr, 0, rows, 0, kc, false);
                }
                assert_eq!(v, s, "A [{rows}, {kc}] strides ({rs}, {cs})");
            }
            for (rs, cs) in [(cols + 3, 1), (1, kc + 5)] {
                // B[kc, cols] at stride (rs, cs).
                let b = Strided {
                    ptr: x.as_ptr(),
                    rs,
                    cs,
                };
                let len = kc.div_ceil(2) * cols.div_ceil(g.nr) * g.nr;
                let (mut v, mut s) = (vec![7u32; len], vec![9u32; len]);
                unsafe {
                    pack_b_bf16(&mut v, b, g.nr, 0, kc, 0, cols, true);
                    pack_b_bf16(&mut s, b, g.nr, 0, kc, 0, cols, false);
                }
                assert_eq!(v, s, "B [{kc}, {cols}] strides ({rs}, {cs})");
            }
        }
    }

    /// A bf16 packing reused across shapes (larger, then smaller) gives the
    /// same product as a fresh one: no stale words from an earlier packing.
    #[test]
    fn bf16_repack_reuses_the_buffer_without_stale_words() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(17);
        let isa = bf16_isas_here("bf16_repack")[0];
        let mut pa = PackedA::for_isa(isa);
        for &(m, k, n) in &[(40, 1100, 50), (13, 5, 33), (3, 2, 7)] {
            let a: Vec<f32> = (0..m * k).map(|_| rng.random_range(-1.0..1.0)).collect();
            let b: Vec<f32> = (0..k * n).map(|_| rng.random_range(-1.0..1.0)).collect();
            pa.repack(&a, m, k, true, 2);
            assert_eq!(pa.isa(), Some(isa));
            let mut c = vec![0.0f32; m * n];
            unsafe {
                sgemm_packed(
                    &pa,
                    n,
                    1.0,
                    Strided {
                        ptr: b.as_ptr(),
                        rs: n,
                        cs: 1,
                    },
                    c.as_mut_ptr(),
                    n,
                    false,
                    1,
                );
            }
            let fresh = {
                let mut c = vec![0.0f32; m * n];
                unsafe {
                    sgemm_isa(
                        isa,
                        m,
                        n,
                        k,
                        1.0,
                        Strided {
                            ptr: a.as_ptr(),
                            rs: k,
                            cs: 1,
                        },
                        Strided {
                            ptr: b.as_ptr(),
                            rs: n,
                            cs: 1,
                        },
                        c.as_mut_ptr(),
                        n,
                        false,
                        1,
                    );
                }
                c
            };
            assert_eq!(c, fresh, "{isa:?} [{m}, {k}] x [{k}, {n}]");
        }
    }

    #[test]
    fn matches_naive_over_tails_strides_and_threads() {
        for isa in isas_here("matches_naive_over_tails_strides_and_threads") {
            matches_naive_on(isa);
        }
    }

    fn matches_naive_on(isa: Isa) {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        for &(m, k, n) in &[
            (1, 1, 1),
            (13, 7, 33),
            (25, 300, 70),
            (200, 513, 31),
            (5, 1, 4100),
            (37, 260, 129),
        ] {
            let a: Vec<f32> = (0..m * k).map(|_| rng.random_range(-1.0..1.0)).collect();
            let b: Vec<f32> = (0..k * n).map(|_| rng.random_range(-1.0..1.0)).collect();
            for ta in [false, true] {
                for tb in [false, true] {
                    let (ars, acs) = if ta { (1, m) } else { (k, 1) };
                    let (brs, bcs) = if tb { (1, k) } else { (n, 1) };
                    let want = crate::matmul::matmul_naive(&a, ta, &b, tb, m, k, n);
                    let mut first: Option<Vec<f32>> = None;
                    for threads in [1, 2, 3] {
                        let ldc = n + 3;
                        let mut c = vec![0.5f32; m * ldc];
                        unsafe {
                            sgemm_isa(
                                isa,
                                m,
                                n,
                                k,
                                2.0,
                                Strided {
                                    ptr: a.as_ptr(),
                                    rs: ars,
                                    cs: acs,
                                },
                                Strided {
                                    ptr: b.as_ptr(),
                                    rs: brs,
                                    cs: bcs,
                                },
                                c.as_mut_ptr(),
                                ldc,
                                true,
                                threads,
                            );
                        }
                        for i in 0..m {
                            for j in 0..n {
                                let w = 0.5 + 2.0 * want[i * n + j] as f64;
                                let g = c[i * ldc + j] as f64;
                                assert!(
                                    (g - w).abs() < 1e-4 * (k as f64).sqrt() + 1e-5,
                                    "{isa:?} {m}x{k}x{n} ta={ta} tb={tb} t={threads} ({i},{j}): {g} vs {w}"
                                );
                            }
                            for j in n..ldc {
                                assert_eq!(c[i * ldc + j], 0.5, "wrote past column {n}");
                            }
                        }
                        // The same product through a reused, once-packed A.
                        let mut pa = PackedA::for_isa(isa);
                        unsafe {
                            pa.pack(
                                Strided {
                                    ptr: b.as_ptr(),
                                    rs: brs,
                                    cs: bcs,
                                },
                                k.min(3),
                                n.min(5),
                            );
                            pa.pack(
                                Strided {
                                    ptr: a.as_ptr(),
                                    rs: ars,
                                    cs: acs,
                                },
                                m,
                                k,
                            );
                        }
                        let mut c2 = vec![0.5f32; m * ldc];
                        unsafe {
                            sgemm_packed(
                                &pa,
                                n,
                                2.0,
                                Strided {
                                    ptr: b.as_ptr(),
                                    rs: brs,
                                    cs: bcs,
                                },
                                c2.as_mut_ptr(),
                                ldc,
                                true,
                                threads,
                            );
                        }
                        assert_eq!(c, c2, "packed-A path differs");
                        match &first {
                            None => first = Some(c),
                            Some(f) => assert_eq!(f, &c, "result depends on the thread count"),
                        }
                    }
                }
            }
        }
    }
}
