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
        let r = self.rank();
        assert_eq!(
            axes.len(),
            r,
            "permute: {axes:?} for shape {:?}",
            self.shape
        );
        let mut seen = vec![false; r];
        for &a in axes {
            assert!(
                a < r && !seen[a],
                "permute: {axes:?} is not a permutation of 0..{r}"
            );
            seen[a] = true;
        }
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
        let (outer, n, inner) = split_at_axis(&self.shape, axis);
        assert!(
            start + len <= n,
            "narrow: {start}..{} out of range for axis {axis} of {:?}",
            start + len,
            self.shape
        );
        let mut out = Vec::with_capacity(outer * len * inner);
        for o in 0..outer {
            let base = o * n * inner;
            out.extend_from_slice(&self.data[base + start * inner..base + (start + len) * inner]);
        }
        let mut shape = self.shape.clone();
        shape[axis] = len;
        Self::from_vec(&shape, out)
    }

    /// Concatenation along `axis`; all other dimensions must agree.
    #[track_caller]
    pub fn concat(parts: &[&Tensor], axis: usize) -> Self {
        assert!(!parts.is_empty(), "concat: no tensors");
        let first = parts[0].shape();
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
        let (outer, _, inner) = split_at_axis(first, axis);
        let mut out = Vec::with_capacity(outer * total * inner);
        for o in 0..outer {
            for p in parts {
                let len = p.dim(axis) * inner;
                out.extend_from_slice(&p.data[o * len..(o + 1) * len]);
            }
        }
        let mut shape = first.to_vec();
        shape[axis] = total;
        Self::from_vec(&shape, out)
    }

    /// Rows `idx` along `axis` (`out.shape[axis] = idx.len()`).
    #[track_caller]
    pub fn index_select(&self, axis: usize, idx: &[usize]) -> Self {
        let (outer, n, inner) = split_at_axis(&self.shape, axis);
        let mut out = Vec::with_capacity(outer * idx.len() * inner);
        for o in 0..outer {
            for &i in idx {
                assert!(
                    i < n,
                    "index_select: index {i} out of range for axis {axis} of {:?}",
                    self.shape
                );
                let b = (o * n + i) * inner;
                out.extend_from_slice(&self.data[b..b + inner]);
            }
        }
        let mut shape = self.shape.clone();
        shape[axis] = idx.len();
        Self::from_vec(&shape, out)
    }

    /// Explicit broadcast: repeat this tensor to `shape`, where each dimension
    /// of `self` is either equal to the target's or 1 (ranks must agree).
    #[track_caller]
    pub fn broadcast_to(&self, shape: &[usize]) -> Self {
        assert_eq!(
            self.rank(),
            shape.len(),
            "broadcast_to: rank of {:?} differs from {shape:?}",
            self.shape
        );
        for (&a, &b) in self.shape.iter().zip(shape) {
            assert!(
                a == b || a == 1,
                "broadcast_to: cannot broadcast {:?} to {shape:?}",
                self.shape
            );
        }
        let n = numel(shape);
        let mut out = Vec::with_capacity(n);
        let r = shape.len();
        let mut src_strides = vec![0usize; r];
        let mut s = 1;
        for d in (0..r).rev() {
            src_strides[d] = if self.shape[d] == 1 { 0 } else { s };
            s *= self.shape[d];
        }
        let mut idx = vec![0usize; r];
        for _ in 0..n {
            let off: usize = idx.iter().zip(&src_strides).map(|(i, s)| i * s).sum();
            out.push(self.data[off]);
            for d in (0..r).rev() {
                idx[d] += 1;
                if idx[d] < shape[d] {
                    break;
                }
                idx[d] = 0;
            }
        }
        Self::from_vec(shape, out)
    }

    /// Largest absolute difference to another tensor of the same shape.
    #[track_caller]
    pub fn max_abs_diff(&self, other: &Tensor) -> f32 {
        assert_eq!(self.shape, other.shape, "max_abs_diff: shapes differ");
        self.data
            .iter()
            .zip(&other.data)
            .map(|(a, b)| (a - b).abs())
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

#[cfg(test)]
mod tests {
    use super::*;

    fn iota(shape: &[usize]) -> Tensor {
        Tensor::from_vec(shape, (0..numel(shape)).map(|i| i as f32).collect())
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
    #[should_panic(expected = "reshape: cannot view")]
    fn reshape_checks_count() {
        let _ = iota(&[2, 3]).reshape(&[4]);
    }
}
