//! The 64-id goal vocabulary shared by natural goals, relabelled goals and
//! the emergent language (ether-algorithms §2): 0 = EoS (also padding),
//! 1 = SoS, 2..=46 the 45 benchmark words sorted, 47..=63 `dummy0..16`.
//!
//! Goals are [`GOAL_LEN`] ids: the words in order, then EoS, then EoS
//! padding. To grow the word list, add words to `WORDS` and shrink the
//! dummy range so that [`VOCAB`] stays 64.

use anyhow::{bail, Result};

/// Vocabulary size.
pub const VOCAB: usize = 64;
/// Goal length in ids.
pub const GOAL_LEN: usize = 10;
/// End of sentence / padding.
pub const EOS: u32 = 0;
/// Start of sentence.
pub const SOS: u32 = 1;

/// The 45 benchmark words (ether-algorithms §2), sorted at build time of
/// the table so the order is a property of the list, not of this file.
const WORDS: [&str; 45] = [
    "a",
    "after",
    "and",
    "ball",
    "behind",
    "blue",
    "box",
    "dark",
    "door",
    "fetch",
    "front",
    "get",
    "giant",
    "go",
    "green",
    "grey",
    "in",
    "key",
    "large",
    "left",
    "light",
    "medium",
    "must",
    "neutral",
    "next",
    "object",
    "of",
    "on",
    "open",
    "pick",
    "purple",
    "put",
    "red",
    "right",
    "small",
    "the",
    "then",
    "tiny",
    "to",
    "up",
    "verydark",
    "verylight",
    "yellow",
    "you",
    "your",
];

/// Id ↔ word table.
#[derive(Clone, Debug)]
pub struct Tokenizer {
    words: Vec<String>,
    /// Bug-compat with the original ETHER runs: overwrite the last word of
    /// every goal with EoS ("pick up the red ball" → "pick up the red").
    pub truncate_last_goal_word: bool,
}

impl Default for Tokenizer {
    fn default() -> Self {
        Tokenizer::new(false)
    }
}

impl Tokenizer {
    /// The standard table; `truncate_last_goal_word` off is the corrected
    /// behaviour.
    pub fn new(truncate_last_goal_word: bool) -> Tokenizer {
        let mut sorted: Vec<&str> = WORDS.to_vec();
        sorted.sort_unstable();
        let mut words = vec!["<eos>".to_string(), "<sos>".to_string()];
        words.extend(sorted.iter().map(|w| w.to_string()));
        words.extend((0..VOCAB - words.len()).map(|i| format!("dummy{i}")));
        Tokenizer {
            words,
            truncate_last_goal_word,
        }
    }

    /// The word of an id (`<eos>`, `<sos>`, a word or `dummyK`).
    ///
    /// # Panics
    /// If `id >= 64`.
    #[track_caller]
    pub fn word(&self, id: u32) -> &str {
        assert!((id as usize) < VOCAB, "Tokenizer::word: id {id} >= {VOCAB}");
        &self.words[id as usize]
    }

    /// The id of a word, if it is in the vocabulary.
    pub fn id(&self, word: &str) -> Option<u32> {
        self.words.iter().position(|w| w == word).map(|i| i as u32)
    }

    /// Encodes a goal sentence: words in order, then EoS, padded with EoS
    /// to [`GOAL_LEN`].
    ///
    /// # Errors
    /// A word outside the vocabulary, or more than `GOAL_LEN - 1` words
    /// (the EoS must fit).
    pub fn encode(&self, goal: &str) -> Result<[u32; GOAL_LEN]> {
        let mut out = [EOS; GOAL_LEN];
        let words: Vec<&str> = goal.split_whitespace().collect();
        if words.len() >= GOAL_LEN {
            bail!(
                "goal {goal:?} has {} words; at most {} fit before EoS",
                words.len(),
                GOAL_LEN - 1
            );
        }
        for (slot, w) in out.iter_mut().zip(&words) {
            *slot = match self.id(w) {
                Some(id) if id > SOS => id,
                _ => bail!("goal {goal:?}: word {w:?} is not in the 64-id vocabulary"),
            };
        }
        if self.truncate_last_goal_word && !words.is_empty() {
            out[words.len() - 1] = EOS;
        }
        Ok(out)
    }

    /// Decodes ids up to the first EoS back to a sentence (SoS skipped).
    pub fn decode(&self, ids: &[u32]) -> String {
        ids.iter()
            .take_while(|&&id| id != EOS)
            .filter(|&&id| id != SOS)
            .map(|&id| self.word(id))
            .collect::<Vec<_>>()
            .join(" ")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn table_layout() {
        let t = Tokenizer::default();
        assert_eq!(t.word(0), "<eos>");
        assert_eq!(t.word(1), "<sos>");
        assert_eq!(t.word(2), "a");
        assert_eq!(t.word(46), "your");
        assert_eq!(t.word(47), "dummy0");
        assert_eq!(t.word(63), "dummy16");
        let mut words: Vec<&str> = (2..47).map(|i| t.word(i)).collect();
        let sorted = words.clone();
        words.sort();
        assert_eq!(words, sorted);
    }
}
