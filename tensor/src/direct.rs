//! Direct (im2col-free) forward of the 3×3, stride-2, pad-1 convolution on
//! AVX-512: the shared encoder's three convolutions (spec §4.2). [`crate::conv`]
//! dispatches here when [`Conv2dGeom::direct`] says so; the backward passes
//! keep im2col.
//!
//! Each input channel is split into its four phase planes (even/odd rows ×
//! even/odd columns) with one zero row on top and one zero column on the
//! left: plane `(c, py, px)` holds `x[c, 2a + py, 2b + px]` at row `a + 1`,
//! column `b + 1`, for `a < ho`, `b < wo`. The output is computed on the
//! same `(ho + 1) × (wo + 1)` grid: output pixel `(oy, ox)` sits at flat
//! position `q = (oy + 1)·wp + ox + 1`, and kernel tap `(c, i, j)` reads its
//! plane at `q + da·wp + db`, with `da, db ∈ {−1, 0}` the tap's shift. So
//! every tap reads one contiguous run of its plane for a whole block of
//! outputs, and a register tile is a GEMM tile whose columns are read in
//! place: 48 flat positions (three 16-lane vectors) × 8 output channels, 24
//! accumulators, per tap three vector loads and eight broadcast weights.
//!
//! The planes of a group of images sit back to back per `(c, phase)`, so the
//! flat positions run on from one image into the next and one run of tiles
//! covers the group. Positions on the grid's zero row and column (and past
//! the last image's last output) are computed and thrown away when the
//! valid outputs are copied out to NCHW: 7 % more multiply-adds at 28×28
//! outputs, 15 % at 14×14, 31 % at 7×7.
//!
//! Every output is summed over the taps in one fixed order, whatever the
//! group, chunk or thread, so results are bit-identical across thread counts
//! (they differ from im2col + GEMM in the last bits: another sum order).
//!
//! Under `precision=bf16` on the AVX512-BF16 kernel the tile multiplies
//! bf16 pairs instead ([`Conv2dGeom::direct_bf16`]): consecutive taps
//! `(2q, 2q + 1)` are rounded and interleaved once per group into one row
//! of k-pair words over the flat positions (an im2col in bf16 on the padded
//! grid, half the bytes of the f32 one), the weights into `[q, o]` pairs,
//! and the tile runs one `vdpbf16ps` per 16 positions, channel and pair, in
//! the bf16 GEMM's blocks of [`crate::sgemm::BF16_KC`]` / 2` pairs. So it
//! gives the bits of im2col + the bf16 GEMM (the sums are the same, in the
//! same order), which is what `precision=bf16-portable` runs (this path is
//! off there: [`Conv2dGeom::direct`]).
//! The kernel policy's `conv=im2col` or `conv=winograd` turns the path off
//! (and `gemm=avx2` or `gemm=faer` under `conv=auto`), for A/B measurements.

use crate::conv::{Conv2dGeom, InputAffine};
use wide::f32x8;

/// Flat output positions per register tile (three 16-lane vectors).
const PX: usize = 48;
/// Output channels per register tile.
pub const OC: usize = 8;
/// Bytes a group's phase planes and staged outputs aim to stay under: about
/// half of a 1 MiB L2, so the tiles read the planes from cache.
const GROUP_BYTES: usize = 448 << 10;

impl Conv2dGeom {
    /// Whether the forward runs here: a 3×3 kernel, stride 2, pad 1, even
    /// input height and width, a multiple of [`OC`] output channels, an
    /// AVX-512 CPU, and kernels that allow it (`Kernels::direct`).
    pub fn direct(&self) -> bool {
        self.is_k3s2p1_even()
            && self.h.is_multiple_of(2)
            && self.o.is_multiple_of(OC)
            && self.o > 0
            && self.kernels.direct
            && match self.kernels.precision {
                crate::policy::Precision::Fp32 => true,
                crate::policy::Precision::Bf16 => self.bf16_grid_pays(),
                crate::policy::Precision::Bf16Portable => false,
            }
            && crate::policy::cpu_runs(crate::policy::Gemm::Avx512)
    }

    /// Under bf16 the direct path runs only where its padded grid adds at
    /// most a fifth to the tile work (`(ho + 1)(wo + 1) ≤ 1.2·ho·wo`: the
    /// encoder's 28×28 and 14×14 outputs, not its 7×7), since its pair rows
    /// cost as much as an im2col: on 64 frames, fastest of 12 rounds on a
    /// busy 2-core Zen 5, ms (fp32 direct / bf16 direct / bf16 im2col):
    /// 28×28 4.19 / 3.86 / 5.04, 14×14 3.02 / 2.64 / 2.84, 7×7 1.15 / 1.02
    /// / 0.78 (`ETHER_BENCH_ITERS=12 cargo bench --bench matmul`).
    fn bf16_grid_pays(&self) -> bool {
        5 * (self.ho + 1) * (self.wo + 1) <= 6 * self.ho * self.wo
    }

    /// Whether the direct forward multiplies bf16 pairs (module doc): the
    /// direct path under `precision=bf16` (the AVX512-BF16 kernel).
    pub fn direct_bf16(&self) -> bool {
        self.direct() && self.kernels.isa() == Some(crate::sgemm::Isa::Avx512Bf16)
    }

    /// k-pairs of the bf16 path: `⌈ck / 2⌉`.
    fn dpairs(&self) -> usize {
        self.ck().div_ceil(2)
    }

    /// Rows and columns of one padded phase plane, and its length.
    fn dgrid(&self) -> (usize, usize, usize) {
        let (hp, wp) = (self.ho + 1, self.wo + 1);
        (hp, wp, hp * wp)
    }

    /// Images whose planes and staged outputs fit [`GROUP_BYTES`] (at least
    /// 1, at most a chunk).
    fn dgroup(&self) -> usize {
        let (_, _, plane) = self.dgrid();
        let per = 4 * plane * (4 * self.c + self.o);
        (GROUP_BYTES / per.max(1)).clamp(1, self.chunk_len().max(1))
    }

    /// First and one-past-last flat position a group of `n` images computes.
    fn dspan(&self, n: usize) -> (usize, usize) {
        let (_, wp, plane) = self.dgrid();
        (wp + 1, (n - 1) * plane + self.ho * wp + self.wo + 1)
    }

    /// Row length of the staged outputs of a whole group (whole tiles).
    fn dstage_row(&self) -> usize {
        let (f0, f1) = self.dspan(self.dgroup());
        (f1 - f0).div_ceil(PX) * PX
    }

    /// Scratch elements of one chunk: the planes (plus one tile of slack
    /// read past the last), the staged outputs and the transposed weights.
    pub(crate) fn direct_scratch(&self) -> usize {
        let (_, _, plane) = self.dgrid();
        let f32_path = 4 * self.c * self.dgroup() * plane
            + PX
            + self.o * self.dstage_row()
            + self.ck() * self.o;
        if self.direct_bf16() {
            // The pair rows and the weight pairs (32-bit words), and a zero
            // row standing for the missing tap of an odd ck.
            f32_path + self.dpairs() * (self.dstage_row() + self.o) + self.dstage_row()
        } else {
            f32_path
        }
    }
}

/// Tap `t` of a 3×3/2 pad-1 kernel along one axis: its phase and its shift
/// on the padded grid (input index `2·o + t − 1`).
fn tap(t: usize) -> (usize, isize) {
    match t {
        0 => (1, -1),
        1 => (0, 0),
        _ => (1, 0),
    }
}

/// The forward of one batch chunk: `out` `[n, o, ho, wo]` (overwritten)
/// from `x` `[n, c, h, w]` (through `pre` if given), `scratch` at least
/// [`Conv2dGeom::direct_scratch`] elements (contents ignored).
pub(crate) fn forward_chunk(
    out: &mut [f32],
    x: &[f32],
    pre: Option<InputAffine<'_>>,
    w: &[f32],
    bias: Option<&[f32]>,
    g: &Conv2dGeom,
    scratch: &mut [f32],
) {
    assert!(
        g.direct() && scratch.len() >= g.direct_scratch(),
        "direct conv: {g:?} with scratch {} (needs the direct path and {})",
        scratch.len(),
        g.direct_scratch()
    );
    let (c, o, ck) = (g.c, g.o, g.ck());
    let blk = g.dgroup() * g.dgrid().2;
    let (planes, rest) = scratch.split_at_mut(4 * c * blk + PX);
    let (staged, rest) = rest.split_at_mut(o * g.dstage_row());
    let (wt, rest) = rest.split_at_mut(ck * o);
    let offs = tap_offsets(g, blk);
    if g.direct_bf16() {
        let mut t = Bf16Tiles::new(w, g, offs, rest);
        for_groups(out, x, pre, bias, g, planes, staged, &mut t);
    } else {
        crate::matmul::transpose(wt, w, o, ck);
        let mut t = F32Tiles { offs, wt, o };
        for_groups(out, x, pre, bias, g, planes, staged, &mut t);
    }
}

/// The tap offsets on the planes of a group of `blk` elements per
/// `(channel, phase)` (module doc), in the im2col row order `k = (c·3 + i)·3 + j`.
fn tap_offsets(g: &Conv2dGeom, blk: usize) -> Vec<isize> {
    let (_, wp, _) = g.dgrid();
    (0..g.ck())
        .map(|k| {
            let (ci, i, j) = (k / 9, k / 3 % 3, k % 3);
            let ((py, da), (px, db)) = (tap(i), tap(j));
            ((ci * 4 + py * 2 + px) * blk) as isize + da * wp as isize + db
        })
        .collect()
}

/// The register tiles of one precision, for [`for_groups`].
trait Tiles {
    /// Once per group, after its planes are filled: whatever the tiles read
    /// besides the planes, for the `len` flat positions from `f0`.
    fn prepare(&mut self, planes: &[f32], f0: usize, len: usize);

    /// The tile of the 48 flat positions `f0 + b·PX..` and output channels
    /// `ob..ob + OC` into `dst + r·ls + 0..PX`.
    ///
    /// # Safety
    /// `ob + OC ≤ o`, `(b + 1)·PX ≤` the `len` of [`Tiles::prepare`] `≤ ls`,
    /// `dst` the staged row `ob` at column `b·PX` (rows `ls` apart), and the
    /// CPU runs the tile (`Conv2dGeom::direct`, `direct_bf16`).
    unsafe fn tile(&self, planes: &[f32], f0: usize, b: usize, ob: usize, dst: *mut f32, ls: usize);
}

/// The f32 tiles: the taps read in place from the planes.
struct F32Tiles<'a> {
    offs: Vec<isize>,
    /// The weights transposed, `[ck, o]`.
    wt: &'a [f32],
    o: usize,
}

impl Tiles for F32Tiles<'_> {
    fn prepare(&mut self, _: &[f32], _: usize, _: usize) {}

    unsafe fn tile(
        &self,
        planes: &[f32],
        f0: usize,
        b: usize,
        ob: usize,
        dst: *mut f32,
        ls: usize,
    ) {
        // SAFETY: the tile reads `planes[f + off + 0..PX]` for every offset
        // `off` (`f = f0 + b·PX`); `f + off ≥ f0 − wp − 1 = 0`, and at most
        // `(4c − 1)·blk + f1 − 1 + PX − 1 < planes.len()` (the planes of
        // `n ≤ gr` images and a tile of slack). It reads `wt[k·o + ob..+OC]`
        // (`ob + OC ≤ o`); the writes are the caller's.
        tile(
            planes.as_ptr().add(f0 + b * PX),
            &self.offs,
            self.wt.as_ptr().add(ob),
            self.o,
            dst,
            ls,
        );
    }
}

/// The bf16 tiles ([`Conv2dGeom::direct_bf16`]): per group the taps
/// `(2q, 2q + 1)` rounded and interleaved into pair rows `[kp, ls]`, the
/// weights into pairs `[kp, o]` once per chunk.
struct Bf16Tiles<'a> {
    offs: Vec<isize>,
    rows: &'a mut [u32],
    wpairs: &'a [u32],
    /// A zero row standing for the missing tap of an odd ck.
    zero: &'a [f32],
    ls: usize,
    kp: usize,
    ck: usize,
    o: usize,
}

impl<'a> Bf16Tiles<'a> {
    /// The weight pairs of `w` `[o, ck]` in `rest` (the scratch after the
    /// f32 path's: pair rows, weight pairs, zero row).
    fn new(w: &[f32], g: &Conv2dGeom, offs: Vec<isize>, rest: &'a mut [f32]) -> Self {
        let (o, ck, kp, ls) = (g.o, g.ck(), g.dpairs(), g.dstage_row());
        let (rows, rest) = rest.split_at_mut(kp * ls);
        let (wpairs, rest) = rest.split_at_mut(kp * o);
        let zero = &mut rest[..ls];
        zero.fill(0.0);
        // SAFETY: f32 and u32 have the same size and alignment; the words
        // are written before they are read.
        let rows: &mut [u32] =
            unsafe { std::slice::from_raw_parts_mut(rows.as_mut_ptr().cast(), rows.len()) };
        let wpairs: &mut [u32] =
            unsafe { std::slice::from_raw_parts_mut(wpairs.as_mut_ptr().cast(), wpairs.len()) };
        for (q, dst) in wpairs.chunks_exact_mut(o).enumerate() {
            for (oi, d) in dst.iter_mut().enumerate() {
                let hi = if 2 * q + 1 < ck {
                    w[oi * ck + 2 * q + 1]
                } else {
                    0.0
                };
                *d = crate::bf16::pair(w[oi * ck + 2 * q], hi);
            }
        }
        Self {
            offs,
            rows,
            wpairs,
            zero,
            ls,
            kp,
            ck,
            o,
        }
    }
}

impl Tiles for Bf16Tiles<'_> {
    fn prepare(&mut self, planes: &[f32], f0: usize, len: usize) {
        // Pair row q: taps 2q and 2q + 1 over the flat positions f0.. (the
        // reads stay inside the planes and their tile of slack, as the f32
        // tile's do).
        let src = |k: usize| -> &[f32] {
            let at = (f0 as isize + self.offs[k]) as usize;
            &planes[at..at + len]
        };
        for (q, row) in self.rows.chunks_exact_mut(self.ls).enumerate() {
            let s1 = if 2 * q + 1 < self.ck {
                src(2 * q + 1)
            } else {
                &self.zero[..len]
            };
            // SAFETY: AVX-512F (`g.direct()`); the lengths are checked inside.
            #[cfg(target_arch = "x86_64")]
            unsafe {
                crate::sgemm::pair_rows_avx512(&mut row[..len], src(2 * q), s1)
            };
            #[cfg(not(target_arch = "x86_64"))]
            let _ = (row, s1);
        }
    }

    unsafe fn tile(&self, _: &[f32], _: usize, b: usize, ob: usize, dst: *mut f32, ls: usize) {
        // SAFETY: the tile reads `rows[q·ls + b·PX..+PX]` (`(b + 1)·PX ≤
        // len ≤ ls`) and `wpairs[q·o + ob..+OC]` for `q < kp`; the writes
        // are the caller's.
        tile_bf16(
            self.rows.as_ptr().add(b * PX),
            self.ls,
            self.kp,
            self.wpairs.as_ptr().add(ob),
            self.o,
            dst,
            ls,
        );
    }
}

/// The chunk loop of [`forward_chunk`], whatever the tiles: per group of
/// images their planes, the tiles over the group's flat positions and
/// output channels into `staged`, and the valid outputs copied out.
#[allow(clippy::too_many_arguments)]
fn for_groups(
    out: &mut [f32],
    x: &[f32],
    pre: Option<InputAffine<'_>>,
    bias: Option<&[f32]>,
    g: &Conv2dGeom,
    planes: &mut [f32],
    staged: &mut [f32],
    tiles: &mut impl Tiles,
) {
    let (c, o, hw) = (g.c, g.o, g.hw_out());
    let (_, _, plane) = g.dgrid();
    let gr = g.dgroup();
    let blk = gr * plane;
    let ls = g.dstage_row();
    // The slack read by the last tile of the last plane.
    planes[4 * c * blk..].fill(0.0);
    let (in_img, out_img) = (c * g.h * g.w, o * hw);
    for (ys, xs) in out.chunks_mut(gr * out_img).zip(x.chunks(gr * in_img)) {
        let n = xs.len() / in_img;
        for (j, xi) in xs.chunks_exact(in_img).enumerate() {
            fill_planes(planes, blk, j * plane, xi, pre, g);
        }
        let (f0, f1) = g.dspan(n);
        let nt = (f1 - f0).div_ceil(PX);
        tiles.prepare(planes, f0, nt * PX);
        for b in 0..nt {
            for ob in (0..o).step_by(OC) {
                // SAFETY: `ob + OC ≤ o` (`o` a multiple of OC), `(b + 1)·PX
                // ≤ nt·PX ≤ ls` (`dstage_row` of the largest group), and
                // the writes `staged[(ob + r)·ls + b·PX..+PX]` for `r < OC`
                // stay inside row `ob + r`; the CPU runs the tiles
                // (`forward_chunk`'s choice).
                unsafe {
                    tiles.tile(
                        planes,
                        f0,
                        b,
                        ob,
                        staged.as_mut_ptr().add(ob * ls + b * PX),
                        ls,
                    );
                }
            }
        }
        copy_out(ys, staged, bias, g, ls, f0);
    }
}

/// The bf16 register tile: `dst[r·lds + 0..PX] = Σ_q dot2(p[q·ls + 0..PX],
/// wt[q·o + r])` for `r < OC`, the pairs in order, in blocks of
/// `BF16_KC / 2` pairs each summed from zero and added to the total (the
/// bf16 GEMM's order, [`crate::sgemm::BF16_KC`]).
///
/// # Safety
/// The reads `p + q·ls + 0..PX` and `wt + q·o + 0..OC` for `q < kp`, and the
/// writes `dst + r·lds + 0..PX`, are in bounds; the CPU has AVX512-BF16.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn tile_bf16(
    p: *const u32,
    ls: usize,
    kp: usize,
    wt: *const u32,
    o: usize,
    dst: *mut f32,
    lds: usize,
) {
    use std::arch::x86_64::*;
    let mut tot = [[_mm512_setzero_ps(); 3]; OC];
    for q0 in (0..kp).step_by(crate::sgemm::BF16_KC / 2) {
        let mut acc = [[_mm512_setzero_ps(); 3]; OC];
        for q in q0..kp.min(q0 + crate::sgemm::BF16_KC / 2) {
            let s = p.add(q * ls);
            // SAFETY (transmutes): __m512i and __m512bh are 64 bytes of lanes.
            let a0: __m512bh = std::mem::transmute(_mm512_loadu_si512(s.cast()));
            let a1: __m512bh = std::mem::transmute(_mm512_loadu_si512(s.add(16).cast()));
            let a2: __m512bh = std::mem::transmute(_mm512_loadu_si512(s.add(32).cast()));
            let wk = wt.add(q * o);
            for (r, acc) in acc.iter_mut().enumerate() {
                let b: __m512bh = std::mem::transmute(_mm512_set1_epi32(*wk.add(r) as i32));
                acc[0] = _mm512_dpbf16_ps(acc[0], b, a0);
                acc[1] = _mm512_dpbf16_ps(acc[1], b, a1);
                acc[2] = _mm512_dpbf16_ps(acc[2], b, a2);
            }
        }
        for (t, a) in tot.iter_mut().zip(&acc) {
            for v in 0..3 {
                // The GEMM's first block is `1·acc` (exact), the next ones
                // `acc·1 + C` in one FMA: the same as this add.
                t[v] = if q0 == 0 {
                    a[v]
                } else {
                    _mm512_add_ps(a[v], t[v])
                };
            }
        }
    }
    store_tile(dst, lds, &tot);
}

/// Without x86-64 there is no AVX-512, so [`Conv2dGeom::direct_bf16`] is
/// false and this is never reached.
#[cfg(not(target_arch = "x86_64"))]
unsafe fn tile_bf16(
    _: *const u32,
    _: usize,
    _: usize,
    _: *const u32,
    _: usize,
    _: *mut f32,
    _: usize,
) {
    unreachable!("direct bf16 conv tile without x86-64");
}

/// The valid outputs of a group from the staged grid into NCHW `ys`
/// (`+ bias`), eight values at a time. A row's last vector may run past the
/// row into outputs written after it (rows go in order), except at the very
/// end of `ys` or of `staged`, where the tail is copied value by value.
fn copy_out(
    ys: &mut [f32],
    staged: &[f32],
    bias: Option<&[f32]>,
    g: &Conv2dGeom,
    ls: usize,
    f0: usize,
) {
    let (_, wp, plane) = g.dgrid();
    let wo = g.wo;
    let whole = wo.div_ceil(8) * 8;
    let mut d = 0;
    for jn in 0..ys.len() / (g.o * g.hw_out()) {
        for oi in 0..g.o {
            let b = bias.map(|b| b[oi]);
            let bv = f32x8::splat(b.unwrap_or(0.0));
            for oy in 0..g.ho {
                let s = oi * ls + jn * plane + (oy + 1) * wp + 1 - f0;
                let n = if d + whole <= ys.len() && s + whole <= staged.len() {
                    whole
                } else {
                    wo / 8 * 8
                };
                for i in (0..n).step_by(8) {
                    let v = <[f32; 8]>::try_from(&staged[s + i..s + i + 8]).expect("8 lanes");
                    let v = if b.is_some() {
                        f32x8::from(v) + bv
                    } else {
                        f32x8::from(v)
                    };
                    ys[d + i..d + i + 8].copy_from_slice(&v.to_array());
                }
                for i in n..wo {
                    ys[d + i] = match b {
                        None => staged[s + i],
                        Some(b) => staged[s + i] + b,
                    };
                }
                d += wo;
            }
        }
    }
}

/// The padded phase planes of one image (`x` `[c, h, w]`, through `pre` if
/// given) at offset `at` of each `(channel, phase)` block of `blk` elements.
fn fill_planes(
    planes: &mut [f32],
    blk: usize,
    at: usize,
    x: &[f32],
    pre: Option<InputAffine<'_>>,
    g: &Conv2dGeom,
) {
    let (_, wp, plane) = g.dgrid();
    let (h, w, wo) = (g.h, g.w, g.wo);
    assert!(
        x.len() == g.c * h * w && planes.len() >= (4 * g.c - 1) * blk + at + plane,
        "direct conv planes: image {} and planes {} for {g:?}",
        x.len(),
        planes.len()
    );
    for ci in 0..g.c {
        let affine = pre.map(|a| (a.scale[ci], a.shift[ci]));
        let chan = &mut planes[ci * 4 * blk..(ci * 4 + 3) * blk + at + plane];
        for ph in 0..4 {
            let p = &mut chan[ph * blk + at..][..plane];
            p[..wp].fill(0.0);
            for a in 0..g.ho {
                p[(a + 1) * wp] = 0.0;
            }
        }
        // Input rows in order (one sequential read stream), each split into
        // its two column phases.
        for y in 0..h {
            let src = &x[(ci * h + y) * w..];
            let (py, a) = (y % 2, y / 2);
            let at_e = (py * 2) * blk + at + (a + 1) * wp + 1;
            let at_o = at_e + blk;
            assert!(at_o + wo <= chan.len());
            // SAFETY: `src` holds the rest of the image, at least
            // `2·wo = w` values; `chan` holds `wo`
            // values from `at_e` and from `at_o ≥ at_e + wo` (another
            // plane); the CPU has AVX-512F (`g.direct()`).
            unsafe {
                let c = chan.as_mut_ptr();
                split_row(
                    c.add(at_e),
                    c.add(at_o),
                    src.as_ptr(),
                    wo,
                    src.len(),
                    affine,
                )
            };
        }
    }
}

/// `e[b] = f(src[2b])`, `o[b] = f(src[2b + 1])` for `b < wo`, with `f` the
/// affine + ReLU of [`crate::norm::affine_relu_images`] (the same fused
/// multiply-add and max, so the same bits) or the identity: sixteen outputs
/// per two loads and two permutes. The loads are whole vectors while
/// `avail ≥ 2·wo` values at `src` allow (masked loads cost several times
/// more on AMD Zen 5), the extra values landing in lanes that are not
/// stored; the tail's stores are masked.
///
/// # Safety
/// `src..+avail` readable with `avail ≥ 2·wo`, `e..+wo` and `o..+wo`
/// writable; AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn split_row(
    e: *mut f32,
    o: *mut f32,
    src: *const f32,
    wo: usize,
    avail: usize,
    affine: Option<(f32, f32)>,
) {
    use std::arch::x86_64::*;
    let ie = _mm512_setr_epi32(0, 2, 4, 6, 8, 10, 12, 14, 16, 18, 20, 22, 24, 26, 28, 30);
    let io = _mm512_setr_epi32(1, 3, 5, 7, 9, 11, 13, 15, 17, 19, 21, 23, 25, 27, 29, 31);
    let lanes = |n: usize| -> __mmask16 { ((1u32 << n.min(16)) - 1) as u16 };
    let mut b = 0;
    while b < wo {
        let n = (wo - b).min(16);
        let s = src.add(2 * b);
        let (mut lo, mut hi) = if 2 * b + 32 <= avail {
            (_mm512_loadu_ps(s), _mm512_loadu_ps(s.add(16)))
        } else {
            (
                _mm512_maskz_loadu_ps(lanes(2 * n), s),
                _mm512_maskz_loadu_ps(lanes((2 * n).saturating_sub(16)), s.add(16)),
            )
        };
        if let Some((a, t)) = affine {
            let (av, tv, z) = (_mm512_set1_ps(a), _mm512_set1_ps(t), _mm512_setzero_ps());
            lo = _mm512_max_ps(_mm512_fmadd_ps(lo, av, tv), z);
            hi = _mm512_max_ps(_mm512_fmadd_ps(hi, av, tv), z);
        }
        let ev = _mm512_permutex2var_ps(lo, ie, hi);
        let ov = _mm512_permutex2var_ps(lo, io, hi);
        if n == 16 {
            _mm512_storeu_ps(e.add(b), ev);
            _mm512_storeu_ps(o.add(b), ov);
        } else {
            _mm512_mask_storeu_ps(e.add(b), lanes(n), ev);
            _mm512_mask_storeu_ps(o.add(b), lanes(n), ov);
        }
        b += 16;
    }
}

#[cfg(not(target_arch = "x86_64"))]
unsafe fn split_row(
    _: *mut f32,
    _: *mut f32,
    _: *const f32,
    _: usize,
    _: usize,
    _: Option<(f32, f32)>,
) {
    unreachable!("direct conv split_row without x86-64");
}

/// One register tile: `dst[r·ls + 0..PX] = Σ_k wt[k·o + r] · p[off_k + 0..PX]`
/// for `r < OC`, the taps `k` in order.
///
/// # Safety
/// The reads `p + off_k + 0..PX` and `wt + k·o + 0..OC` for every `k`, and
/// the writes `dst + r·ls + 0..PX`, are in bounds; the CPU has AVX-512F.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn tile(p: *const f32, offs: &[isize], wt: *const f32, o: usize, dst: *mut f32, ls: usize) {
    use std::arch::x86_64::*;
    let mut acc = [[_mm512_setzero_ps(); 3]; OC];
    let mut wk = wt;
    for &off in offs {
        let s = p.offset(off);
        let a0 = _mm512_loadu_ps(s);
        let a1 = _mm512_loadu_ps(s.add(16));
        let a2 = _mm512_loadu_ps(s.add(32));
        for (r, acc) in acc.iter_mut().enumerate() {
            let b = _mm512_set1_ps(*wk.add(r));
            acc[0] = _mm512_fmadd_ps(a0, b, acc[0]);
            acc[1] = _mm512_fmadd_ps(a1, b, acc[1]);
            acc[2] = _mm512_fmadd_ps(a2, b, acc[2]);
        }
        wk = wk.add(o);
    }
    store_tile(dst, ls, &acc);
}

/// Store a register tile of 48-position rows: row `r` of `acc` (three zmm)
/// at `dst + r·ld`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn store_tile(dst: *mut f32, ld: usize, acc: &[[std::arch::x86_64::__m512; 3]]) {
    use std::arch::x86_64::*;
    for (r, a) in acc.iter().enumerate() {
        let d = dst.add(r * ld);
        _mm512_storeu_ps(d, a[0]);
        _mm512_storeu_ps(d.add(16), a[1]);
        _mm512_storeu_ps(d.add(32), a[2]);
    }
}

/// Without x86-64 there is no AVX-512, so [`Conv2dGeom::direct`] is false
/// and this is never reached.
#[cfg(not(target_arch = "x86_64"))]
unsafe fn tile(_: *const f32, _: &[isize], _: *const f32, _: usize, _: *mut f32, _: usize) {
    unreachable!("direct conv tile without x86-64");
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conv::tests::rnd;
    use crate::conv::{conv2d_forward, conv2d_forward_pre, conv2d_naive};

    /// The encoder's three shapes at small batches (one group, several
    /// groups, a partial last group), and small ones with tails everywhere.
    const CASES: [([usize; 4], [usize; 4]); 6] = [
        ([2, 12, 56, 56], [32, 12, 3, 3]),
        ([3, 32, 28, 28], [32, 32, 3, 3]),
        ([13, 32, 14, 14], [64, 32, 3, 3]),
        ([5, 3, 10, 12], [8, 3, 3, 3]),
        ([7, 4, 4, 6], [16, 4, 3, 3]),
        ([1, 1, 2, 2], [8, 1, 3, 3]),
    ];

    /// The direct kernel and im2col (what it replaces, and what a CPU
    /// without AVX-512F runs), named on stderr: the direct one wherever
    /// this CPU has AVX-512F.
    fn variants(test: &str) -> Vec<crate::policy::Kernels> {
        let v = crate::conv::tests::conv_variants(test);
        let has = crate::policy::cpu_runs(crate::policy::Gemm::Avx512);
        assert_eq!(
            v.iter().any(|k| k.direct),
            has,
            "{test}: direct variant skipped"
        );
        v.into_iter().filter(|k| !k.winograd).collect()
    }

    #[test]
    fn direct_forward_matches_the_naive_convolution() {
        for kern in variants("direct_forward_matches_the_naive_convolution") {
            forward_matches_on(kern);
        }
    }

    fn forward_matches_on(kern: crate::policy::Kernels) {
        for (k, (xs, ws)) in CASES.into_iter().enumerate() {
            let g = Conv2dGeom::new(&xs, &ws, 2, 1).with_kernels(kern);
            assert_eq!(g.direct(), kern.direct, "case {k} under {kern}");
            let x = rnd(xs.iter().product(), 10 + k as u64);
            let w = rnd(ws.iter().product(), 20 + k as u64);
            let b = rnd(ws[0], 30 + k as u64);
            for bias in [None, Some(&b[..])] {
                let mut out = vec![f32::NAN; g.n * g.o * g.hw_out()];
                let mut scratch = vec![f32::NAN; g.scratch_len()];
                conv2d_forward(&mut out, &x, &w, bias, &g, &mut scratch);
                let want = conv2d_naive(&x, &w, bias, &g);
                let tol = 1e-6 * g.ck() as f32;
                for (i, (a, e)) in out.iter().zip(&want).enumerate() {
                    assert!((a - e).abs() < tol, "case {k} {kern} [{i}]: {a} vs {e}");
                }
            }
        }
    }

    /// The input affine inside the kernel equals `affine_relu_images` then
    /// the plain convolution.
    #[test]
    fn direct_forward_with_input_affine_matches_the_composed_ops() {
        for kern in variants("direct_forward_with_input_affine") {
            affine_matches_on(kern);
        }
    }

    fn affine_matches_on(kern: crate::policy::Kernels) {
        for (k, (xs, ws)) in CASES.into_iter().enumerate() {
            let g = Conv2dGeom::new(&xs, &ws, 2, 1).with_kernels(kern);
            let x = rnd(xs.iter().product(), 40 + k as u64);
            let w = rnd(ws.iter().product(), 50 + k as u64);
            let scale = rnd(g.c, 60 + k as u64);
            let shift = rnd(g.c, 70 + k as u64);
            let pre = InputAffine {
                scale: &scale,
                shift: &shift,
            };
            let mut out = vec![f32::NAN; g.n * g.o * g.hw_out()];
            let mut scratch = vec![f32::NAN; g.scratch_len_pre()];
            conv2d_forward_pre(&mut out, &x, Some(pre), &w, None, &g, &mut scratch);
            let mut xa = vec![0.0; x.len()];
            crate::norm::affine_relu_images(&mut xa, &x, &scale, &shift, g.c, g.h * g.w);
            let mut want = vec![f32::NAN; out.len()];
            let mut scratch = vec![f32::NAN; g.scratch_len()];
            conv2d_forward(&mut want, &xa, &w, None, &g, &mut scratch);
            assert_eq!(out, want, "case {k} {kern}: fused and composed differ");
        }
    }

    /// Under `precision=bf16` the direct forward (bf16 pairs) gives the
    /// bits of im2col + the bf16 GEMM, on the cases it runs (odd ck included), with
    /// and without bias and input affine, and on a ck > 512 case (two of the
    /// GEMM's k-blocks; no bias: im2col adds a bias before the second block
    /// there, the direct path after); and under `bf16-portable` the path is
    /// off. Skipped without AVX512-BF16.
    #[test]
    fn direct_bf16_forward_equals_the_bf16_im2col_forward() {
        use crate::policy::{Kernels, Precision};
        if !crate::bf16::cpu_has_avx512bf16() {
            eprintln!("direct_bf16_forward: no AVX512-BF16, skipped");
            return;
        }
        let base = Kernels::current();
        let on = Kernels {
            winograd: false,
            direct: true,
            precision: Precision::Bf16,
            ..base
        };
        let off = Kernels {
            direct: false,
            ..on
        };
        // 7×7 and smaller outputs run im2col under bf16 (`bf16_grid_pays`).
        for (k, (xs, ws)) in CASES.into_iter().enumerate().skip(2) {
            let g = Conv2dGeom::new(&xs, &ws, 2, 1).with_kernels(on);
            assert!(
                !g.direct(),
                "case {k}: a small grid on the bf16 direct path"
            );
        }
        // The encoder's first two shapes, an odd ck (27), a ck > 512 (576).
        let cases = [
            CASES[0],
            CASES[1],
            ([2, 3, 28, 28], [8, 3, 3, 3]),
            ([2, 64, 28, 28], [16, 64, 3, 3]),
        ];
        for (k, (xs, ws)) in cases.into_iter().enumerate() {
            let g = Conv2dGeom::new(&xs, &ws, 2, 1).with_kernels(on);
            let r = Conv2dGeom::new(&xs, &ws, 2, 1).with_kernels(off);
            assert!(g.direct_bf16() && !r.direct(), "case {k}");
            assert!(!g
                .with_kernels(on.with_precision(Precision::Bf16Portable))
                .direct());
            let x = rnd(xs.iter().product(), 80 + k as u64);
            let w = rnd(ws.iter().product(), 90 + k as u64);
            let b = rnd(ws[0], 100 + k as u64);
            let scale = rnd(g.c, 110 + k as u64);
            let shift = rnd(g.c, 120 + k as u64);
            let pre = InputAffine {
                scale: &scale,
                shift: &shift,
            };
            let biases = if g.ck() > 512 {
                vec![None]
            } else {
                vec![None, Some(&b[..])]
            };
            for bias in biases {
                for pre in [None, Some(pre)] {
                    let run = |g: &Conv2dGeom| {
                        let mut out = vec![f32::NAN; g.n * g.o * g.hw_out()];
                        let mut scratch = vec![f32::NAN; g.scratch_len_pre()];
                        conv2d_forward_pre(&mut out, &x, pre, &w, bias, g, &mut scratch);
                        out
                    };
                    let (got, want) = (run(&g), run(&r));
                    assert!(
                        got.iter()
                            .zip(&want)
                            .all(|(a, e)| a.to_bits() == e.to_bits()),
                        "case {k} bias={} pre={}: direct bf16 and im2col bf16 differ",
                        bias.is_some(),
                        pre.is_some()
                    );
                }
            }
            // bf16 really rounds: the f32 direct forward differs.
            let g32 =
                Conv2dGeom::new(&xs, &ws, 2, 1).with_kernels(on.with_precision(Precision::Fp32));
            let mut y32 = vec![f32::NAN; g.n * g.o * g.hw_out()];
            let mut scratch = vec![f32::NAN; g32.scratch_len()];
            conv2d_forward(&mut y32, &x, &w, None, &g32, &mut scratch);
            let mut y16 = vec![f32::NAN; y32.len()];
            let mut scratch = vec![f32::NAN; g.scratch_len()];
            conv2d_forward(&mut y16, &x, &w, None, &g, &mut scratch);
            assert_ne!(y32, y16, "case {k}: bf16 and f32 agree to the bit");
        }
    }

    #[test]
    fn groups_and_scratch_follow_the_geometry() {
        for (xs, ws) in CASES {
            let g = Conv2dGeom::new(&xs, &ws, 2, 1);
            assert!(g.dgroup() >= 1 && g.dgroup() <= g.chunk_len().max(1));
            if g.direct() {
                assert!(g.scratch_len() >= g.chunks() * g.direct_scratch());
            }
        }
        // The encoder's first conv: one 56×56 image per group; its third:
        // nine 14×14 images (each 32 KiB of planes and 16 KiB of outputs).
        let g1 = Conv2dGeom::new(&[32, 12, 56, 56], &[32, 12, 3, 3], 2, 1);
        assert_eq!(g1.dgroup(), 1);
        let g3 = Conv2dGeom::new(&[1280, 32, 14, 14], &[64, 32, 3, 3], 2, 1);
        assert_eq!(g3.dgroup(), 9);
    }
}
