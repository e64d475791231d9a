//! A sum tree over sequence priorities, for proportional prioritised replay
//! with stratified sampling (Schaul et al. 2016, §3.3; R2D2 uses it per
//! sequence).
//!
//! Leaves hold priorities `p_i` (already raised to α by the caller); each
//! inner node holds the sum of its children, so the total is at the root and a
//! prefix-sum search descends in O(log n). Sums are f64 so that 1 000 updates
//! of small priorities do not drift.

/// A complete binary tree of f64 sums over `capacity` leaves.
#[derive(Clone, Debug)]
pub struct SumTree {
    capacity: usize,
    /// Number of leaves rounded up to a power of two.
    width: usize,
    /// `nodes[1]` is the root; leaf i is at `width + i`.
    nodes: Vec<f64>,
}

impl SumTree {
    /// # Panics
    /// If `capacity` is 0.
    pub fn new(capacity: usize) -> Self {
        assert!(capacity > 0, "SumTree::new: capacity must be > 0");
        let width = capacity.next_power_of_two();
        Self {
            capacity,
            width,
            nodes: vec![0.0; 2 * width],
        }
    }

    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Sum of all priorities.
    pub fn total(&self) -> f64 {
        self.nodes[1]
    }

    /// Priority of leaf `i`.
    pub fn get(&self, i: usize) -> f64 {
        self.nodes[self.width + i]
    }

    /// Set the priority of leaf `i`.
    ///
    /// # Panics
    /// If `i` is out of range or `p` is negative or not finite.
    #[track_caller]
    pub fn set(&mut self, i: usize, p: f64) {
        assert!(
            i < self.capacity,
            "SumTree::set: leaf {i} of {}",
            self.capacity
        );
        assert!(
            p.is_finite() && p >= 0.0,
            "SumTree::set: priority {p} must be finite and >= 0"
        );
        let mut n = self.width + i;
        self.nodes[n] = p;
        while n > 1 {
            n /= 2;
            self.nodes[n] = self.nodes[2 * n] + self.nodes[2 * n + 1];
        }
    }

    /// The leaf whose prefix-sum interval contains `mass` (0 ≤ mass < total).
    /// Leaves with zero priority are never returned while the total is > 0.
    pub fn find(&self, mass: f64) -> usize {
        let mut mass = mass.clamp(0.0, self.total());
        let mut n = 1;
        while n < self.width {
            let left = self.nodes[2 * n];
            // Go right when the mass is past the left subtree, or when the left
            // subtree is empty (guards the mass == total edge).
            if mass >= left && self.nodes[2 * n + 1] > 0.0 || left <= 0.0 {
                mass -= left;
                n = 2 * n + 1;
            } else {
                n *= 2;
            }
        }
        (n - self.width).min(self.capacity - 1)
    }

    /// Stratified sample: the total is cut into `k` equal segments and one
    /// leaf is drawn uniformly within each (`u[j]` in [0, 1) per segment).
    pub fn sample_stratified(&self, u: &[f64]) -> Vec<usize> {
        let k = u.len() as f64;
        let seg = self.total() / k;
        u.iter()
            .enumerate()
            .map(|(j, &uj)| self.find((j as f64 + uj) * seg))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn inner_nodes_hold_sums_after_updates() {
        let mut t = SumTree::new(5);
        for (i, p) in [1.0, 2.0, 0.0, 4.0, 0.5].into_iter().enumerate() {
            t.set(i, p);
        }
        assert_eq!(t.total(), 7.5);
        t.set(1, 0.25);
        assert_eq!(t.total(), 5.75);
        assert_eq!(t.find(0.0), 0);
        assert_eq!(t.find(1.1), 1);
        // Leaf 2 has zero priority and is skipped.
        assert_eq!(t.find(1.25), 3);
        assert_eq!(t.find(5.7499), 4);
        assert_eq!(t.find(5.75), 4);
    }

    #[test]
    fn sampling_frequencies_follow_priorities() {
        let mut t = SumTree::new(7);
        let ps = [1.0, 3.0, 0.0, 2.0, 6.0, 0.5, 1.5];
        for (i, &p) in ps.iter().enumerate() {
            t.set(i, p);
        }
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let mut counts = [0usize; 7];
        let n = 200_000;
        for _ in 0..n / 8 {
            let u: Vec<f64> = (0..8).map(|_| rng.random::<f64>()).collect();
            for i in t.sample_stratified(&u) {
                counts[i] += 1;
            }
        }
        let total: f64 = ps.iter().sum();
        for (i, &p) in ps.iter().enumerate() {
            let want = p / total;
            let got = counts[i] as f64 / n as f64;
            assert!((got - want).abs() < 0.01, "leaf {i}: {got} vs {want}");
        }
        assert_eq!(counts[2], 0);
    }
}
