//! Winograd F(2×2, 3×3) for 3×3, stride-1, pad-1 convolutions (FiLM's
//! 64 → 64 conv at 7×7, spec §4.2): forward, input gradient and weight
//! gradient. [`crate::conv`] dispatches here when
//! [`Conv2dGeom::winograd`] says so.
//!
//! Every 2×2 block of outputs (a *tile*) reads a 4×4 window of the padded
//! input `d`. With the transforms of Lavin & Gray (2015)
//!
//! ```text
//! Bᵀ = [1  0 -1  0]    G = [ 1    0    0 ]    Aᵀ = [1  1  1  0]
//!      [0  1  1  0]        [1/2  1/2  1/2]         [0  1 -1 -1]
//!      [0 -1  1  0]        [1/2 -1/2  1/2]
//!      [0  1  0 -1]        [ 0    0    1 ]
//! ```
//!
//! a tile of output channel `o` is `Aᵀ [Σ_c (G w[o,c] Gᵀ) ⊙ (Bᵀ d[c] B)] A`.
//! For each of the 16 positions ξ of the 4×4 transformed tiles the channel
//! sum is one GEMM, `M_ξ [O, T] = U_ξ [O, C] · V_ξ [C, T]`, over the T tiles
//! of a group of [`LANES`] images: 16·O·C multiply-adds per tile against
//! 36·O·C for the direct convolution's four outputs (2.25× fewer; at 7×7 the
//! tiles cover 8×8, so 1.72× fewer per output pixel).
//!
//! The backward passes are the adjoints of the same linear maps:
//! `dM = A dY Aᵀ` per tile, `dV_ξ = U_ξᵀ · dM_ξ`, `dX += B dV Bᵀ` added over
//! the overlapping windows, and `dU_ξ += dM_ξ · V_ξᵀ`, whose sum over the
//! batch is taken back to the 3×3 weights by `dw = Gᵀ dU G`.
//!
//! The transforms run on `f32x8` vectors whose lanes are the 8 images of a
//! group, so they need no shuffles; columns of `V` and `M` are ordered
//! (tile, image). Group and chunk boundaries depend only on the geometry,
//! and every sum runs in a fixed order, so results are bit-identical across
//! thread counts.

use crate::conv::Conv2dGeom;
use crate::matmul::{gemm_in, Acc};
use wide::f32x8;

/// Images per group: the lanes of the transforms' vectors.
pub const LANES: usize = 8;
/// Positions of a 4×4 transformed tile.
const XI: usize = 16;
/// Input and output channels a convolution needs for the Winograd path: with
/// fewer, its GEMMs are too thin to pay for the transforms. The bound itself
/// is a guess; only FiLM's 64 → 64 was measured (DEVELOPERS.md).
pub const MIN_CHANNELS: usize = 16;
/// Images a convolution needs for the Winograd path: two chunks of
/// [`LANES`], one per core. Acting's 32 actors run as four chunks of 8.
pub const MIN_BATCH: usize = 2 * LANES;

impl Conv2dGeom {
    /// Whether this convolution runs as Winograd F(2×2, 3×3): a 3×3 kernel,
    /// stride 1, pad 1, at least [`MIN_CHANNELS`] input and output channels,
    /// and at least [`MIN_BATCH`] images, where the kernels allow Winograd
    /// (`conv=im2col` or `conv=direct` in the policy turn it off).
    /// Its batch chunks then hold at least [`LANES`] images
    /// ([`Conv2dGeom::chunk_len`]), so only a batch's last chunk can leave
    /// lanes empty.
    pub fn winograd(&self) -> bool {
        self.kh == 3
            && self.kw == 3
            && self.stride == 1
            && self.pad == 1
            && self.c >= MIN_CHANNELS
            && self.o >= MIN_CHANNELS
            && self.n >= MIN_BATCH
            && self.kernels.winograd
    }

    /// Whether the forward runs prepacked ([`forward_chunk_in`]): a bf16 precision
    /// and products of one bf16 GEMM block (`C ≤ BF16_KC`, `T ≤ 512`).
    pub(crate) fn wino_prepacked(&self) -> bool {
        self.kernels.precision.is_bf16()
            && self.c <= crate::sgemm::BF16_KC
            && self.wino_cols() <= 512
    }

    /// Tiles per image: `ceil(ho / 2) × ceil(wo / 2)`.
    fn tiles(&self) -> (usize, usize) {
        (self.ho.div_ceil(2), self.wo.div_ceil(2))
    }

    /// Columns of a group's transformed matrices: tiles × [`LANES`].
    fn wino_cols(&self) -> usize {
        let (th, tw) = self.tiles();
        th * tw * LANES
    }

    /// Scratch of one chunk: `U [16, O, C]`, `V [16, C, T]`, `M [16, O, T]`.
    pub(crate) fn wino_scratch(&self) -> usize {
        let t = self.wino_cols();
        XI * (self.o * self.c + self.c * t + self.o * t)
    }

    /// Weight-gradient partial of one chunk, in transformed form `[16, O, C]`.
    pub(crate) fn wino_partial(&self) -> usize {
        XI * self.o * self.c
    }
}

/// `G a` for one kernel row or column.
fn kernel_1d(a: [f32; 3]) -> [f32; 4] {
    [
        a[0],
        0.5 * (a[0] + a[1] + a[2]),
        0.5 * (a[0] - a[1] + a[2]),
        a[2],
    ]
}

/// `Gᵀ d`, the adjoint of [`kernel_1d`].
fn kernel_adj_1d(d: [f32; 4]) -> [f32; 3] {
    [
        d[0] + 0.5 * (d[1] + d[2]),
        0.5 * (d[1] - d[2]),
        0.5 * (d[1] + d[2]) + d[3],
    ]
}

/// `Bᵀ d` for one row or column of a tile.
#[inline(always)]
fn input_1d(d: [f32x8; 4]) -> [f32x8; 4] {
    [d[0] - d[2], d[1] + d[2], d[2] - d[1], d[1] - d[3]]
}

/// `B v`, the adjoint of [`input_1d`].
#[inline(always)]
fn input_adj_1d(v: [f32x8; 4]) -> [f32x8; 4] {
    [
        v[0],
        v[1] - v[2] + v[3],
        v[1] + v[2] - v[0],
        f32x8::ZERO - v[3],
    ]
}

/// `Aᵀ m`.
#[inline(always)]
fn output_1d(m: [f32x8; 4]) -> [f32x8; 2] {
    [m[0] + m[1] + m[2], m[1] - m[2] - m[3]]
}

/// `A y`, the adjoint of [`output_1d`].
#[inline(always)]
fn output_adj_1d(y: [f32x8; 2]) -> [f32x8; 4] {
    [y[0], y[0] + y[1], y[0] - y[1], f32x8::ZERO - y[1]]
}

/// A separable 2-d transform of a row-major `R × R` block `d` into `S × S`
/// (the first `S·S` entries of the result): `f` along the columns, then
/// along the rows. Fixed-size arrays, so the whole transform stays in
/// registers.
#[inline(always)]
fn sep_2d<T: Copy + Default, const R: usize, const S: usize>(
    d: &[T],
    f: impl Fn([T; R]) -> [T; S],
) -> [T; 16] {
    // Columns: t[r', s] = f(d[·, s])[r'].
    let mut t = [T::default(); 16];
    for s in 0..R {
        let col = f(std::array::from_fn(|r| d[r * R + s]));
        for (r, v) in col.into_iter().enumerate() {
            t[r * R + s] = v;
        }
    }
    let mut out = [T::default(); 16];
    for r in 0..S {
        let row = f(std::array::from_fn(|s| t[r * R + s]));
        out[r * S..(r + 1) * S].copy_from_slice(&row);
    }
    out
}

/// `U[ξ, o, c] = (G w[o, c] Gᵀ)[ξ]` for the whole weight `[O, C, 3, 3]`.
fn transform_kernel(u: &mut [f32], w: &[f32], g: &Conv2dGeom) {
    let (o_n, c_n) = (g.o, g.c);
    for (oc, k) in w.chunks_exact(9).enumerate() {
        let t = sep_2d::<f32, 3, 4>(k, kernel_1d);
        for (xi, &v) in t.iter().enumerate() {
            u[xi * o_n * c_n + oc] = v;
        }
    }
}

/// `dw[o, c] += Gᵀ dU[·, o, c] G` for every (o, c).
fn kernel_adjoint_add(dw: &mut [f32], du: &[f32], g: &Conv2dGeom) {
    let oc_n = g.o * g.c;
    for (oc, k) in dw.chunks_exact_mut(9).enumerate() {
        let d: [f32; XI] = std::array::from_fn(|xi| du[xi * oc_n + oc]);
        let t = sep_2d::<f32, 4, 3>(&d, kernel_adj_1d);
        for (a, b) in k.iter_mut().zip(&t[..9]) {
            *a += b;
        }
    }
}

#[inline(always)]
fn load(s: &[f32]) -> f32x8 {
    f32x8::from(<[f32; 8]>::try_from(&s[..LANES]).expect("8 lanes"))
}

/// The 16 vectors of one tile from a `[16, rows, T]` matrix: row `r`,
/// columns `col..col + 8` of every position ξ (row stride `t_n`).
#[inline(always)]
fn load_tile(src: &[f32], rows: usize, r: usize, t_n: usize, col: usize) -> [f32x8; XI] {
    let mut d = [f32x8::ZERO; XI];
    for (xi, dv) in d.iter_mut().enumerate() {
        *dv = load(&src[(xi * rows + r) * t_n + col..]);
    }
    d
}

/// The inverse of [`load_tile`]: one tile's 16 vectors into the matrix.
#[inline(always)]
fn store_tile(dst: &mut [f32], rows: usize, r: usize, t_n: usize, col: usize, tile: &[f32x8; XI]) {
    for (xi, tv) in tile.iter().enumerate() {
        dst[(xi * rows + r) * t_n + col..][..LANES].copy_from_slice(&tv.to_array());
    }
}

/// A zero-padded plane of one channel of a group, [`LANES`] floats (one per
/// image) per pixel, with a border of one (top, left) and enough (bottom,
/// right) for whole tiles. Images are written into it with scalar stores and
/// read back as vectors: building each vector from 8 scalars on the stack
/// instead stalls on store forwarding.
struct Plane {
    v: Vec<f32>,
    pw: usize,
}

impl Plane {
    fn new(g: &Conv2dGeom) -> Self {
        let (th, tw) = g.tiles();
        let (ph, pw) = (2 * th + 2, 2 * tw + 2);
        Self {
            v: vec![0.0; ph * pw * LANES],
            pw,
        }
    }

    /// Index of padded pixel (y, x).
    #[inline(always)]
    fn at(&self, y: usize, x: usize) -> usize {
        (y * self.pw + x) * LANES
    }

    #[inline(always)]
    fn get(&self, y: usize, x: usize) -> f32x8 {
        load(&self.v[self.at(y, x)..])
    }

    #[inline(always)]
    fn set(&mut self, y: usize, x: usize, v: f32x8) {
        let at = self.at(y, x);
        self.v[at..at + LANES].copy_from_slice(&v.to_array());
    }

    /// The plane indices of the interior pixels `[p0, p0 + cnt)` of a map
    /// `w` wide, `(y + 1, x + 1)` padded (no division per pixel).
    #[inline(always)]
    fn interior(&self, p0: usize, cnt: usize, w: usize) -> [usize; LANES] {
        let (mut y, mut x) = (p0 / w, p0 % w);
        let mut at = [0; LANES];
        for a in &mut at[..cnt] {
            *a = self.at(y + 1, x + 1);
            x += 1;
            if x == w {
                (y, x) = (y + 1, 0);
            }
        }
        at
    }

    /// The interior from `n` images' `[h, w]` maps at `src[j·stride..]` (lanes
    /// past `n` zero), 8 pixels at a time through an 8 × 8 transpose.
    fn gather(&mut self, src: &[f32], stride: usize, n: usize, h: usize, w: usize) {
        let hw = h * w;
        for p0 in (0..hw).step_by(LANES) {
            let cnt = LANES.min(hw - p0);
            let mut rows = [f32x8::ZERO; LANES];
            for (j, r) in rows[..n].iter_mut().enumerate() {
                let s = &src[j * stride + p0..][..cnt];
                *r = if cnt == LANES {
                    load(s)
                } else {
                    let mut a = [0f32; LANES];
                    a[..cnt].copy_from_slice(s);
                    f32x8::from(a)
                };
            }
            let cols = f32x8::transpose(rows);
            let at = self.interior(p0, cnt, w);
            for (&c, &a) in cols[..cnt].iter().zip(&at) {
                self.v[a..a + LANES].copy_from_slice(&c.to_array());
            }
        }
    }

    /// The adjoint of [`Plane::gather`]: the interior's lanes written to (or,
    /// with `Acc::Add`, added to) the `n` images' maps at `dst[j·stride..]`.
    fn scatter(&self, dst: &mut [f32], stride: usize, n: usize, h: usize, w: usize, acc: Acc) {
        let hw = h * w;
        for p0 in (0..hw).step_by(LANES) {
            let cnt = LANES.min(hw - p0);
            let mut rows = [f32x8::ZERO; LANES];
            let at = self.interior(p0, cnt, w);
            for (r, &a) in rows[..cnt].iter_mut().zip(&at) {
                *r = load(&self.v[a..]);
            }
            let imgs = f32x8::transpose(rows);
            for (j, v) in imgs[..n].iter().enumerate() {
                let d = &mut dst[j * stride + p0..][..cnt];
                let a = v.to_array();
                match acc {
                    Acc::Replace => d.copy_from_slice(&a[..cnt]),
                    Acc::Add => d.iter_mut().zip(&a).for_each(|(d, a)| *d += a),
                }
            }
        }
    }
}

/// `V[ξ, c, (t, j)] = (Bᵀ d_t B)[ξ]` for tile t of channel c of image j of
/// the group `xs` (`n` images, the remaining lanes zero).
#[inline(never)]
fn transform_input(v: &mut [f32], xs: &[f32], n: usize, p: &mut Plane, g: &Conv2dGeom) {
    // The border and the lanes past `n` must read zero ([`input_adjoint`]
    // leaves sums there); the rest is rewritten for every channel.
    let img = g.c * g.h * g.w;
    gather_transform_store::<4>(v, xs, g.c, img, n, (g.h, g.w), 0, input_1d, p, g);
}

/// The loop [`transform_input`] and [`output_adjoint`] share. The plane is
/// zeroed once. Then, for each of the `nch` channels of the group: the
/// channel's `[rows, cols]` map (channel stride `rows·cols`, image stride
/// `img` in `src`) is gathered into the plane's interior; every tile's
/// `R × R` window, tile `(ti, tj)` at plane position `(2·ti + off,
/// 2·tj + off)`, is transformed to `4 × 4` with `f` along both axes and
/// stored as the channel's entries of `dst` `[ξ, nch, T]`.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn gather_transform_store<const R: usize>(
    dst: &mut [f32],
    src: &[f32],
    nch: usize,
    img: usize,
    n: usize,
    (rows, cols): (usize, usize),
    off: usize,
    f: impl Fn([f32x8; R]) -> [f32x8; 4] + Copy,
    p: &mut Plane,
    g: &Conv2dGeom,
) {
    let (th, tw) = g.tiles();
    let (hw, t_n) = (rows * cols, g.wino_cols());
    p.v.fill(0.0);
    for ch in 0..nch {
        p.gather(&src[ch * hw..], img, n, rows, cols);
        for ti in 0..th {
            for tj in 0..tw {
                let mut d = [f32x8::ZERO; 16];
                for (k, dv) in d[..R * R].iter_mut().enumerate() {
                    *dv = p.get(2 * ti + k / R + off, 2 * tj + k % R + off);
                }
                let tr = sep_2d::<f32x8, R, 4>(&d, f);
                store_tile(dst, nch, ch, t_n, (ti * tw + tj) * LANES, &tr);
            }
        }
    }
}

/// `dx[j, c] (+)= Σ_t B dV_t Bᵀ` over the windows of the group's tiles (the
/// padding's share dropped), for the `n` images of the group.
#[inline(never)]
fn input_adjoint(
    dxs: &mut [f32],
    acc: Acc,
    dv_all: &[f32],
    n: usize,
    p: &mut Plane,
    g: &Conv2dGeom,
) {
    let (th, tw) = g.tiles();
    let (hw, in_img, t_n) = (g.h * g.w, g.c * g.h * g.w, g.wino_cols());
    for c in 0..g.c {
        p.v.fill(0.0);
        for ti in 0..th {
            for tj in 0..tw {
                let d = load_tile(dv_all, g.c, c, t_n, (ti * tw + tj) * LANES);
                let tr = sep_2d::<f32x8, 4, 4>(&d, input_adj_1d);
                for (k, tv) in tr.into_iter().enumerate() {
                    let (y, x) = (2 * ti + k / 4, 2 * tj + k % 4);
                    p.set(y, x, p.get(y, x) + tv);
                }
            }
        }
        p.scatter(&mut dxs[c * hw..], in_img, n, g.h, g.w, acc);
    }
}

/// `ys[j, o] = Aᵀ M[·, o, (t, j)] A` (+ bias) for the `n` images of the group,
/// cropped to the output size.
#[inline(never)]
fn transform_output(
    ys: &mut [f32],
    m: &[f32],
    n: usize,
    bias: Option<&[f32]>,
    p: &mut Plane,
    g: &Conv2dGeom,
) {
    let (th, tw) = g.tiles();
    let (hw, out_img, t_n) = (g.hw_out(), g.o * g.hw_out(), g.wino_cols());
    for o in 0..g.o {
        let b = f32x8::splat(bias.map_or(0.0, |b| b[o]));
        for ti in 0..th {
            for tj in 0..tw {
                let mm = load_tile(m, g.o, o, t_n, (ti * tw + tj) * LANES);
                let y = sep_2d::<f32x8, 4, 2>(&mm, output_1d);
                for (k, &yv) in y[..4].iter().enumerate() {
                    // Tile parts past the edge land in the plane's border.
                    let yv = if bias.is_some() { yv + b } else { yv };
                    p.set(2 * ti + k / 2 + 1, 2 * tj + k % 2 + 1, yv);
                }
            }
        }
        p.scatter(&mut ys[o * hw..], out_img, n, g.ho, g.wo, Acc::Replace);
    }
}

/// `dM[ξ, o, (t, j)] = (A dY_t Aᵀ)[ξ]` for the `n` images of the group (the
/// tile parts past the output edge read zero).
#[inline(never)]
fn output_adjoint(dm: &mut [f32], dys: &[f32], n: usize, p: &mut Plane, g: &Conv2dGeom) {
    // dY of one output channel in the plane's interior (the border stays
    // zero); tile (ti, tj) covers outputs from (2·ti, 2·tj), plane (+1, +1).
    let img = g.o * g.hw_out();
    gather_transform_store::<2>(dm, dys, g.o, img, n, (g.ho, g.wo), 1, output_adj_1d, p, g);
}

/// The three scratch matrices of a chunk.
fn split<'a>(
    scratch: &'a mut [f32],
    g: &Conv2dGeom,
) -> (&'a mut [f32], &'a mut [f32], &'a mut [f32]) {
    let t = g.wino_cols();
    let (u, rest) = scratch.split_at_mut(XI * g.o * g.c);
    let (v, rest) = rest.split_at_mut(XI * g.c * t);
    (u, v, &mut rest[..XI * g.o * t])
}

/// The forward of one batch chunk (`out`, `x` its images).
pub(crate) fn forward_chunk(
    out: &mut [f32],
    x: &[f32],
    w: &[f32],
    bias: Option<&[f32]>,
    g: &Conv2dGeom,
    scratch: &mut [f32],
    packs: Option<&[crate::sgemm::PackedA]>,
) {
    forward_chunk_in(out, (x, w, bias), g, scratch, (g.wino_prepacked(), packs));
}

/// The packed `U_ξ` of a prepacked forward ([`Conv2dGeom::wino_prepacked`]),
/// once for all the chunks of one call (acting's 32 images are four chunks
/// of one group each, so packing per chunk packed per group): what
/// [`forward_chunk_in`] packs itself when given none.
pub(crate) fn pack_u(w: &[f32], g: &Conv2dGeom) -> Vec<crate::sgemm::PackedA> {
    let isa = g.kernels.isa().expect("a bf16 precision has a kernel");
    let mut u = vec![0.0; XI * g.o * g.c];
    transform_kernel(&mut u, w, g);
    u.chunks_exact(g.o * g.c)
        .map(|ux| {
            let mut pa = crate::sgemm::PackedA::for_isa(isa);
            pa.repack(ux, g.o, g.c, true, 1);
            pa
        })
        .collect()
}

/// One group's products in [`forward_chunk_in`]: `(images, n, M, plane)`,
/// M `[16, O, T]` overwritten.
type GroupProducts<'a> = dyn FnMut(&[f32], usize, &mut [f32], &mut Plane) + 'a;

/// [`forward_chunk`], `prepacked` ([`Conv2dGeom::wino_prepacked`]; with the
/// `U_ξ` packs of [`pack_u`] if given) or
/// composed: f32 transforms and one [`gemm_in`] per position ξ (under bf16
/// the GEMM rounds `U_ξ` and `V_ξ` when it packs them, `U_ξ` once per
/// group). Prepacked: each `U_ξ` packed (rounded) once per chunk, and the
/// input transform writing `V_ξ` rounded, straight into the bf16 GEMM's
/// packed layout ([`transform_input_bf16`]), so the products neither read
/// an f32 `V` nor round again. The same words reach the same kernel in the
/// same order: the bits of the composed forward under bf16.
fn forward_chunk_in(
    out: &mut [f32],
    (x, w, bias): (&[f32], &[f32], Option<&[f32]>),
    g: &Conv2dGeom,
    scratch: &mut [f32],
    (prepacked, given): (bool, Option<&[crate::sgemm::PackedA]>),
) {
    let (in_img, out_img, t) = (g.c * g.h * g.w, g.o * g.hw_out(), g.wino_cols());
    let (u, v, m) = split(scratch, g);
    if !prepacked || given.is_none() {
        transform_kernel(u, w, g);
    }
    let mut plane = Plane::new(g);
    // Per group of images: `products` leaves M for `transform_output`.
    let mut groups = |products: &mut GroupProducts<'_>| {
        for (ys, xs) in out
            .chunks_mut(LANES * out_img)
            .zip(x.chunks(LANES * in_img))
        {
            let n = xs.len() / in_img;
            products(xs, n, m, &mut plane);
            transform_output(ys, m, n, bias, &mut plane, g);
        }
    };
    if !prepacked {
        groups(&mut |xs, n, m, plane| {
            transform_input(v, xs, n, plane, g);
            for xi in 0..XI {
                gemm_in(
                    g.kernels,
                    &mut m[xi * g.o * t..][..g.o * t],
                    Acc::Replace,
                    &u[xi * g.o * g.c..][..g.o * g.c],
                    false,
                    &v[xi * g.c * t..][..g.c * t],
                    false,
                    g.o,
                    g.c,
                    t,
                    1.0,
                    faer::Par::Seq,
                );
            }
        });
        return;
    }
    use crate::sgemm::{bf16_packed_b_len, sgemm_bf16_prepacked, PackedA};
    let isa = g.kernels.isa().expect("a bf16 precision has a kernel");
    assert!(
        isa.is_bf16() && g.wino_prepacked(),
        "winograd prepacked forward of {g:?}"
    );
    // This thread's U packs and packed V (a nested call on the thread, from
    // a task rayon steals, finds none and makes its own).
    let (mut own, mut vp) = BF16_BUFS.with(|c| c.take());
    let packs = match given {
        Some(p) => {
            assert!(
                p.len() == XI
                    && p.iter()
                        .all(|pa| pa.shape() == (g.o, g.c) && pa.isa() == Some(isa)),
                "winograd forward: U packs for {g:?} are not pack_u's"
            );
            p
        }
        None => {
            own.resize_with(XI, || PackedA::for_isa(isa));
            for (pa, ux) in own.iter_mut().zip(u.chunks_exact(g.o * g.c)) {
                if pa.isa().is_some_and(|i| i != isa) {
                    *pa = PackedA::for_isa(isa);
                }
                pa.repack(ux, g.o, g.c, true, 1);
            }
            &own[..]
        }
    };
    let per_xi = bf16_packed_b_len(g.c, t);
    // The last panel's padding columns keep whatever they hold: lanes the
    // GEMM never stores.
    if vp.len() < XI * per_xi {
        vp.resize(XI * per_xi, 0);
    }
    let mut plane2 = Plane::new(g);
    groups(&mut |xs, n, m, plane| {
        transform_input_bf16(&mut vp, xs, n, (plane, &mut plane2), g);
        for (xi, pa) in packs.iter().enumerate() {
            let mx = &mut m[xi * g.o * t..][..g.o * t];
            // SAFETY: `mx` holds the `[O, T]` product, a distinct slice.
            unsafe {
                sgemm_bf16_prepacked(pa, &vp[xi * per_xi..][..per_xi], t, mx.as_mut_ptr(), t)
            };
        }
    });
    BF16_BUFS.with(|c| c.set((own, vp)));
}

/// The prepacked forward's packed `U_ξ` and packed `V` ([`forward_chunk_in`]).
type Bf16Bufs = (Vec<crate::sgemm::PackedA>, Vec<u32>);

thread_local! {
    /// The prepacked forward's buffers, kept per thread (no allocation or
    /// zero-fill per chunk).
    static BF16_BUFS: std::cell::Cell<Bf16Bufs> =
        const { std::cell::Cell::new((Vec::new(), Vec::new())) };
}

/// [`transform_input`] rounded to bf16 into the packed `B` of each ξ
/// (`vp` `[16, bf16_packed_b_len(C, T)]`, [`crate::sgemm::bf16_packed_b_at`]):
/// channels in pairs `(2q, 2q + 1)`, one plane each, and each tile's
/// transformed values of the pair stored as the eight words
/// [`crate::bf16::pair`]`(V[ξ, 2q, ·], V[ξ, 2q + 1, ·])` (the second +0 past
/// an odd C), the words the GEMM's packing makes of the f32 `V`.
fn transform_input_bf16(
    vp: &mut [u32],
    xs: &[f32],
    n: usize,
    (p0, p1): (&mut Plane, &mut Plane),
    g: &Conv2dGeom,
) {
    let (th, tw) = g.tiles();
    let (hw, img, t_n, kp) = (g.h * g.w, g.c * g.h * g.w, g.wino_cols(), g.c.div_ceil(2));
    let per_xi = crate::sgemm::bf16_packed_b_len(g.c, t_n);
    p0.v.fill(0.0);
    p1.v.fill(0.0);
    let window = |p: &Plane, ti: usize, tj: usize| -> [f32x8; XI] {
        let mut d = [f32x8::ZERO; 16];
        for (k, dv) in d.iter_mut().enumerate() {
            *dv = p.get(2 * ti + k / 4, 2 * tj + k % 4);
        }
        sep_2d::<f32x8, 4, 4>(&d, input_1d)
    };
    for q in 0..kp {
        let odd = 2 * q + 1 < g.c;
        p0.gather(&xs[2 * q * hw..], img, n, g.h, g.w);
        if odd {
            p1.gather(&xs[(2 * q + 1) * hw..], img, n, g.h, g.w);
        }
        for ti in 0..th {
            for tj in 0..tw {
                let lo = window(p0, ti, tj);
                let hi = if odd {
                    window(p1, ti, tj)
                } else {
                    [f32x8::ZERO; XI]
                };
                let at = crate::sgemm::bf16_packed_b_at(kp, q, (ti * tw + tj) * LANES);
                for (xi, (l, h)) in lo.iter().zip(&hi).enumerate() {
                    let (l, h) = (l.to_array(), h.to_array());
                    let words: [u32; LANES] =
                        std::array::from_fn(|i| crate::bf16::pair(l[i], h[i]));
                    vp[xi * per_xi + at..][..LANES].copy_from_slice(&words);
                }
            }
        }
    }
}

/// The backward of one batch chunk: `dx` written or added, `part` (the
/// chunk's `[16, O, C]` weight-gradient partial) overwritten.
pub(crate) fn backward_chunk(
    dy: &[f32],
    x: &[f32],
    w: &[f32],
    scratch: &mut [f32],
    mut dx: Option<(&mut [f32], Acc)>,
    mut part: Option<&mut [f32]>,
    g: &Conv2dGeom,
) {
    let (in_img, out_img, t) = (g.c * g.h * g.w, g.o * g.hw_out(), g.wino_cols());
    let (oc, ct, ot) = (g.o * g.c, g.c * t, g.o * t);
    let (u, v, m) = split(scratch, g);
    if dx.is_some() {
        transform_kernel(u, w, g);
    }
    if let Some(p) = part.as_deref_mut() {
        p.fill(0.0);
    }
    let mut plane = Plane::new(g);
    let seq = faer::Par::Seq;
    for (gi, (dys, xs)) in dy
        .chunks(LANES * out_img)
        .zip(x.chunks(LANES * in_img))
        .enumerate()
    {
        let n = xs.len() / in_img;
        output_adjoint(m, dys, n, &mut plane, g);
        if let Some(p) = part.as_deref_mut() {
            transform_input(v, xs, n, &mut plane, g);
            for xi in 0..XI {
                // dU_ξ [O, C] += dM_ξ [O, T] · V_ξᵀ [T, C]
                let (mx, vx) = (&m[xi * ot..][..ot], &v[xi * ct..][..ct]);
                gemm_in(
                    g.kernels,
                    &mut p[xi * oc..][..oc],
                    Acc::Add,
                    mx,
                    false,
                    vx,
                    true,
                    g.o,
                    t,
                    g.c,
                    1.0,
                    seq,
                );
            }
        }
        if let Some((dx, acc)) = dx.as_mut() {
            for xi in 0..XI {
                // dV_ξ [C, T] = U_ξᵀ [C, O] · dM_ξ [O, T]
                let (ux, mx) = (&u[xi * oc..][..oc], &m[xi * ot..][..ot]);
                gemm_in(
                    g.kernels,
                    &mut v[xi * ct..][..ct],
                    Acc::Replace,
                    ux,
                    true,
                    mx,
                    false,
                    g.c,
                    g.o,
                    t,
                    1.0,
                    seq,
                );
            }
            let dxs = &mut dx[gi * LANES * in_img..][..xs.len()];
            input_adjoint(dxs, *acc, v, n, &mut plane, g);
        }
    }
}

/// `dw += Gᵀ (Σ_chunks partial) G`, the chunk partials summed in index order.
pub(crate) fn finish_weight_grad(dw: &mut [f32], partials: &[f32], g: &Conv2dGeom) {
    let len = g.wino_partial();
    let mut chunks = partials.chunks_exact(len);
    let mut sum = chunks.next().expect("at least one chunk").to_vec();
    for p in chunks {
        for (a, b) in sum.iter_mut().zip(p) {
            *a += b;
        }
    }
    kernel_adjoint_add(dw, &sum, g);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::conv::tests::rnd;
    use crate::policy::{Kernels, Precision};

    /// Winograd geometries of the bf16 forward: FiLM's 64 → 64 at 7×7
    /// (T = 128, four whole panels) over two groups and a short third one,
    /// and an odd C (17) at 5×6 (T = 72: a padded last panel) with 17
    /// output channels and a short last group.
    const CASES: [([usize; 4], [usize; 4]); 2] = [
        ([19, 64, 7, 7], [64, 64, 3, 3]),
        ([18, 17, 5, 6], [17, 17, 3, 3]),
    ];

    fn geom(xs: [usize; 4], ws: [usize; 4], p: Precision) -> Conv2dGeom {
        let k = Kernels {
            winograd: true,
            direct: false,
            ..Kernels::current()
        };
        Conv2dGeom::new(&xs, &ws, 1, 1).with_kernels(k.with_precision(p))
    }

    /// One forward of the whole batch as one chunk, prepacked or composed
    /// ([`forward_chunk_in`]).
    fn run(prepacked: bool, g: &Conv2dGeom, xwb: (&[f32], &[f32], Option<&[f32]>)) -> Vec<f32> {
        let mut out = vec![f32::NAN; g.n * g.o * g.hw_out()];
        let mut scratch = vec![f32::NAN; g.wino_scratch()];
        forward_chunk_in(&mut out, xwb, g, &mut scratch, (prepacked, None));
        out
    }

    fn bits(v: &[f32]) -> Vec<u32> {
        v.iter().map(|x| x.to_bits()).collect()
    }

    /// Under each bf16 kernel the pre-rounded forward (U packed per chunk or
    /// once per call by `pack_u`, V written as packed words) gives the bits
    /// of the composed one (f32 V, one `gemm_in` per ξ that rounds when it
    /// packs), with and without bias; and the AVX512-BF16 and portable
    /// kernels give the same bits.
    #[test]
    fn bf16_prepacked_forward_equals_the_composed_forward_on_every_bf16_kernel() {
        let precs = Kernels::bf16_variants(&crate::KernelPolicy::current().cpu);
        eprintln!("winograd bf16 forward: kernels {precs:?}");
        for (k, (xs, ws)) in CASES.into_iter().enumerate() {
            let x = rnd(xs.iter().product(), 200 + k as u64);
            let w = rnd(ws.iter().product(), 210 + k as u64);
            let b = rnd(ws[0], 220 + k as u64);
            for bias in [None, Some(&b[..])] {
                let mut first: Option<Vec<u32>> = None;
                for &p in &precs {
                    let g = geom(xs, ws, p);
                    assert!(g.winograd() && g.wino_prepacked(), "case {k} {p:?}");
                    let got = bits(&run(true, &g, (&x, &w, bias)));
                    let want = bits(&run(false, &g, (&x, &w, bias)));
                    // With the U packs of `pack_u` (one call's chunks share them).
                    let mut given = vec![f32::NAN; g.n * g.o * g.hw_out()];
                    let mut scratch = vec![f32::NAN; g.wino_scratch()];
                    let packs = pack_u(&w, &g);
                    forward_chunk(&mut given, &x, &w, bias, &g, &mut scratch, Some(&packs));
                    assert!(
                        bits(&given) == got,
                        "case {k} {p:?}: pack_u's U packs differ"
                    );
                    assert!(
                        got == want,
                        "case {k} {p:?} bias={}: pre-rounded and composed differ",
                        bias.is_some()
                    );
                    match &first {
                        None => first = Some(got),
                        Some(f) => {
                            assert!(*f == got, "case {k}: {p:?} differs from {:?}", precs[0])
                        }
                    }
                }
                let g32 = geom(xs, ws, Precision::Fp32);
                assert!(!g32.wino_prepacked());
                let y32 = bits(&run(false, &g32, (&x, &w, bias)));
                assert_ne!(
                    first.unwrap(),
                    y32,
                    "case {k}: bf16 and f32 agree to the bit"
                );
            }
        }
    }

    /// The bf16 forward against an f64 convolution: `|y − y_ref| ≤ c·u·S`
    /// with `u = 2^-8` and `S = Σ_ξ |Aᵀ|ξ Σ_c |G||w||Gᵀ|ξ · |Bᵀ||d||B|ξ`
    /// the magnitude of the transformed products (the two operand roundings
    /// of each product, `2u + u²`, dominate; the f32 transforms and the
    /// C-term f32 sums add below `(C + 16)·2^-24` relative, so `c = 2.02`).
    #[test]
    fn bf16_forward_is_within_the_transformed_bf16_bound_of_an_f64_reference() {
        let p = Precision::bf16_for(&crate::KernelPolicy::current().cpu);
        let u = crate::bf16::UNIT_ROUNDOFF;
        for (k, (xs, ws)) in CASES.into_iter().enumerate() {
            let g = geom(xs, ws, p);
            let x = rnd(xs.iter().product(), 230 + k as u64);
            let w = rnd(ws.iter().product(), 240 + k as u64);
            let y = run(true, &g, (&x, &w, None));
            let (n, c, h, wd, o) = (g.n, g.c, g.h, g.w, g.o);
            let xat = |j: usize, ci: usize, yy: isize, xx: isize| -> f64 {
                if yy < 0 || xx < 0 || yy >= h as isize || xx >= wd as isize {
                    0.0
                } else {
                    x[((j * c + ci) * h + yy as usize) * wd + xx as usize] as f64
                }
            };
            // |G| |w| |Gᵀ| and |Bᵀ| |d| |B| through the absolute transforms.
            let ag = [
                [1.0, 0.0, 0.0],
                [0.5, 0.5, 0.5],
                [0.5, 0.5, 0.5],
                [0.0, 0.0, 1.0],
            ];
            let ab = [
                [1.0, 0.0, 1.0, 0.0],
                [0.0, 1.0, 1.0, 0.0],
                [0.0, 1.0, 1.0, 0.0],
                [0.0, 1.0, 0.0, 1.0],
            ];
            let aa = [[1.0, 1.0, 1.0, 0.0], [0.0, 1.0, 1.0, 1.0]];
            let mut worst = 0.0f64;
            for j in 0..n {
                for oi in 0..o {
                    for oy in 0..g.ho {
                        for ox in 0..g.wo {
                            let (ti, tj) = (oy / 2, ox / 2);
                            let (r, s) = (oy % 2, ox % 2);
                            let mut exact = 0.0f64;
                            let mut mag = 0.0f64;
                            for ci in 0..c {
                                let wk =
                                    |a: usize, b: usize| w[((oi * c + ci) * 3 + a) * 3 + b] as f64;
                                for a in 0..3 {
                                    for b in 0..3 {
                                        exact += wk(a, b)
                                            * xat(
                                                j,
                                                ci,
                                                (oy + a) as isize - 1,
                                                (ox + b) as isize - 1,
                                            );
                                    }
                                }
                                for x1 in 0..4 {
                                    for x2 in 0..4 {
                                        let coef = aa[r][x1] * aa[s][x2];
                                        if coef == 0.0 {
                                            continue;
                                        }
                                        let mut um = 0.0;
                                        for a in 0..3 {
                                            for b in 0..3 {
                                                um += ag[x1][a] * ag[x2][b] * wk(a, b).abs();
                                            }
                                        }
                                        let mut vm = 0.0;
                                        for a in 0..4 {
                                            for b in 0..4 {
                                                let (yy, xx) = (
                                                    (2 * ti + a) as isize - 1,
                                                    (2 * tj + b) as isize - 1,
                                                );
                                                vm += ab[x1][a]
                                                    * ab[x2][b]
                                                    * xat(j, ci, yy, xx).abs();
                                            }
                                        }
                                        mag += coef * um * vm;
                                    }
                                }
                            }
                            let got = y[((j * o + oi) * g.ho + oy) * g.wo + ox] as f64;
                            let err = (got - exact).abs();
                            worst = worst.max(err / (u * mag));
                            assert!(
                                err <= 2.02 * u * mag,
                                "case {k} y[{j}, {oi}, {oy}, {ox}] = {got} vs {exact} (S = {mag})"
                            );
                        }
                    }
                }
            }
            eprintln!(
                "winograd bf16 case {k}: largest |y − y_ref| / (u·S) = {worst:.3} (bound 2.02)"
            );
        }
    }
}
