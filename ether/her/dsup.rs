//! D_sup, the instruction generator's dataset (spec §3.3, §6): (observation,
//! goal) pairs split into a training side (FIFO, prioritised sampling with
//! priority = per-item loss) and a validation side (every n-th positive
//! pair; FIFO or frozen once full). HIGhER++'s negatives go to the training
//! side only. Observations are kept as bytes (the env's values are exactly
//! `v / 255`).
//!
//! To add a field to an item, extend [`SupItem`] and the snapshot code in
//! `her/agent.rs`.

use crate::env::tokenizer::GOAL_LEN;
use crate::r2d2::sum_tree::SumTree;

/// One (observation, goal) pair.
#[derive(Clone, Debug, PartialEq)]
pub struct SupItem {
    pub obs: Vec<u8>,
    pub goal: [u32; GOAL_LEN],
}

/// The two splits and the sampler.
#[derive(Clone, Debug)]
pub struct SupData {
    pub train_capacity: usize,
    pub val_capacity: usize,
    pub val_every: usize,
    pub val_frozen: bool,
    alpha: f64,
    beta: f64,
    train: Vec<SupItem>,
    train_head: usize,
    tree: SumTree,
    max_priority: f64,
    val: Vec<SupItem>,
    val_head: usize,
    /// Positive pairs seen (decides the validation split).
    positives: u64,
}

/// Everything [`SupData`] holds, for checkpoints.
#[derive(Clone, Debug, PartialEq)]
pub struct SupParts {
    pub train: Vec<SupItem>,
    pub train_head: usize,
    pub priorities: Vec<f64>,
    pub max_priority: f64,
    pub val: Vec<SupItem>,
    pub val_head: usize,
    pub positives: u64,
}

fn push_ring(v: &mut Vec<SupItem>, head: &mut usize, cap: usize, item: SupItem) -> usize {
    if v.len() < cap {
        v.push(item);
        v.len() - 1
    } else {
        let s = *head;
        v[s] = item;
        *head = (s + 1) % cap;
        s
    }
}

impl SupData {
    /// # Panics
    /// If a capacity or `val_every` is 0.
    pub fn new(
        train_capacity: usize,
        val_capacity: usize,
        val_every: usize,
        val_frozen: bool,
        alpha: f64,
        beta: f64,
    ) -> Self {
        assert!(train_capacity > 0 && val_capacity > 0 && val_every > 0);
        Self {
            train_capacity,
            val_capacity,
            val_every,
            val_frozen,
            alpha,
            beta,
            train: Vec::new(),
            train_head: 0,
            tree: SumTree::new(train_capacity),
            max_priority: 1.0,
            val: Vec::new(),
            val_head: 0,
            positives: 0,
        }
    }

    /// Pairs on both sides.
    pub fn len(&self) -> usize {
        self.train.len() + self.val.len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn train_len(&self) -> usize {
        self.train.len()
    }

    pub fn val(&self) -> &[SupItem] {
        &self.val
    }

    pub fn train_item(&self, i: usize) -> &SupItem {
        &self.train[i]
    }

    /// A success pair: every `val_every`-th goes to validation (unless the
    /// frozen validation side is full), the rest to training.
    pub fn add_positive(&mut self, item: SupItem) {
        self.positives += 1;
        let to_val = self.positives.is_multiple_of(self.val_every as u64)
            && !(self.val_frozen && self.val.len() == self.val_capacity);
        if to_val {
            push_ring(&mut self.val, &mut self.val_head, self.val_capacity, item);
        } else {
            self.add_train(item);
        }
    }

    /// A pair for the training side only (HIGhER++ negatives), at the
    /// running max priority.
    pub fn add_train(&mut self, item: SupItem) {
        let s = push_ring(
            &mut self.train,
            &mut self.train_head,
            self.train_capacity,
            item,
        );
        self.tree.set(s, self.max_priority);
    }

    /// Stratified prioritised sample (`u[j]` uniform in [0, 1)): slots and
    /// importance weights `(N·P(i))^(−β) / max_j w_j`.
    ///
    /// # Panics
    /// If the training side is empty.
    pub fn sample(&self, u: &[f64]) -> (Vec<usize>, Vec<f32>) {
        assert!(
            !self.train.is_empty(),
            "SupData::sample: empty training side"
        );
        let n = self.train.len();
        // Float rounding in the tree walk could land on an unfilled leaf.
        let slots: Vec<usize> = self
            .tree
            .sample_stratified(u)
            .into_iter()
            .map(|s| s.min(n - 1))
            .collect();
        let total = self.tree.total();
        let w: Vec<f64> = slots
            .iter()
            .map(|&s| (n as f64 * self.tree.get(s) / total).powf(-self.beta))
            .collect();
        let max = w.iter().cloned().fold(0.0, f64::max);
        (slots, w.iter().map(|&x| (x / max) as f32).collect())
    }

    /// New priorities `(loss + 1e-6)^α` of the sampled slots.
    pub fn update_priorities(&mut self, slots: &[usize], losses: &[f64]) {
        for (&s, &l) in slots.iter().zip(losses) {
            let p = (l.max(0.0) + 1e-6).powf(self.alpha);
            self.tree.set(s, p);
            self.max_priority = self.max_priority.max(p);
        }
    }

    /// Snapshot of the contents.
    pub fn parts(&self) -> SupParts {
        SupParts {
            train: self.train.clone(),
            train_head: self.train_head,
            priorities: (0..self.train_capacity).map(|i| self.tree.get(i)).collect(),
            max_priority: self.max_priority,
            val: self.val.clone(),
            val_head: self.val_head,
            positives: self.positives,
        }
    }

    /// Restore what [`SupData::parts`] returned.
    ///
    /// # Panics
    /// If the sizes do not fit the capacities (the caller checks file data first).
    pub fn restore(&mut self, p: SupParts) {
        assert!(
            p.train.len() <= self.train_capacity
                && p.val.len() <= self.val_capacity
                && p.priorities.len() == self.train_capacity
        );
        for (i, &x) in p.priorities.iter().enumerate() {
            self.tree.set(i, x);
        }
        self.train = p.train;
        self.train_head = p.train_head;
        self.max_priority = p.max_priority;
        self.val = p.val;
        self.val_head = p.val_head;
        self.positives = p.positives;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn item(i: u8) -> SupItem {
        SupItem {
            obs: vec![i; 3],
            goal: [i as u32; GOAL_LEN],
        }
    }

    #[test]
    fn every_fifth_positive_validates_and_frozen_side_stays() {
        let mut d = SupData::new(4, 2, 5, true, 0.7, 0.4);
        for i in 0..20 {
            d.add_positive(item(i));
        }
        // positives 5 and 10 filled validation; 15 and 20 went to training
        assert_eq!(d.val(), &[item(4), item(9)]);
        assert_eq!(d.train_len(), 4);
        let mut f = SupData::new(40, 2, 5, false, 0.7, 0.4);
        for i in 0..20 {
            f.add_positive(item(i));
        }
        // FIFO: 15 overwrote 5, 20 overwrote 10
        assert_eq!(f.val(), &[item(14), item(19)]);
        assert_eq!(f.train_len(), 16);
    }

    #[test]
    fn priorities_steer_sampling_and_weights() {
        let mut d = SupData::new(3, 1, 100, true, 1.0, 0.4);
        for i in 0..3 {
            d.add_train(item(i));
        }
        d.update_priorities(&[0, 1, 2], &[1.0, 0.0, 3.0]);
        let (s, w) = d.sample(&[0.5, 0.5, 0.5, 0.5]);
        // total ≈ 4: strata of 1 each → slot 0, then slot 2 three times
        assert_eq!(s, vec![0, 2, 2, 2]);
        assert!(w[0] == 1.0 && w[1] < 1.0);
        let back = d.parts();
        let mut e = SupData::new(3, 1, 100, true, 1.0, 0.4);
        e.restore(back.clone());
        assert_eq!(e.parts(), back);
    }
}
