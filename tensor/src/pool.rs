//! A buffer pool keyed by length.
//!
//! Writing fresh pages costs ~75 ms per 256 MiB on our machines, so hot loops
//! must not allocate a new `Vec` per op per step. The autodiff tape returns the
//! buffers of its nodes here on `clear()` and takes them back for new nodes.
//!
//! The tape also returns buffers that never came from the pool: its inputs
//! (a batch built by the caller), the seed of a backward pass, and the
//! results of ops that allocate for themselves. Kept without limit, those
//! would grow the pool by the same amount every cycle (a leak of ~6 MB per
//! LSTM bench iteration). So the pool works in cycles, which the tape ends on
//! each `clear()`: [`Pool::end_cycle`] keeps, for each length, no more
//! buffers than were taken in the busier of the last two cycles, and frees
//! the rest. Freed memory stays in the process heap (`ether::alloc`), where
//! the caller's next allocations find it.

use std::collections::HashMap;

/// Free `Vec<f32>` buffers grouped by exact length.
#[derive(Default, Debug)]
pub struct Pool {
    free: HashMap<usize, Vec<Vec<f32>>>,
    held: usize,
    /// Buffers of each length taken since the last [`Pool::end_cycle`].
    taken: HashMap<usize, usize>,
    /// The same count for the cycle before.
    taken_before: HashMap<usize, usize>,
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

    /// A held buffer of `len` elements, if there is one. Counts the take
    /// either way.
    fn reuse(&mut self, len: usize) -> Option<Vec<f32>> {
        *self.taken.entry(len).or_default() += 1;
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

    /// Ends a cycle of use (the tape calls it on `clear()`, after taking its
    /// buffers back): for each length, keeps as many held buffers as were
    /// taken in this cycle or the one before, whichever is more, and frees
    /// the others. A pool that is never cycled keeps everything.
    pub fn end_cycle(&mut self) {
        let (now, before) = (&self.taken, &self.taken_before);
        let mut held = 0;
        self.free.retain(|len, bufs| {
            let keep = now
                .get(len)
                .copied()
                .unwrap_or(0)
                .max(before.get(len).copied().unwrap_or(0));
            bufs.truncate(keep);
            held += len * bufs.len();
            !bufs.is_empty()
        });
        self.held = held;
        self.taken_before = std::mem::take(&mut self.taken);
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

    #[test]
    fn a_cycle_keeps_only_what_was_taken() {
        let mut p = Pool::new();
        // every cycle takes two buffers of 8 and is handed back three more
        // that came from outside (inputs): the pool must not grow
        for cycle in 0..5 {
            let a = p.take_uninit(8);
            let b = p.take_zeroed(8);
            for buf in [a, b, vec![1.0; 8], vec![2.0; 8], vec![3.0; 16]] {
                p.put(buf);
            }
            p.end_cycle();
            assert_eq!(p.held_elements(), 2 * 8, "cycle {cycle}");
        }
        // a quieter cycle keeps the busier cycle's buffers once more...
        p.put(vec![0.0; 8]);
        p.end_cycle();
        assert_eq!(p.held_elements(), 2 * 8);
        // ...and then drops them
        p.end_cycle();
        assert_eq!(p.held_elements(), 0);
    }

    #[test]
    fn an_uncycled_pool_keeps_everything() {
        let mut p = Pool::new();
        for _ in 0..3 {
            p.put(vec![0.0; 4]);
        }
        assert_eq!(p.held_elements(), 12);
    }
}
