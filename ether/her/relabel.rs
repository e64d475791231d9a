//! The pure pieces of hindsight relabelling (spec §3.6, §7.3–7.9): cut
//! points of `final` / `future-k`, the four reward predicates on values
//! already computed (decoded goals, listener scores, picked objects), the
//! env oracle, and building a relabelled copy of an episode with its
//! feedbacks (§3.2).
//!
//! Nothing here runs a network: [`crate::her::agent`] decodes and scores,
//! then calls these, so each rule is testable on constructed inputs. To add
//! a predicate, add a [`Predicate`] arm in the agent and a function here.

use crate::config::FeedbackConfig;
use crate::env::mission::Description;
use crate::env::tokenizer::{Tokenizer, EOS, GOAL_LEN};
use crate::env::world::{Color, Kind, Obj};
use crate::r2d2::feedback::feedbacks;
use crate::r2d2::replay::Transition;
use crate::rg::metrics::message_length;
use rand::seq::index::sample;
use rand::Rng;
use std::collections::HashSet;

pub use super::config::Predicate;

/// Cut points of one episode of `len` steps: `final` → `[len − 1]`;
/// `future-k` → up to `k` distinct steps, the first always `len − 1`, the
/// others uniform without replacement from `0..len − 1` (spec §7.9).
///
/// # Panics
/// If `len == 0` or `k == 0`.
#[track_caller]
pub fn cut_points<R: Rng + ?Sized>(len: usize, k: usize, future: bool, rng: &mut R) -> Vec<usize> {
    assert!(len > 0 && k > 0, "cut_points: len {len}, k {k}");
    let mut cuts = vec![len - 1];
    if future {
        let extra = (k - 1).min(len - 1);
        cuts.extend(sample(rng, len - 1, extra));
    }
    cuts
}

/// The env's ground truth for relabelled goals: a goal (token ids, as the
/// tokenizer encodes missions, truncation included) describes an object iff
/// it is the encoding of a mission whose description fits the object.
#[derive(Clone, Debug)]
pub struct Oracle {
    /// Per object (kind 0..3 × colour 0..6), the goal encodings describing it.
    goals: Vec<HashSet<[u32; GOAL_LEN]>>,
}

fn obj_index(o: Obj) -> Option<usize> {
    let k = Kind::PICKABLE.iter().position(|&k| k == o.kind)?;
    let c = Color::ALL.iter().position(|&c| c == o.color)?;
    Some(k * Color::ALL.len() + c)
}

impl Oracle {
    /// Every mission string the level can produce, encoded with `tok`.
    pub fn new(tok: &Tokenizer) -> Self {
        let mut goals = vec![HashSet::new(); Kind::PICKABLE.len() * Color::ALL.len()];
        for m in crate::env::mission::Mission::all_strings() {
            let (d, _) = Description::parse(&m).expect("all_strings parse");
            let enc = tok.encode(&m).expect("all_strings encode");
            for k in Kind::PICKABLE {
                for c in Color::ALL {
                    let o = Obj::new(k, c);
                    if d.matches(o) {
                        goals[obj_index(o).expect("pickable")].insert(enc);
                    }
                }
            }
        }
        Self { goals }
    }

    /// Does `goal` describe `obj`?
    pub fn describes(&self, goal: &[u32; GOAL_LEN], obj: Obj) -> bool {
        obj_index(obj).is_some_and(|i| self.goals[i].contains(goal))
    }

    /// Per step: something was picked and `goal` describes it.
    pub fn steps(&self, goal: &[u32; GOAL_LEN], picked: &[Option<Obj>]) -> Vec<bool> {
        picked
            .iter()
            .map(|p| p.is_some_and(|o| self.describes(goal, o)))
            .collect()
    }
}

/// `final_only`: success on the last of `len` steps only.
pub fn final_only(len: usize) -> Vec<bool> {
    (0..len).map(|t| t + 1 == len).collect()
}

/// HIGhER+'s derived predicate: step t succeeds iff the greedy description
/// of s_{t+1} equals `goal` (all 10 ids).
pub fn derived(decoded: &[[u32; GOAL_LEN]], goal: &[u32; GOAL_LEN]) -> Vec<bool> {
    decoded.iter().map(|d| d == goal).collect()
}

/// ETHER's listener predicate on per-step scores of s_{t+1} under the goal:
/// success iff `score_t > score_last − margin` (spec §7.6).
pub fn listener(scores: &[f32], margin: f64) -> Vec<bool> {
    let last = *scores.last().expect("listener predicate: no steps") as f64;
    scores.iter().map(|&s| s as f64 > last - margin).collect()
}

/// The descriptive game's score: `softmax([s, ν])[0]`.
pub fn descriptive_score(s: f32, nu: f32) -> f32 {
    1.0 / (1.0 + (nu - s).exp())
}

/// Position of the score the listener predicate reads: the message's EoS
/// position, `len − 1` with `len = 1 + index of the first EoS` (10 if none).
pub fn score_position(goal: &[u32; GOAL_LEN]) -> usize {
    message_length(goal) - 1
}

/// The copy of `ep[..=cut]` with every step's goal replaced by `goal` and
/// rewards rewritten from `success` (one flag per copied step) per §3.2,
/// shaping index relative to the copy. With `terminal_at_cut`, a cut before
/// the episode's last step is marked terminal.
///
/// # Panics
/// If `success.len() != cut + 1`, `cut >= ep.len()` or an id is >= 64.
#[track_caller]
pub fn relabelled_copy(
    ep: &[Transition],
    cut: usize,
    goal: &[u32; GOAL_LEN],
    success: &[bool],
    fb: &FeedbackConfig,
    max_steps: u32,
    terminal_at_cut: bool,
) -> Vec<Transition> {
    assert!(
        cut < ep.len() && success.len() == cut + 1,
        "relabelled_copy: cut {cut} of {} steps with {} success flags",
        ep.len(),
        success.len()
    );
    let mut g8 = [EOS as u8; GOAL_LEN];
    for (o, &w) in g8.iter_mut().zip(goal) {
        assert!(w < 64, "relabelled_copy: goal id {w} >= 64");
        *o = w as u8;
    }
    let rewards = feedbacks(success, fb, max_steps);
    ep[..=cut]
        .iter()
        .zip(rewards)
        .enumerate()
        .map(|(t, (tr, r))| {
            let mut c = tr.clone();
            c.goal = g8;
            c.reward = r;
            if t == cut && terminal_at_cut {
                c.done = true;
            }
            c
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn oracle_knows_every_description_of_an_object() {
        let tok = Tokenizer::default();
        let o = Oracle::new(&tok);
        let red_ball = Obj::new(Kind::Ball, Color::Red);
        for m in [
            "pick up the red ball",
            "pick up a ball",
            "pick up the ball",
            "pick up a red object",
        ] {
            assert!(o.describes(&tok.encode(m).unwrap(), red_ball), "{m}");
        }
        for m in [
            "pick up the blue ball",
            "pick up a key",
            "pick up a grey object",
        ] {
            assert!(!o.describes(&tok.encode(m).unwrap(), red_ball), "{m}");
        }
        assert!(!o.describes(&[EOS; GOAL_LEN], red_ball));
        // with the goal bug on, the truncated encodings are what describe it
        let bug = Tokenizer::new(true);
        let ob = Oracle::new(&bug);
        let g = bug.encode("pick up the red ball").unwrap();
        assert!(ob.describes(&g, red_ball));
        assert!(ob.describes(&g, Obj::new(Kind::Key, Color::Red)));
    }

    #[test]
    fn predicates_on_known_cases() {
        assert_eq!(final_only(3), vec![false, false, true]);
        let a = [2u32, 3, 0, 0, 0, 0, 0, 0, 0, 0];
        let b = [2u32, 4, 0, 0, 0, 0, 0, 0, 0, 0];
        assert_eq!(derived(&[b, a, b, a], &a), vec![false, true, false, true]);
        assert_eq!(
            listener(&[0.1, 0.5, 0.29995, 0.2, 0.3], 1e-4),
            vec![false, true, true, false, true]
        );
        assert!((descriptive_score(1.0, 1.0) - 0.5).abs() < 1e-7);
        assert!(descriptive_score(3.0, 1.0) > 0.88);
        assert_eq!(score_position(&a), 2);
        assert_eq!(score_position(&[5; GOAL_LEN]), 9);
    }

    #[test]
    fn future_cuts_are_distinct_and_start_at_the_end() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        for len in 1..12 {
            for k in 1..6 {
                let c = cut_points(len, k, true, &mut rng);
                assert_eq!(c[0], len - 1);
                assert_eq!(c.len(), k.min(len));
                let set: HashSet<usize> = c.iter().copied().collect();
                assert_eq!(set.len(), c.len(), "{c:?}");
                assert!(c.iter().all(|&x| x < len));
            }
            assert_eq!(cut_points(len, 4, false, &mut rng), vec![len - 1]);
        }
    }
}
