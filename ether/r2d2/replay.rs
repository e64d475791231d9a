//! Sequence replay for R2D2 (spec §6): per-actor sequence deques feeding a
//! FIFO buffer of fixed-length sequences with sum-tree priorities.
//!
//! A [`Transition`] is one actor step with everything the learner needs to
//! replay it: the stacked observation (u8, as rendered), the per-step extra
//! inputs (goal ids, previous action and reward), the action, the stored
//! feedback and the done flag, plus the recurrent state the actor used at
//! that step. Each actor's [`SequenceDeque`] keeps its last `unroll`
//! transitions; once full it commits a sequence every `unroll − overlap`
//! pushes (sequences cross episode boundaries). A committed sequence stores
//! the recurrent state of its first step; inside it the learner resets the
//! state to zero after every `done`.

use super::sum_tree::SumTree;
use crate::config::IsWeights;
use std::collections::VecDeque;

/// Goal tokens per step (spec §2).
pub const GOAL_LEN: usize = 10;

/// One stored actor step.
#[derive(Clone, Debug)]
pub struct Transition {
    /// Stacked frames `[C, H, W]` as bytes (0–255).
    pub obs: Vec<u8>,
    pub goal: [u8; GOAL_LEN],
    pub prev_action: u8,
    pub prev_reward: f32,
    pub action: u8,
    /// Feedback stored for learning (spec §3.2), not the env reward.
    pub reward: f32,
    pub done: bool,
    /// Recurrent state `(h, c)` the actor used for this step.
    pub state_h: Vec<f32>,
    pub state_c: Vec<f32>,
}

/// A fixed-length run of transitions of one actor.
#[derive(Clone, Debug)]
pub struct Sequence {
    pub steps: Vec<Transition>,
}

/// One actor's last `unroll` transitions.
#[derive(Clone, Debug)]
pub struct SequenceDeque {
    unroll: usize,
    period: usize,
    buf: VecDeque<Transition>,
    since_commit: usize,
    committed_once: bool,
}

impl SequenceDeque {
    /// # Panics
    /// If `overlap >= unroll`.
    pub fn new(unroll: usize, overlap: usize) -> Self {
        assert!(
            overlap < unroll,
            "SequenceDeque: overlap {overlap} >= unroll {unroll}"
        );
        Self {
            unroll,
            period: unroll - overlap,
            buf: VecDeque::with_capacity(unroll + 1),
            since_commit: 0,
            committed_once: false,
        }
    }

    /// Push a transition; returns a sequence when one is due.
    pub fn push(&mut self, t: Transition) -> Option<Sequence> {
        if self.buf.len() == self.unroll {
            self.buf.pop_front();
        }
        self.buf.push_back(t);
        self.since_commit += 1;
        let due = if self.committed_once {
            self.since_commit >= self.period
        } else {
            self.buf.len() == self.unroll
        };
        if due && self.buf.len() == self.unroll {
            self.committed_once = true;
            self.since_commit = 0;
            Some(Sequence {
                steps: self.buf.iter().cloned().collect(),
            })
        } else {
            None
        }
    }

    pub fn len(&self) -> usize {
        self.buf.len()
    }

    /// The buffered transitions, the pushes since the last commit and whether
    /// a sequence was committed yet (what a checkpoint saves).
    pub fn parts(&self) -> (&VecDeque<Transition>, usize, bool) {
        (&self.buf, self.since_commit, self.committed_once)
    }

    /// Restore what [`SequenceDeque::parts`] returned.
    pub fn restore(
        &mut self,
        buf: VecDeque<Transition>,
        since_commit: usize,
        committed_once: bool,
    ) {
        self.buf = buf;
        self.since_commit = since_commit;
        self.committed_once = committed_once;
    }

    pub fn is_empty(&self) -> bool {
        self.buf.is_empty()
    }
}

/// A sampled batch: slot indices and their importance-sampling weights.
#[derive(Clone, Debug)]
pub struct SampledBatch {
    pub slots: Vec<usize>,
    pub weights: Vec<f32>,
}

/// FIFO sequence buffer with proportional priorities.
#[derive(Clone, Debug)]
pub struct Replay {
    slots: Vec<Option<Sequence>>,
    next: usize,
    len: usize,
    tree: SumTree,
    max_priority: f64,
    is_exponent: f64,
    is_weights: IsWeights,
}

impl Replay {
    /// # Panics
    /// If `capacity` is 0.
    pub fn new(capacity: usize, is_exponent: f64, is_weights: IsWeights) -> Self {
        Self {
            slots: vec![None; capacity],
            next: 0,
            len: 0,
            tree: SumTree::new(capacity),
            max_priority: 1.0,
            is_exponent,
            is_weights,
        }
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    pub fn capacity(&self) -> usize {
        self.slots.len()
    }

    /// Store a sequence with the running max priority, overwriting the oldest.
    pub fn push(&mut self, seq: Sequence) -> usize {
        let slot = self.next;
        self.slots[slot] = Some(seq);
        self.tree.set(slot, self.max_priority);
        self.next = (self.next + 1) % self.slots.len();
        self.len = (self.len + 1).min(self.slots.len());
        slot
    }

    /// The sequence in `slot`.
    ///
    /// # Panics
    /// If the slot is empty.
    pub fn get(&self, slot: usize) -> &Sequence {
        self.slots[slot].as_ref().expect("Replay::get: empty slot")
    }

    /// Stratified proportional sample of `u.len()` slots (`u[j]` uniform in [0, 1)).
    ///
    /// # Panics
    /// If the buffer is empty.
    pub fn sample(&self, u: &[f64]) -> SampledBatch {
        assert!(self.len > 0, "Replay::sample: empty buffer");
        let slots = self.tree.sample_stratified(u);
        let n = self.len as f64;
        let total = self.tree.total();
        let mut weights: Vec<f64> = slots
            .iter()
            .map(|&s| {
                let p = self.tree.get(s);
                match self.is_weights {
                    IsWeights::Original => (n * p).powf(-self.is_exponent),
                    IsWeights::Normalised => (n * p / total).powf(-self.is_exponent),
                }
            })
            .collect();
        if self.is_weights == IsWeights::Normalised {
            let max = weights.iter().cloned().fold(0.0, f64::max);
            for w in &mut weights {
                *w /= max;
            }
        }
        SampledBatch {
            slots,
            weights: weights.into_iter().map(|w| w as f32).collect(),
        }
    }

    /// Set new priorities after a learner update.
    pub fn update_priorities(&mut self, slots: &[usize], priorities: &[f64]) {
        for (&s, &p) in slots.iter().zip(priorities) {
            self.tree.set(s, p);
            self.max_priority = self.max_priority.max(p);
        }
    }

    pub fn priority(&self, slot: usize) -> f64 {
        self.tree.get(slot)
    }

    /// Every slot, the next slot to write, and the running max priority
    /// (with [`Replay::priority`], what a checkpoint saves).
    pub fn parts(&self) -> (&[Option<Sequence>], usize, f64) {
        (&self.slots, self.next, self.max_priority)
    }

    /// Restore slots, their priorities, the write position and the running
    /// max priority. The sum tree recomputes every inner sum from its
    /// children, so the restored tree is bit-identical to the saved one.
    ///
    /// # Panics
    /// If the lengths differ from the capacity.
    #[track_caller]
    pub fn restore(
        &mut self,
        slots: Vec<Option<Sequence>>,
        priorities: &[f64],
        next: usize,
        max_priority: f64,
    ) {
        assert!(
            slots.len() == self.slots.len() && priorities.len() == self.slots.len(),
            "Replay::restore: {} slots and {} priorities for capacity {}",
            slots.len(),
            priorities.len(),
            self.slots.len()
        );
        self.len = slots.iter().filter(|s| s.is_some()).count();
        self.slots = slots;
        for (i, &p) in priorities.iter().enumerate() {
            self.tree.set(i, p);
        }
        self.next = next;
        self.max_priority = max_priority;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tr(i: usize) -> Transition {
        Transition {
            obs: vec![i as u8; 4],
            goal: [0; GOAL_LEN],
            prev_action: 0,
            prev_reward: 0.0,
            action: (i % 7) as u8,
            reward: i as f32,
            done: i % 5 == 4,
            state_h: vec![i as f32],
            state_c: vec![-(i as f32)],
        }
    }

    #[test]
    fn deque_commits_first_when_full_then_every_period() {
        let mut d = SequenceDeque::new(4, 2);
        let mut commits = vec![];
        for i in 0..10 {
            if let Some(s) = d.push(tr(i)) {
                commits.push(
                    s.steps
                        .iter()
                        .map(|t| t.reward as usize)
                        .collect::<Vec<_>>(),
                );
            }
        }
        assert_eq!(
            commits,
            vec![
                vec![0, 1, 2, 3],
                vec![2, 3, 4, 5],
                vec![4, 5, 6, 7],
                vec![6, 7, 8, 9]
            ]
        );
    }

    #[test]
    fn replay_is_fifo_and_weights_follow_the_formulas() {
        let mut r = Replay::new(3, 0.6, IsWeights::Original);
        for i in 0..4 {
            let slot = r.push(Sequence { steps: vec![tr(i)] });
            assert_eq!(slot, i % 3);
        }
        assert_eq!(r.len(), 3);
        // Slot 0 now holds sequence 3 (the oldest, 0, was overwritten).
        assert_eq!(r.get(0).steps[0].reward, 3.0);
        r.update_priorities(&[0, 1, 2], &[2.0, 1.0, 1.0]);
        let b = r.sample(&[0.1]);
        assert_eq!(b.slots, vec![0]);
        let want = (3.0f64 * 2.0).powf(-0.6) as f32;
        assert!((b.weights[0] - want).abs() < 1e-7);
        // A new sequence enters at the running max priority.
        let s = r.push(Sequence { steps: vec![tr(9)] });
        assert_eq!(r.priority(s), 2.0);

        let mut r = Replay::new(3, 0.6, IsWeights::Normalised);
        for i in 0..3 {
            r.push(Sequence { steps: vec![tr(i)] });
        }
        r.update_priorities(&[0, 1, 2], &[2.0, 1.0, 1.0]);
        let b = r.sample(&[0.0, 0.5, 0.99]);
        // Strata of a total 4: [0, 4/3) → slot 0, [4/3, 8/3) → slot 1 (mass 2.0), [8/3, 4) → slot 2.
        assert_eq!(b.slots, vec![0, 1, 2]);
        let max_w = b.weights.iter().cloned().fold(0.0, f32::max);
        assert!((max_w - 1.0).abs() < 1e-6);
        assert!(b.weights[0] < b.weights[1]);
    }
}
