//! Metrics of the referential game (spec §5.4, §8): message length from
//! the greedy ids, the listener's decision at that length, accuracy, the
//! length histogram, per-position token entropy of the greedy ids, and the
//! Any/All-Colour, Any/All-Shape, Any/All-Object alignment of utterances with
//! the symbolic view of the same frame, and the look-alike ceiling (how
//! accurate a listener can be when it must guess among candidates it cannot
//! tell apart: the same greedy message, or the same frame). To add a metric: a function over ids
//! / views here, a field in [`Alignment`] or a key where the CLI logs.

use crate::env::tokenizer::{Tokenizer, EOS, GOAL_LEN, VOCAB};
use crate::env::view::VIEW_BYTES;
use crate::env::world::{Color, Kind};

/// `len = 1 + index of the first EoS` (10 if none).
pub fn message_length(ids: &[u32; GOAL_LEN]) -> usize {
    ids.iter()
        .position(|&w| w == EOS)
        .map_or(GOAL_LEN, |k| k + 1)
}

/// argmax_i s_{len, i} for each game of scores [G, 10, N] (row-major data).
pub fn decisions(scores: &[f32], n: usize, ids: &[[u32; GOAL_LEN]]) -> Vec<usize> {
    ids.iter()
        .enumerate()
        .map(|(g, row)| {
            let l = message_length(row) - 1;
            let s = &scores[(g * GOAL_LEN + l) * n..][..n];
            crate::rg::speaker::argmax(s)
        })
        .collect()
}

/// Counts of message lengths 1..=10 (index 0 = length 1).
pub fn length_histogram(ids: &[[u32; GOAL_LEN]]) -> [usize; GOAL_LEN] {
    let mut h = [0; GOAL_LEN];
    for row in ids {
        h[message_length(row) - 1] += 1;
    }
    h
}

/// Entropy (nats) of the greedy token distribution at each position over the batch.
pub fn position_entropy(ids: &[[u32; GOAL_LEN]]) -> [f64; GOAL_LEN] {
    let mut e = [0.0; GOAL_LEN];
    for (l, el) in e.iter_mut().enumerate() {
        let mut c = [0usize; VOCAB];
        for row in ids {
            c[row[l] as usize] += 1;
        }
        let n = ids.len() as f64;
        *el = c
            .iter()
            .filter(|&&k| k > 0)
            .map(|&k| {
                let p = k as f64 / n;
                -p * p.ln()
            })
            .sum();
    }
    e
}

/// `ln C(n, r)` (0 for r = 0); `r` is a distractor count, so small.
fn ln_choose(n: usize, r: usize) -> f64 {
    (0..r).map(|i| ((n - i) as f64 / (r - i) as f64).ln()).sum()
}

/// `E[1 / (1 + X)]`, where X counts a target's look-alikes among `k`
/// distractors drawn uniformly without replacement from `others` slots of
/// which `alike` are look-alikes (hypergeometric X): the accuracy on that
/// target of a listener that tells every other candidate apart and guesses
/// uniformly among the look-alikes. 1 when nothing looks alike,
/// `1 / (k + 1)` when everything does.
///
/// # Panics
/// If `alike > others` or `k > others`.
#[track_caller]
pub fn lookalike_ceiling(alike: usize, others: usize, k: usize) -> f64 {
    assert!(
        alike <= others && k <= others,
        "lookalike_ceiling: {alike} look-alikes and {k} distractors among {others} slots"
    );
    let total = ln_choose(others, k);
    let lo = k.saturating_sub(others - alike);
    (lo..=k.min(alike))
        .map(|x| {
            let p = (ln_choose(alike, x) + ln_choose(others - alike, k - x) - total).exp();
            p / (1 + x) as f64
        })
        .sum()
}

/// The mean [`lookalike_ceiling`] over the members of classes of look-alikes
/// of the given `sizes`, the distractors drawn from all members but the
/// target (`Σ sizes − 1` slots; `k` is capped there).
pub fn class_ceiling(sizes: impl IntoIterator<Item = usize> + Clone, k: usize) -> f64 {
    let n: usize = sizes.clone().into_iter().sum();
    if n < 2 {
        return 1.0;
    }
    let k = k.min(n - 1);
    sizes
        .into_iter()
        .map(|c| c as f64 * lookalike_ceiling(c - 1, n - 1, k))
        .sum::<f64>()
        / n as f64
}

/// Alignment hit counts (spec §8); percentages via [`Alignment::percent`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Alignment {
    /// Samples with at least one visible entity (the denominator).
    pub samples: usize,
    pub any_colour: usize,
    pub all_colour: usize,
    pub any_shape: usize,
    pub all_shape: usize,
    pub any_object: usize,
    pub all_object: usize,
}

impl Alignment {
    /// Add one utterance (ids) and the symbolic view of its stimulus.
    pub fn add(&mut self, tok: &Tokenizer, ids: &[u32], view: &[u8; VIEW_BYTES]) {
        let words: Vec<&str> = ids.iter().map(|&w| tok.word(w)).collect();
        let has = |w: &str| words.contains(&w);
        let objs: Vec<(&str, &str)> = view
            .chunks_exact(3)
            .filter(|c| c[0] > 3)
            .filter_map(|c| {
                let k = Kind::from_idx(c[0])?;
                let col = Color::from_idx(c[1])?;
                Some((col.name(), k.name()))
            })
            .collect();
        if objs.is_empty() {
            return;
        }
        self.samples += 1;
        let u = usize::from;
        self.any_colour += u(objs.iter().any(|o| has(o.0)));
        self.all_colour += u(objs.iter().all(|o| has(o.0)));
        self.any_shape += u(objs.iter().any(|o| has(o.1)));
        self.all_shape += u(objs.iter().all(|o| has(o.1)));
        self.any_object += u(objs.iter().any(|o| has(o.0) && has(o.1)));
        self.all_object += u(objs.iter().all(|o| has(o.0) && has(o.1)));
    }

    /// `(name, hits / samples × 100)` for the six metrics (0 with no samples).
    pub fn percent(&self) -> [(&'static str, f64); 6] {
        let p = |h: usize| {
            if self.samples == 0 {
                0.0
            } else {
                100.0 * h as f64 / self.samples as f64
            }
        };
        [
            ("any_colour", p(self.any_colour)),
            ("all_colour", p(self.all_colour)),
            ("any_shape", p(self.any_shape)),
            ("all_shape", p(self.all_shape)),
            ("any_object", p(self.any_object)),
            ("all_object", p(self.all_object)),
        ]
    }
}
