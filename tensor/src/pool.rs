//! A buffer pool keyed by length.
//!
//! Writing fresh pages costs ~75 ms per 256 MiB on our machines, so hot loops
//! must not allocate a new `Vec` per op per step. The autodiff tape returns the
//! buffers of its nodes here on `clear()` and takes them back for new nodes.

use std::collections::HashMap;

/// Free `Vec<f32>` buffers grouped by exact length.
#[derive(Default, Debug)]
pub struct Pool {
    free: HashMap<usize, Vec<Vec<f32>>>,
    held: usize,
}

impl Pool {
    pub fn new() -> Self {
        Self::default()
    }

    /// A buffer of `len` elements whose contents are unspecified (old data).
    /// Use only when the caller overwrites every element.
    pub fn take_uninit(&mut self, len: usize) -> Vec<f32> {
        self.reuse(len).unwrap_or_else(|| vec![0.0; len])
    }

    /// A held buffer of `len` elements, if there is one.
    fn reuse(&mut self, len: usize) -> Option<Vec<f32>> {
        let b = self.free.get_mut(&len)?.pop()?;
        self.held -= len;
        Some(b)
    }

    /// A buffer of `len` zeros: a fresh allocation is zero already, a reused
    /// one is zeroed (on the threads when it is large).
    pub fn take_zeroed(&mut self, len: usize) -> Vec<f32> {
        let Some(mut b) = self.reuse(len) else {
            return vec![0.0; len];
        };
        crate::par::fill(&mut b, 0.0);
        b
    }

    /// A tensor of `shape` with unspecified contents, backed by a pooled buffer.
    pub fn tensor_uninit(&mut self, shape: &[usize]) -> crate::Tensor {
        let n = crate::tensor::numel(shape);
        crate::Tensor::from_vec(shape, self.take_uninit(n))
    }

    /// A tensor of zeros of `shape`, backed by a pooled buffer.
    pub fn tensor_zeroed(&mut self, shape: &[usize]) -> crate::Tensor {
        let n = crate::tensor::numel(shape);
        crate::Tensor::from_vec(shape, self.take_zeroed(n))
    }

    /// Give a buffer back for reuse.
    pub fn put(&mut self, buf: Vec<f32>) {
        let len = buf.len();
        if len == 0 {
            return;
        }
        self.held += len;
        self.free.entry(len).or_default().push(buf);
    }

    /// Number of f32 elements currently held.
    pub fn held_elements(&self) -> usize {
        self.held
    }

    /// Drop every held buffer.
    pub fn clear(&mut self) {
        self.free.clear();
        self.held = 0;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reuses_buffers_of_the_same_length() {
        let mut p = Pool::new();
        let mut b = p.take_uninit(10);
        b[3] = 7.0;
        let ptr = b.as_ptr();
        p.put(b);
        assert_eq!(p.held_elements(), 10);
        let c = p.take_zeroed(10);
        assert_eq!(c.as_ptr(), ptr);
        assert!(c.iter().all(|&x| x == 0.0));
        assert_eq!(p.held_elements(), 0);
    }
}
