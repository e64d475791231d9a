//! The [`Tensor`] type: a shape and a contiguous row-major `Vec<f32>`.
//!
//! Shape ops here materialise their result (no strided views). Panics on
//! programmer errors name the op and the shapes involved.

use rand::Rng;
use rand_distr::{Distribution, Normal, Uniform};

/// A dense row-major f32 tensor.
#[derive(Clone, Debug, PartialEq, Default)]
pub struct Tensor {
    shape: Vec<usize>,
    data: Vec<f32>,
}

/// Number of elements of a shape (1 for the empty shape: a scalar).
pub fn numel(shape: &[usize]) -> usize {
    shape.iter().product()
}

/// Split a shape around `axis` into (outer, axis length, inner).
#[track_caller]
pub fn split_at_axis(shape: &[usize], axis: usize) -> (usize, usize, usize) {
    assert!(
        axis < shape.len(),
        "axis {axis} out of range for shape {shape:?}"
    );
    (
        shape[..axis].iter().product(),
        shape[axis],
        shape[axis + 1..].iter().product(),
    )
}

impl Tensor {
    /// Tensor from a shape and data.
    ///
    /// # Panics
    /// If `data.len()` differs from the shape's element count.
    #[track_caller]
    pub fn from_vec(shape: &[usize], data: Vec<f32>) -> Self {
        assert_eq!(
            numel(shape),
            data.len(),
            "Tensor::from_vec: shape {shape:?} needs {} elements, got {}",
            numel(shape),
            data.len()
        );
        Self {
            shape: shape.to_vec(),
            data,
        }
    }

    pub fn zeros(shape: &[usize]) -> Self {
        Self::full(shape, 0.0)
    }

    pub fn ones(shape: &[usize]) -> Self {
        Self::full(shape, 1.0)
    }

    pub fn full(shape: &[usize], v: f32) -> Self {
        Self {
            shape: shape.to_vec(),
            data: vec![v; numel(shape)],
        }
    }

    /// A 0-d tensor holding `v`.
    pub fn scalar(v: f32) -> Self {
        Self {
            shape: vec![],
            data: vec![v],
        }
    }

    /// Samples from N(mean, std²) with the given RNG.
    pub fn normal<R: Rng + ?Sized>(shape: &[usize], mean: f32, std: f32, rng: &mut R) -> Self {
        let d = Normal::new(mean, std).expect("Tensor::normal: std must be finite and >= 0");
        let data = (0..numel(shape)).map(|_| d.sample(rng)).collect();
        Self::from_vec(shape, data)
    }

    /// Samples from U[lo, hi) with the given RNG.
    pub fn uniform<R: Rng + ?Sized>(shape: &[usize], lo: f32, hi: f32, rng: &mut R) -> Self {
        assert!(lo < hi, "Tensor::uniform: need lo < hi, got {lo} >= {hi}");
        let d = Uniform::new(lo, hi).expect("Tensor::uniform: bounds checked above");
        let data = (0..numel(shape)).map(|_| d.sample(rng)).collect();
        Self::from_vec(shape, data)
    }

    pub fn shape(&self) -> &[usize] {
        &self.shape
    }

    pub fn rank(&self) -> usize {
        self.shape.len()
    }

    /// Length of dimension `i`.
    #[track_caller]
    pub fn dim(&self, i: usize) -> usize {
        assert!(
            i < self.shape.len(),
            "dim {i} out of range for shape {:?}",
            self.shape
        );
        self.shape[i]
    }

    pub fn numel(&self) -> usize {
        self.data.len()
    }

    pub fn data(&self) -> &[f32] {
        &self.data
    }

    pub fn data_mut(&mut self) -> &mut [f32] {
        &mut self.data
    }

    pub fn into_vec(self) -> Vec<f32> {
        self.data
    }

    /// The single value of a one-element tensor.
    #[track_caller]
    pub fn item(&self) -> f32 {
        assert_eq!(
            self.data.len(),
            1,
            "item: tensor of shape {:?} is not a scalar",
            self.shape
        );
        self.data[0]
    }

    /// Same data, new shape (no copy).
    ///
    /// # Panics
    /// If the element counts differ.
    #[track_caller]
    pub fn reshape(mut self, shape: &[usize]) -> Self {
        assert_eq!(
            numel(shape),
            self.data.len(),
            "reshape: cannot view {:?} as {shape:?}",
            self.shape
        );
        self.shape = shape.to_vec();
        self
    }

    /// Materialised permutation of the axes: `out.shape[i] = self.shape[axes[i]]`.
    #[track_caller]
    pub fn permute(&self, axes: &[usize]) -> Self {
        check_permutation(axes, &self.shape);
        let out_shape: Vec<usize> = axes.iter().map(|&a| self.shape[a]).collect();
        let mut out = vec![0.0; self.data.len()];
        permute_into(&mut out, &self.data, &self.shape, axes);
        Self::from_vec(&out_shape, out)
    }

    /// Transpose of a 2-d tensor (materialised).
    #[track_caller]
    pub fn t(&self) -> Self {
        assert_eq!(
            self.rank(),
            2,
            "t: needs a 2-d tensor, got {:?}",
            self.shape
        );
        self.permute(&[1, 0])
    }

    /// `len` entries starting at `start` along `axis`.
    #[track_caller]
    pub fn narrow(&self, axis: usize, start: usize, len: usize) -> Self {
        let mut shape = self.shape.clone();
        assert!(
            axis < shape.len(),
            "narrow: axis {axis} out of range for shape {shape:?}"
        );
        shape[axis] = len;
        let mut out = vec![0.0; numel(&shape)];
        narrow_into(&mut out, &self.data, &self.shape, axis, start, len);
        Self::from_vec(&shape, out)
    }

    /// Concatenation along `axis`; all other dimensions must agree.
    #[track_caller]
    pub fn concat(parts: &[&Tensor], axis: usize) -> Self {
        let shape = concat_shape(parts, axis);
        let mut out = vec![0.0; numel(&shape)];
        concat_into(&mut out, parts, axis);
        Self::from_vec(&shape, out)
    }

    /// Rows `idx` along `axis` (`out.shape[axis] = idx.len()`).
    #[track_caller]
    pub fn index_select(&self, axis: usize, idx: &[usize]) -> Self {
        let mut shape = self.shape.clone();
        assert!(
            axis < shape.len(),
            "index_select: axis {axis} out of range for shape {shape:?}"
        );
        shape[axis] = idx.len();
        let mut out = vec![0.0; numel(&shape)];
        index_select_into(&mut out, &self.data, &self.shape, axis, idx);
        Self::from_vec(&shape, out)
    }

    /// PyTorch `gather` along `axis` with an index of the output's shape
    /// (`idx` flattened; the output equals `self`'s shape except on `axis`).
    #[track_caller]
    pub fn gather(&self, axis: usize, idx: &[usize]) -> Self {
        let shape = gather_shape(&self.shape, axis, idx.len());
        let mut out = vec![0.0; idx.len()];
        gather_into(&mut out, &self.data, &self.shape, axis, idx);
        Self::from_vec(&shape, out)
    }

    /// Explicit broadcast: repeat this tensor to `shape`, where each dimension
    /// of `self` is either equal to the target's or 1 (ranks must agree).
    #[track_caller]
    pub fn broadcast_to(&self, shape: &[usize]) -> Self {
        let bc = crate::elementwise::Broadcast::new("broadcast_to", shape, &self.shape);
        let mut out = vec![0.0; numel(shape)];
        crate::elementwise::broadcast_into(&mut out, &self.data, &bc);
        Self::from_vec(shape, out)
    }

    /// Largest absolute difference to another tensor of the same shape; +∞
    /// where either value is not finite (NaN or ∞ never count as close).
    #[track_caller]
    pub fn max_abs_diff(&self, other: &Tensor) -> f32 {
        assert_eq!(self.shape, other.shape, "max_abs_diff: shapes differ");
        self.data
            .iter()
            .zip(&other.data)
            .map(|(a, b)| {
                if a.is_finite() && b.is_finite() {
                    (a - b).abs()
                } else {
                    f32::INFINITY
                }
            })
            .fold(0.0, f32::max)
    }
}

/// Write the axis permutation of `src` (shape `shape`) into `dst`.
#[track_caller]
pub fn permute_into(dst: &mut [f32], src: &[f32], shape: &[usize], axes: &[usize]) {
    assert_eq!(dst.len(), src.len(), "permute_into: lengths differ");
    let r = shape.len();
    if r == 0 {
        dst.copy_from_slice(src);
        return;
    }
    let mut src_strides = vec![0usize; r];
    let mut s = 1;
    for d in (0..r).rev() {
        src_strides[d] = s;
        s *= shape[d];
    }
    let out_shape: Vec<usize> = axes.iter().map(|&a| shape[a]).collect();
    let strides: Vec<usize> = axes.iter().map(|&a| src_strides[a]).collect();
    // Innermost output axis handled as a strided copy loop.
    let last = out_shape[r - 1];
    let last_stride = strides[r - 1];
    let mut idx = vec![0usize; r - 1];
    for chunk in dst.chunks_mut(last.max(1)) {
        let base: usize = idx.iter().zip(&strides).map(|(i, s)| i * s).sum();
        for (j, d) in chunk.iter_mut().enumerate() {
            *d = src[base + j * last_stride];
        }
        for d in (0..r - 1).rev() {
            idx[d] += 1;
            if idx[d] < out_shape[d] {
                break;
            }
            idx[d] = 0;
        }
    }
}

// ---------------------------------------------------------------------------
// Shape kernels on raw slices (destination first). Each works on the
// `[outer, n, inner]` view around `axis`; the `_acc` forms add into `dst` and
// are the backwards of the forms that copy.

/// Apply `f(dst block, src block)` to the `outer` blocks of two tensors whose
/// blocks are `dst_block` and `src_block` elements long.
#[inline]
fn blocks(
    dst: &mut [f32],
    dst_block: usize,
    src: &[f32],
    src_block: usize,
    mut f: impl FnMut(&mut [f32], &[f32]),
) {
    if dst_block == 0 || src_block == 0 {
        return;
    }
    for (d, s) in dst
        .chunks_exact_mut(dst_block)
        .zip(src.chunks_exact(src_block))
    {
        f(d, s);
    }
}

#[track_caller]
fn check_narrow(
    op: &str,
    shape: &[usize],
    axis: usize,
    start: usize,
    len: usize,
) -> (usize, usize, usize) {
    let (outer, n, inner) = split_at_axis(shape, axis);
    assert!(
        start + len <= n,
        "{op}: {start}..{} out of range for axis {axis} of {shape:?}",
        start + len
    );
    (outer, n, inner)
}

/// `dst = src[.., start..start+len, ..]` along `axis`; `src` has `shape`.
#[track_caller]
pub fn narrow_into(
    dst: &mut [f32],
    src: &[f32],
    shape: &[usize],
    axis: usize,
    start: usize,
    len: usize,
) {
    let (outer, n, inner) = check_narrow("narrow", shape, axis, start, len);
    assert!(
        src.len() == numel(shape) && dst.len() == outer * len * inner,
        "narrow: buffers of {} and {} elements for {shape:?} narrowed to {len} on axis {axis}",
        src.len(),
        dst.len()
    );
    blocks(dst, len * inner, src, n * inner, |d, s| {
        d.copy_from_slice(&s[start * inner..(start + len) * inner])
    });
}

/// `dst += g[.., start..start+len, ..]` (`g` has `shape`, `dst` the narrowed shape):
/// the backward of [`concat_into`] for one part.
#[track_caller]
pub fn narrow_acc(
    dst: &mut [f32],
    g: &[f32],
    shape: &[usize],
    axis: usize,
    start: usize,
    len: usize,
) {
    let (outer, n, inner) = check_narrow("narrow_acc", shape, axis, start, len);
    assert!(
        g.len() == numel(shape) && dst.len() == outer * len * inner,
        "narrow_acc: buffers of {} and {} elements for {shape:?} narrowed to {len} on axis {axis}",
        g.len(),
        dst.len()
    );
    blocks(dst, len * inner, g, n * inner, |d, s| {
        crate::elementwise::add_assign(d, &s[start * inner..(start + len) * inner])
    });
}

/// `dst[.., start..start+len, ..] += g` (`dst` has `shape`): narrow's backward.
#[track_caller]
pub fn narrow_backward_acc(
    dst: &mut [f32],
    g: &[f32],
    shape: &[usize],
    axis: usize,
    start: usize,
    len: usize,
) {
    let (outer, n, inner) = check_narrow("narrow_backward", shape, axis, start, len);
    assert!(
        dst.len() == numel(shape) && g.len() == outer * len * inner,
        "narrow_backward: buffers of {} and {} elements for {shape:?} narrowed to {len} on axis {axis}",
        dst.len(),
        g.len()
    );
    blocks(dst, n * inner, g, len * inner, |d, s| {
        crate::elementwise::add_assign(&mut d[start * inner..(start + len) * inner], s)
    });
}

/// Output shape of a concatenation (checks that the parts agree off `axis`).
#[track_caller]
pub fn concat_shape(parts: &[&Tensor], axis: usize) -> Vec<usize> {
    assert!(!parts.is_empty(), "concat: no tensors");
    let first = parts[0].shape();
    assert!(
        axis < first.len(),
        "concat: axis {axis} out of range for shape {first:?}"
    );
    let mut total = 0;
    for p in parts {
        assert_eq!(
            p.rank(),
            first.len(),
            "concat: ranks differ, {:?} vs {first:?}",
            p.shape()
        );
        for (d, (&a, &b)) in p.shape().iter().zip(first).enumerate() {
            assert!(
                d == axis || a == b,
                "concat along {axis}: shapes {:?} and {first:?} differ on dim {d}",
                p.shape()
            );
        }
        total += p.dim(axis);
    }
    let mut shape = first.to_vec();
    shape[axis] = total;
    shape
}

/// `dst = concat(parts, axis)` (shape from [`concat_shape`]).
#[track_caller]
pub fn concat_into(dst: &mut [f32], parts: &[&Tensor], axis: usize) {
    let shape = concat_shape(parts, axis);
    assert_eq!(
        dst.len(),
        numel(&shape),
        "concat: destination length for {shape:?}"
    );
    let (_, n, inner) = split_at_axis(&shape, axis);
    if n * inner == 0 {
        return;
    }
    // Row o of the result (`n·inner` values) is row o of every part in turn.
    let row = |(o, d): (usize, &mut [f32])| {
        let mut start = 0;
        for p in parts {
            let len = p.dim(axis) * inner;
            d[start..start + len].copy_from_slice(&p.data()[o * len..(o + 1) * len]);
            start += len;
        }
    };
    if dst.len() >= crate::par::ELEMENTWISE_MIN {
        use rayon::prelude::*;
        dst.par_chunks_mut(n * inner).enumerate().for_each(row);
    } else {
        dst.chunks_mut(n * inner).enumerate().for_each(row);
    }
}

#[track_caller]
fn check_index(op: &str, i: usize, n: usize, axis: usize, shape: &[usize]) {
    assert!(
        i < n,
        "{op}: index {i} out of range for axis {axis} of {shape:?}"
    );
}

/// `dst[o, k, i] = src[o, idx[k], i]`; `src` has `shape`.
#[track_caller]
pub fn index_select_into(
    dst: &mut [f32],
    src: &[f32],
    shape: &[usize],
    axis: usize,
    idx: &[usize],
) {
    let (outer, n, inner) = split_at_axis(shape, axis);
    assert!(
        src.len() == numel(shape) && dst.len() == outer * idx.len() * inner,
        "index_select: buffers of {} and {} elements for {shape:?} with {} indices on axis {axis}",
        src.len(),
        dst.len(),
        idx.len()
    );
    blocks(dst, idx.len() * inner, src, n * inner, |d, s| {
        for (k, &i) in idx.iter().enumerate() {
            check_index("index_select", i, n, axis, shape);
            d[k * inner..(k + 1) * inner].copy_from_slice(&s[i * inner..(i + 1) * inner]);
        }
    });
}

/// `dst[o, idx[k], i] += g[o, k, i]` (`dst` has `shape`): index_select's
/// backward; repeated indices accumulate in index order.
#[track_caller]
pub fn index_add(dst: &mut [f32], g: &[f32], shape: &[usize], axis: usize, idx: &[usize]) {
    let (outer, n, inner) = split_at_axis(shape, axis);
    assert!(
        dst.len() == numel(shape) && g.len() == outer * idx.len() * inner,
        "index_add: buffers of {} and {} elements for {shape:?} with {} indices on axis {axis}",
        dst.len(),
        g.len(),
        idx.len()
    );
    blocks(dst, n * inner, g, idx.len() * inner, |d, s| {
        for (k, &i) in idx.iter().enumerate() {
            check_index("index_add", i, n, axis, shape);
            crate::elementwise::add_assign(
                &mut d[i * inner..(i + 1) * inner],
                &s[k * inner..(k + 1) * inner],
            );
        }
    });
}

/// Shape of `gather(x, axis, idx)`: `shape` with `axis` resized so the
/// output has `idx_len` elements.
#[track_caller]
pub fn gather_shape(shape: &[usize], axis: usize, idx_len: usize) -> Vec<usize> {
    let (outer, _, inner) = split_at_axis(shape, axis);
    let rest = outer * inner;
    assert!(
        rest > 0 && idx_len.is_multiple_of(rest),
        "gather: {idx_len} indices do not fill the output of {shape:?} resized on axis {axis}"
    );
    let mut s = shape.to_vec();
    s[axis] = idx_len / rest;
    s
}

/// PyTorch gather: `dst[o, j, i] = src[o, idx[o, j, i], i]` (`idx` and `dst`
/// share the output's shape; `src` has `shape`).
#[track_caller]
pub fn gather_into(dst: &mut [f32], src: &[f32], shape: &[usize], axis: usize, idx: &[usize]) {
    let out = gather_shape(shape, axis, idx.len());
    let (_, n, inner) = split_at_axis(shape, axis);
    let k = out[axis];
    assert!(
        src.len() == numel(shape) && dst.len() == idx.len(),
        "gather: buffers of {} and {} elements for {shape:?} and {} indices",
        src.len(),
        dst.len(),
        idx.len()
    );
    for (p, (d, &j)) in dst.iter_mut().zip(idx).enumerate() {
        check_index("gather", j, n, axis, shape);
        let (o, i) = (p / (k * inner), p % inner);
        *d = src[(o * n + j) * inner + i];
    }
}

/// `dst[o, idx[o, j, i], i] += g[o, j, i]`: gather's backward (PyTorch
/// `scatter_add`), accumulated in index order.
#[track_caller]
pub fn scatter_add(dst: &mut [f32], g: &[f32], shape: &[usize], axis: usize, idx: &[usize]) {
    let out = gather_shape(shape, axis, idx.len());
    let (_, n, inner) = split_at_axis(shape, axis);
    let k = out[axis];
    assert!(
        dst.len() == numel(shape) && g.len() == idx.len(),
        "scatter_add: buffers of {} and {} elements for {shape:?} and {} indices",
        dst.len(),
        g.len(),
        idx.len()
    );
    for (p, (&gv, &j)) in g.iter().zip(idx).enumerate() {
        check_index("scatter_add", j, n, axis, shape);
        let (o, i) = (p / (k * inner), p % inner);
        dst[(o * n + j) * inner + i] += gv;
    }
}

/// Embedding lookup: row `r` of `dst` (`[ids.len(), d]`) is row `ids[r]` of
/// `table` (`[V, d]`), or zeros when `ids[r] == padding`.
#[track_caller]
pub fn embedding_into(
    dst: &mut [f32],
    table: &[f32],
    d: usize,
    ids: &[usize],
    padding: Option<usize>,
) {
    let v = table.len().checked_div(d).unwrap_or(0);
    assert!(
        table.len() == v * d && dst.len() == ids.len() * d,
        "embedding: table of {} elements, row size {d}, {} ids, output of {}",
        table.len(),
        ids.len(),
        dst.len()
    );
    for (row, &id) in dst.chunks_exact_mut(d.max(1)).zip(ids) {
        assert!(
            id < v,
            "embedding: id {id} out of range for a table of {v} rows"
        );
        if Some(id) == padding {
            row.fill(0.0);
        } else {
            row.copy_from_slice(&table[id * d..(id + 1) * d]);
        }
    }
}

/// `dtable[ids[r]] += g[r]`, skipping the padding id (its row gets no gradient).
#[track_caller]
pub fn embedding_backward_acc(
    dtable: &mut [f32],
    g: &[f32],
    d: usize,
    ids: &[usize],
    padding: Option<usize>,
) {
    assert_eq!(
        g.len(),
        ids.len() * d,
        "embedding_backward: gradient length"
    );
    let v = dtable.len().checked_div(d).unwrap_or(0);
    for (row, &id) in g.chunks_exact(d.max(1)).zip(ids) {
        assert!(
            id < v,
            "embedding_backward: id {id} out of range for {v} rows"
        );
        if Some(id) != padding {
            crate::elementwise::add_assign(&mut dtable[id * d..(id + 1) * d], row);
        }
    }
}

/// Inverse of an axis permutation.
pub fn inverse_permutation(axes: &[usize]) -> Vec<usize> {
    let mut inv = vec![0; axes.len()];
    for (i, &a) in axes.iter().enumerate() {
        inv[a] = i;
    }
    inv
}

/// Check that `axes` permutes `0..rank`.
#[track_caller]
pub fn check_permutation(axes: &[usize], shape: &[usize]) {
    let r = shape.len();
    assert_eq!(axes.len(), r, "permute: {axes:?} for shape {shape:?}");
    let mut seen = vec![false; r];
    for &a in axes {
        assert!(
            a < r && !seen[a],
            "permute: {axes:?} is not a permutation of 0..{r} (shape {shape:?})"
        );
        seen[a] = true;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn iota(shape: &[usize]) -> Tensor {
        Tensor::from_vec(shape, (0..numel(shape)).map(|i| i as f32).collect())
    }

    #[test]
    fn max_abs_diff_counts_non_finite_values_as_infinitely_far() {
        let a = Tensor::from_vec(&[3], vec![1.0, 2.0, 3.0]);
        let b = Tensor::from_vec(&[3], vec![1.0, 2.5, 3.0]);
        assert_eq!(a.max_abs_diff(&b), 0.5);
        for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
            let c = Tensor::from_vec(&[3], vec![1.0, bad, 3.0]);
            assert_eq!(a.max_abs_diff(&c), f32::INFINITY, "{bad} vs a finite value");
            assert_eq!(c.max_abs_diff(&c), f32::INFINITY, "{bad} vs itself");
        }
    }

    #[test]
    fn permute_matches_index_formula() {
        let x = iota(&[2, 3, 4]);
        let y = x.permute(&[2, 0, 1]);
        assert_eq!(y.shape(), &[4, 2, 3]);
        for a in 0..2 {
            for b in 0..3 {
                for c in 0..4 {
                    assert_eq!(y.data()[c * 6 + a * 3 + b], x.data()[a * 12 + b * 4 + c]);
                }
            }
        }
        assert_eq!(y.permute(&[1, 2, 0]), x);
    }

    #[test]
    fn narrow_concat_round_trip() {
        let x = iota(&[2, 5, 3]);
        let a = x.narrow(1, 0, 2);
        let b = x.narrow(1, 2, 3);
        assert_eq!(Tensor::concat(&[&a, &b], 1), x);
    }

    #[test]
    fn index_select_picks_rows() {
        let x = iota(&[3, 2]);
        let y = x.index_select(0, &[2, 0, 2]);
        assert_eq!(y.data(), &[4.0, 5.0, 0.0, 1.0, 4.0, 5.0]);
    }

    #[test]
    fn broadcast_repeats_unit_dims() {
        let x = Tensor::from_vec(&[2, 1], vec![1.0, 2.0]);
        let y = x.broadcast_to(&[2, 3]);
        assert_eq!(y.data(), &[1.0, 1.0, 1.0, 2.0, 2.0, 2.0]);
    }

    #[test]
    fn gather_follows_pytorch_semantics() {
        // x [2, 3], gather along 1 with idx [[2, 0], [1, 1]].
        let x = iota(&[2, 3]);
        let y = x.gather(1, &[2, 0, 1, 1]);
        assert_eq!(y.shape(), &[2, 2]);
        assert_eq!(y.data(), &[2.0, 0.0, 4.0, 4.0]);
        // along 0 with idx [[1, 0, 1]]: out[0, i] = x[idx[i], i].
        let y = x.gather(0, &[1, 0, 1]);
        assert_eq!(y.shape(), &[1, 3]);
        assert_eq!(y.data(), &[3.0, 1.0, 5.0]);
        let mut d = vec![0.0; 6];
        scatter_add(&mut d, &[1.0, 2.0, 3.0, 4.0], &[2, 3], 1, &[2, 0, 1, 1]);
        assert_eq!(d, [2.0, 0.0, 1.0, 0.0, 7.0, 0.0]);
    }

    #[test]
    fn index_add_accumulates_repeats() {
        let mut d = vec![0.0; 6];
        index_add(
            &mut d,
            &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0],
            &[3, 2],
            0,
            &[2, 0, 2],
        );
        assert_eq!(d, [3.0, 4.0, 0.0, 0.0, 6.0, 8.0]);
    }

    #[test]
    fn embedding_zeroes_the_padding_row() {
        let t = iota(&[3, 2]);
        let mut out = vec![9.0; 6];
        embedding_into(&mut out, t.data(), 2, &[2, 0, 1], Some(0));
        assert_eq!(out, [4.0, 5.0, 0.0, 0.0, 2.0, 3.0]);
        let mut g = vec![0.0; 6];
        embedding_backward_acc(&mut g, &[1.0; 6], 2, &[2, 0, 2], Some(0));
        assert_eq!(g, [0.0, 0.0, 0.0, 0.0, 2.0, 2.0]);
    }

    #[test]
    fn narrow_kernels_are_adjoint() {
        let x = iota(&[2, 5, 3]);
        let mut part = vec![0.0; 2 * 2 * 3];
        narrow_into(&mut part, x.data(), x.shape(), 1, 2, 2);
        assert_eq!(part, x.narrow(1, 2, 2).into_vec());
        let mut back = vec![0.0; 30];
        narrow_backward_acc(&mut back, &part, x.shape(), 1, 2, 2);
        let mut again = vec![0.0; 12];
        narrow_acc(&mut again, &back, x.shape(), 1, 2, 2);
        assert_eq!(again, part);
        assert_eq!(back.iter().filter(|&&v| v != 0.0).count(), 12);
    }

    #[test]
    #[should_panic(expected = "reshape: cannot view")]
    fn reshape_checks_count() {
        let _ = iota(&[2, 3]).reshape(&[4]);
    }
}
