//! What the emergent language says (issue 32): structure metrics of the
//! speaker's greedy messages over a fixed sample of validation stimuli, a
//! lexicon, and the per-round message dump, for `ether rg` (one round per
//! epoch) and the RG rounds of ETHER / ETHER+ runs.
//!
//! - **Topographic similarity** ([`topsim`]): Spearman correlation (average
//!   ranks for ties, [`spearman`]) between the pairwise distances of the
//!   stimuli and the pairwise Levenshtein distances ([`edit_distance`]) of
//!   their messages through the first EoS. Two stimulus distances: the
//!   number of the 49 cells of the symbolic 7×7 view whose codes differ
//!   (`topsim_cells`), and the size of the symmetric difference of the sets
//!   of visible (colour, shape) objects (`topsim_objects`). EGG's
//!   `TopographicSimilarity` divides the edit distance by the mean length
//!   of the two messages; we keep the plain edit distance the issue and
//!   most of the literature use (the ranks, so the value, differ only
//!   where lengths vary).
//! - **posdis / bosdis** ([`posdis`], [`bosdis`]), Chaabouni et al. 2020,
//!   as EGG's `core/language_analysis.py` (`gap_mi_first_second`): for
//!   every message position (posdis; all 10, EoS padding included) or every
//!   symbol's count in the message (bosdis; EoS, id 0, left out), the gap
//!   between its mutual information with the best and the second-best
//!   attribute, divided by its entropy; representations of entropy 0 are
//!   skipped and the score is the mean over the others (None if none is
//!   left; EGG returns NaN there). Plug-in entropies from counts; the ratio
//!   does not depend on the log base (we use nats throughout).
//! - **Vocabulary use**: distinct messages, the entropy of the message
//!   distribution and of each position ([`metrics::position_entropy`]),
//!   the mean length ([`metrics::message_length`]), tokens used.
//! - **Lexicon** ([`lexicon`]): for every token, the colour and the shape
//!   words of highest pointwise mutual information
//!   `ln(n·n(w, c) / (n(w)·n(c)))` between "the message holds w" and "a
//!   c-coloured (c-shaped) object is visible", among those seen with it.
//!
//! The attributes of a stimulus (for posdis / bosdis) are the colour and
//! the shape of its goal-relevant visible object: the first visible object
//! in the view's cell order that the stimulus's goal describes (its colour
//! and / or shape words), or `none` / `none` when no visible object
//! matches ([`attributes`]).
//!
//! The sample is the first `rg.language_sample` validation stimuli by D_RG
//! slot (deterministic, whatever the pass's shuffled order); each round
//! writes `rg/round-NNNN/{messages.jsonl, lexicon.md, language.json}` in
//! the run folder and logs `rg_lang/*` keys ([`LanguageReport::rows`]).
//! `ether rg show RUN --round N` ([`show`]) prints a sample of a dump with a
//! PNG strip of the stimuli. To add a metric: a pure function here with a
//! hand-computed test, a field in [`LanguageReport`], a row in
//! [`LanguageReport::rows`].

use crate::env::render::{TileAtlas, TILE};
use crate::env::tokenizer::{Tokenizer, EOS, GOAL_LEN, VOCAB};
use crate::env::view::VIEW_BYTES;
use crate::env::world::{Color, Kind};
use crate::logging::Logger;
use crate::rg::data::Stimuli;
use crate::rg::game::{GameRecord, PassStats};
use crate::rg::metrics;
use anyhow::{anyhow, bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::fmt::Write as _;
use std::hash::Hash;
use std::path::{Path, PathBuf};

/// Levenshtein distance (unit insert, delete, substitute).
pub fn edit_distance(a: &[u32], b: &[u32]) -> usize {
    let mut prev: Vec<usize> = (0..=b.len()).collect();
    let mut cur = vec![0; b.len() + 1];
    for (i, &x) in a.iter().enumerate() {
        cur[0] = i + 1;
        for (j, &y) in b.iter().enumerate() {
            let sub = prev[j] + usize::from(x != y);
            cur[j + 1] = sub.min(prev[j + 1] + 1).min(cur[j] + 1);
        }
        std::mem::swap(&mut prev, &mut cur);
    }
    prev[b.len()]
}

/// Ranks 1..=n of `x`, ties given the mean of the ranks they span.
pub fn average_ranks(x: &[f64]) -> Vec<f64> {
    let mut idx: Vec<usize> = (0..x.len()).collect();
    idx.sort_by(|&a, &b| x[a].total_cmp(&x[b]));
    let mut r = vec![0.0; x.len()];
    let mut i = 0;
    while i < idx.len() {
        let mut j = i;
        while j + 1 < idx.len() && x[idx[j + 1]] == x[idx[i]] {
            j += 1;
        }
        let mean = (i + j) as f64 / 2.0 + 1.0;
        for &k in &idx[i..=j] {
            r[k] = mean;
        }
        i = j + 1;
    }
    r
}

/// Pearson correlation; None when either side is constant (or empty).
///
/// # Panics
/// If the lengths differ.
#[track_caller]
pub fn pearson(x: &[f64], y: &[f64]) -> Option<f64> {
    assert_eq!(
        x.len(),
        y.len(),
        "pearson: {} vs {} values",
        x.len(),
        y.len()
    );
    let n = x.len() as f64;
    let (mx, my) = (x.iter().sum::<f64>() / n, y.iter().sum::<f64>() / n);
    let (mut sxy, mut sxx, mut syy) = (0.0, 0.0, 0.0);
    for (a, b) in x.iter().zip(y) {
        sxy += (a - mx) * (b - my);
        sxx += (a - mx) * (a - mx);
        syy += (b - my) * (b - my);
    }
    (sxx > 0.0 && syy > 0.0).then(|| (sxy / (sxx * syy).sqrt()).clamp(-1.0, 1.0))
}

/// Spearman's ρ: Pearson over [`average_ranks`] (scipy's `spearmanr`).
pub fn spearman(x: &[f64], y: &[f64]) -> Option<f64> {
    pearson(&average_ranks(x), &average_ranks(y))
}

/// `f(i, j)` for every pair i < j of `n` items, in (0, 1), (0, 2), … order.
pub fn pair_distances(n: usize, f: impl Fn(usize, usize) -> f64) -> Vec<f64> {
    let mut d = Vec::with_capacity(n * n.saturating_sub(1) / 2);
    for i in 0..n {
        for j in i + 1..n {
            d.push(f(i, j));
        }
    }
    d
}

/// Topographic similarity of `n` items: Spearman between `meaning(i, j)`
/// and the edit distance of `messages[i]`, `messages[j]` over all pairs
/// i < j. None when fewer than 2 items or either distance is constant.
pub fn topsim(messages: &[&[u32]], meaning: impl Fn(usize, usize) -> f64) -> Option<f64> {
    let n = messages.len();
    let dd = pair_distances(n, |i, j| edit_distance(messages[i], messages[j]) as f64);
    topsim_ranked(&average_ranks(&dd), n, meaning)
}

/// [`topsim`] with the message distances' ranks computed once (two
/// meaning distances share them).
fn topsim_ranked(
    message_ranks: &[f64],
    n: usize,
    meaning: impl Fn(usize, usize) -> f64,
) -> Option<f64> {
    if message_ranks.len() < 2 {
        return None;
    }
    pearson(&average_ranks(&pair_distances(n, meaning)), message_ranks)
}

/// Entropy (nats) of a distribution given by counts.
pub fn entropy_of_counts(counts: impl IntoIterator<Item = usize>) -> f64 {
    let c: Vec<usize> = counts.into_iter().filter(|&k| k > 0).collect();
    let n: usize = c.iter().sum();
    if n == 0 {
        return 0.0;
    }
    // sorted: the sum's order must not follow a hash map's
    let mut p: Vec<f64> = c.iter().map(|&k| k as f64 / n as f64).collect();
    p.sort_by(f64::total_cmp);
    let h: f64 = p.iter().map(|p| -p * p.ln()).sum();
    // one value: −1·ln 1 = −0, printed "-0.00"
    if h > 0.0 {
        h
    } else {
        0.0
    }
}

/// Plug-in entropy (nats) of the values in `xs`.
pub fn entropy<T: Hash + Eq>(xs: &[T]) -> f64 {
    let mut c: HashMap<&T, usize> = HashMap::new();
    for x in xs {
        *c.entry(x).or_insert(0) += 1;
    }
    entropy_of_counts(c.into_values())
}

/// Plug-in mutual information `H(x) + H(y) − H(x, y)` (nats).
///
/// # Panics
/// If the lengths differ.
#[track_caller]
pub fn mutual_information<A: Hash + Eq + Copy, B: Hash + Eq + Copy>(xs: &[A], ys: &[B]) -> f64 {
    assert_eq!(
        xs.len(),
        ys.len(),
        "mutual_information: {} vs {} values",
        xs.len(),
        ys.len()
    );
    let xy: Vec<(A, B)> = xs.iter().copied().zip(ys.iter().copied()).collect();
    (entropy(xs) + entropy(ys) - entropy(&xy)).max(0.0)
}

/// EGG's `gap_mi_first_second`: the mean over representations `reps[j]`
/// of non-zero entropy of `(I(r_j; a_first) − I(r_j; a_second)) / H(r_j)`
/// over the attribute columns `attrs` (≥ 2). None if every representation
/// is constant.
///
/// # Panics
/// Fewer than two attributes, or columns of different lengths.
#[track_caller]
pub fn gap_mi_first_second(attrs: &[Vec<u32>], reps: &[Vec<u32>]) -> Option<f64> {
    assert!(
        attrs.len() >= 2,
        "gap_mi_first_second: {} attributes, need 2",
        attrs.len()
    );
    let (mut sum, mut used) = (0.0, 0usize);
    for r in reps {
        let h = entropy(r);
        if h <= 1e-12 {
            continue;
        }
        let mut mi: Vec<f64> = attrs.iter().map(|a| mutual_information(a, r)).collect();
        mi.sort_by(|a, b| b.total_cmp(a));
        sum += (mi[0] - mi[1]) / h;
        used += 1;
    }
    (used > 0).then(|| sum / used as f64)
}

/// Attribute columns from per-item attribute rows.
fn columns<const A: usize>(attrs: &[[u32; A]]) -> Vec<Vec<u32>> {
    (0..A)
        .map(|i| attrs.iter().map(|a| a[i]).collect())
        .collect()
}

/// Positional disentanglement over the [`GOAL_LEN`] positions of EoS-padded messages.
pub fn posdis<const A: usize>(attrs: &[[u32; A]], messages: &[[u32; GOAL_LEN]]) -> Option<f64> {
    let reps: Vec<Vec<u32>> = (0..GOAL_LEN)
        .map(|l| messages.iter().map(|m| m[l]).collect())
        .collect();
    gap_mi_first_second(&columns(attrs), &reps)
}

/// Bag-of-symbols disentanglement: representations are the counts of each
/// symbol 1..64 in the message (EoS, id 0, ignored, as EGG).
pub fn bosdis<const A: usize>(attrs: &[[u32; A]], messages: &[[u32; GOAL_LEN]]) -> Option<f64> {
    let reps: Vec<Vec<u32>> = (1..VOCAB as u32)
        .map(|w| {
            messages
                .iter()
                .map(|m| m.iter().filter(|&&x| x == w).count() as u32)
                .collect()
        })
        .collect();
    gap_mi_first_second(&columns(attrs), &reps)
}

/// The visible objects of a symbolic view, in cell order (as §8: cells with object id > 3).
pub fn visible_objects(view: &[u8; VIEW_BYTES]) -> Vec<(Color, Kind)> {
    view.chunks_exact(3)
        .filter(|c| c[0] > 3)
        .filter_map(|c| Some((Color::from_idx(c[1])?, Kind::from_idx(c[0])?)))
        .collect()
}

/// `red ball`.
pub fn object_name(o: (Color, Kind)) -> String {
    format!("{} {}", o.0.name(), o.1.name())
}

/// Index of a colour in `Color::ALL` (6 = none) and of a shape in `Kind::PICKABLE` (3 = none).
fn colour_code(c: Option<Color>) -> u32 {
    c.and_then(|c| Color::ALL.iter().position(|&x| x == c))
        .unwrap_or(Color::ALL.len()) as u32
}
fn shape_code(k: Option<Kind>) -> u32 {
    k.and_then(|k| Kind::PICKABLE.iter().position(|&x| x == k))
        .unwrap_or(Kind::PICKABLE.len()) as u32
}

/// The set of visible (colour, shape) objects as a bitmask over the 6 × 3 pairs.
fn object_set(view: &[u8; VIEW_BYTES]) -> u32 {
    visible_objects(view)
        .into_iter()
        .map(|(c, k)| (colour_code(Some(c)), shape_code(Some(k))))
        .filter(|&(c, k)| c < 6 && k < 3)
        .fold(0, |m, (c, k)| m | 1 << (c * 3 + k))
}

/// Cells of two views whose codes differ.
pub fn cell_distance(a: &[u8; VIEW_BYTES], b: &[u8; VIEW_BYTES]) -> usize {
    a.chunks_exact(3)
        .zip(b.chunks_exact(3))
        .filter(|(x, y)| x != y)
        .count()
}

/// `[colour, shape]` codes of the goal-relevant visible object (see the
/// module doc): colour index in `Color::ALL` or 6, shape index in
/// `Kind::PICKABLE` or 3.
pub fn attributes(tok: &Tokenizer, goal: &[u32; GOAL_LEN], view: &[u8; VIEW_BYTES]) -> [u32; 2] {
    let words: Vec<&str> = goal
        .iter()
        .take_while(|&&w| w != EOS)
        .map(|&w| tok.word(w))
        .collect();
    let gc = words.iter().find_map(|w| Color::from_name(w));
    let gk = words
        .iter()
        .find_map(|w| Kind::from_name(w).filter(|k| k.pickable()));
    let hit = visible_objects(view)
        .into_iter()
        .find(|&(c, k)| gc.is_none_or(|g| g == c) && gk.is_none_or(|g| g == k));
    match hit {
        Some((c, k)) => [colour_code(Some(c)), shape_code(Some(k))],
        None => [colour_code(None), shape_code(None)],
    }
}

/// One token's line of the lexicon.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct LexiconEntry {
    pub token: u32,
    pub word: String,
    /// Messages of the sample that hold the token.
    pub messages: usize,
    /// (colour word, PMI in nats, messages holding the token with that colour visible).
    pub colour: Option<(String, f64, usize)>,
    pub shape: Option<(String, f64, usize)>,
}

/// For every non-EoS token of `messages` (through the first EoS), the
/// colour and the shape of highest PMI with it among the `objects`
/// visible with those messages (ties: more co-occurrences, then the
/// earlier colour / shape). Sorted by messages holding the token, then id.
///
/// # Panics
/// If the lengths differ.
#[track_caller]
pub fn lexicon(
    tok: &Tokenizer,
    messages: &[[u32; GOAL_LEN]],
    objects: &[Vec<(Color, Kind)>],
) -> Vec<LexiconEntry> {
    assert_eq!(
        messages.len(),
        objects.len(),
        "lexicon: messages vs object lists"
    );
    let n = messages.len() as f64;
    let mut nw = [0usize; VOCAB];
    let mut nc = [0usize; 6];
    let mut nk = [0usize; 3];
    let mut nwc = vec![[0usize; 6]; VOCAB];
    let mut nwk = vec![[0usize; 3]; VOCAB];
    for (m, objs) in messages.iter().zip(objects) {
        let mut cs = [false; 6];
        let mut ks = [false; 3];
        for &(c, k) in objs {
            cs[colour_code(Some(c)) as usize] = true;
            if let Some(ks) = ks.get_mut(shape_code(Some(k)) as usize) {
                *ks = true;
            }
        }
        let mut ws = [false; VOCAB];
        for &w in &m[..metrics::message_length(m)] {
            ws[w as usize] = true;
        }
        ws[EOS as usize] = false;
        for (i, &c) in cs.iter().enumerate() {
            nc[i] += usize::from(c);
        }
        for (i, &k) in ks.iter().enumerate() {
            nk[i] += usize::from(k);
        }
        for w in (0..VOCAB).filter(|&w| ws[w]) {
            nw[w] += 1;
            for i in 0..6 {
                nwc[w][i] += usize::from(cs[i]);
            }
            for i in 0..3 {
                nwk[w][i] += usize::from(ks[i]);
            }
        }
    }
    let best = |joint: &[usize], marg: &[usize], w: usize, name: &dyn Fn(usize) -> String| {
        (0..joint.len())
            .filter(|&i| joint[i] > 0)
            .map(|i| {
                let pmi = (n * joint[i] as f64 / (nw[w] as f64 * marg[i] as f64)).ln();
                (i, pmi)
            })
            .fold(None::<(usize, f64)>, |b, (i, p)| match b {
                Some((bi, bp)) if bp > p || (bp == p && joint[bi] >= joint[i]) => Some((bi, bp)),
                _ => Some((i, p)),
            })
            .map(|(i, p)| (name(i), p, joint[i]))
    };
    let mut out: Vec<LexiconEntry> = (0..VOCAB)
        .filter(|&w| nw[w] > 0)
        .map(|w| LexiconEntry {
            token: w as u32,
            word: tok.word(w as u32).to_string(),
            messages: nw[w],
            colour: best(&nwc[w], &nc, w, &|i| Color::ALL[i].name().to_string()),
            shape: best(&nwk[w], &nk, w, &|i| Kind::PICKABLE[i].name().to_string()),
        })
        .collect();
    out.sort_by(|a, b| b.messages.cmp(&a.messages).then(a.token.cmp(&b.token)));
    out
}

/// One analysed stimulus: its slot, greedy message (EoS-padded), symbolic
/// view and goal.
#[derive(Clone, Debug)]
pub struct Item {
    pub id: usize,
    pub ids: [u32; GOAL_LEN],
    pub view: [u8; VIEW_BYTES],
    pub goal: [u32; GOAL_LEN],
    pub correct: bool,
}

/// The language metrics of one round (`rg/round-NNNN/language.json`).
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct LanguageReport {
    /// Stimuli analysed.
    pub sample: usize,
    /// Listener accuracy on them.
    pub accuracy: f64,
    pub topsim_cells: Option<f64>,
    pub topsim_objects: Option<f64>,
    pub posdis: Option<f64>,
    pub bosdis: Option<f64>,
    /// Entropy of the message distribution (nats).
    pub msg_entropy: f64,
    /// Entropy of the token at each position (nats).
    pub position_entropy: Vec<f64>,
    pub distinct_messages: usize,
    /// Distinct non-EoS tokens said.
    pub tokens_used: usize,
    pub mean_length: f64,
    pub lexicon: Vec<LexiconEntry>,
}

/// Every metric of the module over `items`.
pub fn language_report(tok: &Tokenizer, items: &[Item]) -> LanguageReport {
    let n = items.len();
    let msgs: Vec<[u32; GOAL_LEN]> = items.iter().map(|it| it.ids).collect();
    let cut: Vec<&[u32]> = items
        .iter()
        .map(|it| &it.ids[..metrics::message_length(&it.ids)])
        .collect();
    let ranks = average_ranks(&pair_distances(n, |i, j| {
        edit_distance(cut[i], cut[j]) as f64
    }));
    let sets: Vec<u32> = items.iter().map(|it| object_set(&it.view)).collect();
    let attrs: Vec<[u32; 2]> = items
        .iter()
        .map(|it| attributes(tok, &it.goal, &it.view))
        .collect();
    let objects: Vec<Vec<(Color, Kind)>> =
        items.iter().map(|it| visible_objects(&it.view)).collect();
    let mut tokens = [false; VOCAB];
    for m in &cut {
        for &w in m.iter() {
            tokens[w as usize] = true;
        }
    }
    tokens[EOS as usize] = false;
    let lens: usize = cut.iter().map(|m| m.len()).sum();
    LanguageReport {
        sample: n,
        accuracy: if n == 0 {
            0.0
        } else {
            items.iter().filter(|it| it.correct).count() as f64 / n as f64
        },
        topsim_cells: topsim_ranked(&ranks, n, |i, j| {
            cell_distance(&items[i].view, &items[j].view) as f64
        }),
        topsim_objects: topsim_ranked(&ranks, n, |i, j| (sets[i] ^ sets[j]).count_ones() as f64),
        posdis: (n > 0).then(|| posdis(&attrs, &msgs)).flatten(),
        bosdis: (n > 0).then(|| bosdis(&attrs, &msgs)).flatten(),
        msg_entropy: entropy(&msgs),
        position_entropy: metrics::position_entropy(&msgs).to_vec(),
        distinct_messages: msgs.iter().collect::<std::collections::HashSet<_>>().len(),
        tokens_used: tokens.iter().filter(|&&t| t).count(),
        mean_length: if n == 0 { 0.0 } else { lens as f64 / n as f64 },
        lexicon: lexicon(tok, &msgs, &objects),
    }
}

impl LanguageReport {
    /// `(key, value)` rows under `rg_lang/` (metrics that are None are left out).
    pub fn rows(&self) -> Vec<(String, f64)> {
        let mut r = vec![
            ("rg_lang/sample".to_string(), self.sample as f64),
            ("rg_lang/accuracy".to_string(), self.accuracy),
            ("rg_lang/msg_entropy".to_string(), self.msg_entropy),
            (
                "rg_lang/distinct_messages".to_string(),
                self.distinct_messages as f64,
            ),
            ("rg_lang/tokens_used".to_string(), self.tokens_used as f64),
            ("rg_lang/mean_length".to_string(), self.mean_length),
        ];
        for (k, v) in [
            ("topsim_cells", self.topsim_cells),
            ("topsim_objects", self.topsim_objects),
            ("posdis", self.posdis),
            ("bosdis", self.bosdis),
        ] {
            if let Some(v) = v {
                r.push((format!("rg_lang/{k}"), v));
            }
        }
        for (l, e) in self.position_entropy.iter().enumerate() {
            r.push((format!("rg_lang/entropy_{l}"), *e));
        }
        r
    }

    /// `lexicon.md`: the metrics, then one table row per token.
    pub fn lexicon_md(&self, title: &str) -> String {
        let f = |v: Option<f64>| v.map_or("—".to_string(), |v| format!("{v:.3}"));
        let mut s = format!(
            "# Lexicon: {title}\n\n{} validation stimuli, listener accuracy {:.3}; topsim (cells) {}, \
             topsim (objects) {}, posdis {}, bosdis {}; {} distinct messages, message entropy {:.3} nats, \
             mean length {:.2}, {} tokens used.\n\nFor each token: the colour and the shape word of \
             highest pointwise mutual information (nats) between \"the message holds the token\" and \
             \"an object of that colour / shape is visible\", and in how many of the token's messages \
             that colour / shape was visible.\n\n\
             | token | word | messages | colour | PMI | with | shape | PMI | with |\n|---|---|---|---|---|---|---|---|---|\n",
            self.sample,
            self.accuracy,
            f(self.topsim_cells),
            f(self.topsim_objects),
            f(self.posdis),
            f(self.bosdis),
            self.distinct_messages,
            self.msg_entropy,
            self.mean_length,
            self.tokens_used
        );
        let cell = |x: &Option<(String, f64, usize)>| match x {
            Some((w, p, c)) => format!("{w} | {p:.3} | {c}"),
            None => "— | — | —".to_string(),
        };
        for e in &self.lexicon {
            let _ = writeln!(
                s,
                "| {} | {} | {} | {} | {} |",
                e.token,
                e.word,
                e.messages,
                cell(&e.colour),
                cell(&e.shape)
            );
        }
        s
    }
}

/// `language over N validation stimuli: topsim cells …, …` for progress lines.
pub fn one_line(r: &LanguageReport) -> String {
    let f = |v: Option<f64>| v.map_or("—".to_string(), |v| format!("{v:.3}"));
    format!(
        "language over {} validation stimuli: topsim cells {} objects {}, posdis {}, bosdis {}, \
         {} distinct messages, entropy {:.2} nats, length {:.2}, {} tokens",
        r.sample,
        f(r.topsim_cells),
        f(r.topsim_objects),
        f(r.posdis),
        f(r.bosdis),
        r.distinct_messages,
        r.msg_entropy,
        r.mean_length,
        r.tokens_used
    )
}

/// One line of `messages.jsonl` (EGG's "interactions").
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct DumpRow {
    /// D_RG slot of the target.
    pub id: usize,
    /// Its visible objects (`red ball`), in the view's cell order.
    pub objects: Vec<String>,
    /// The goal of its episode (words).
    pub goal: String,
    /// The greedy message through the first EoS: ids and words.
    pub message: Vec<u32>,
    pub words: String,
    /// D_RG slot the listener picked (null: "no target", or unknown).
    pub choice: Option<usize>,
    pub choice_objects: Vec<String>,
    pub correct: bool,
    /// The target's symbolic view (147 bytes, hex), for pictures.
    pub view: String,
}

fn hex(b: &[u8]) -> String {
    b.iter().map(|x| format!("{x:02x}")).collect()
}

/// Parse [`DumpRow::view`].
fn unhex(s: &str) -> Option<[u8; VIEW_BYTES]> {
    if s.len() != 2 * VIEW_BYTES || !s.is_ascii() {
        return None;
    }
    let mut v = [0u8; VIEW_BYTES];
    for (i, o) in v.iter_mut().enumerate() {
        *o = u8::from_str_radix(&s[2 * i..2 * i + 2], 16).ok()?;
    }
    Some(v)
}

fn words(tok: &Tokenizer, ids: &[u32]) -> String {
    ids.iter()
        .map(|&w| tok.word(w))
        .collect::<Vec<_>>()
        .join(" ")
}

/// The sample of a validation pass: its games sorted by target slot, the
/// first `max` (each slot once), with their views and goals from `data`.
pub fn sample_items<'g>(
    data: &Stimuli,
    games: &'g [GameRecord],
    max: usize,
) -> Vec<(Item, &'g GameRecord)> {
    let mut g: Vec<&GameRecord> = games.iter().collect();
    g.sort_by_key(|r| r.slot);
    g.dedup_by_key(|r| r.slot);
    g.into_iter()
        .take(max)
        .map(|r| {
            (
                Item {
                    id: r.slot,
                    ids: r.ids,
                    view: *data.view(r.slot),
                    goal: *data.goal(r.slot),
                    correct: r.correct(),
                },
                r,
            )
        })
        .collect()
}

/// `RUN/rg/round-NNNN`.
pub fn round_dir(run: &Path, round: u64) -> PathBuf {
    run.join("rg").join(format!("round-{round:04}"))
}

/// The language analysis of one RG round: [`language_report`] over the
/// first `rg.language_sample` games of the validation pass `va`, its
/// `rg_lang/*` rows recorded into `log` (dumped with the caller's row),
/// and `messages.jsonl`, `lexicon.md`, `language.json` written into
/// [`round_dir`] of the logger's run folder. Does nothing (None) with
/// `rg.language_sample = 0` or an empty pass.
///
/// # Errors
/// A file that cannot be written.
pub fn record_round(
    log: &mut Logger,
    round: u64,
    data: &Stimuli,
    tok: &Tokenizer,
    va: &PassStats,
    max: usize,
) -> Result<Option<LanguageReport>> {
    let picked = sample_items(data, &va.games_log, max);
    if picked.is_empty() {
        return Ok(None);
    }
    let items: Vec<Item> = picked.iter().map(|(it, _)| it.clone()).collect();
    let rep = language_report(tok, &items);
    for (k, v) in rep.rows() {
        log.record(&k, v);
    }
    let dir = round_dir(log.dir(), round);
    std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let names = |v: &[u8; VIEW_BYTES]| -> Vec<String> {
        visible_objects(v).into_iter().map(object_name).collect()
    };
    let mut dump = String::new();
    for (it, g) in &picked {
        let msg = &it.ids[..metrics::message_length(&it.ids)];
        let goal: Vec<u32> = it.goal.iter().copied().take_while(|&w| w != EOS).collect();
        let row = DumpRow {
            id: it.id,
            objects: names(&it.view),
            goal: words(tok, &goal),
            message: msg.to_vec(),
            words: words(tok, msg),
            choice: g.chosen,
            choice_objects: g.chosen.map_or_else(Vec::new, |c| names(data.view(c))),
            correct: it.correct,
            view: hex(&it.view),
        };
        dump.push_str(&serde_json::to_string(&row).expect("a dump row serialises"));
        dump.push('\n');
    }
    let w = |name: &str, bytes: &[u8]| crate::run_folder::write_atomic(&dir.join(name), bytes);
    w("messages.jsonl", dump.as_bytes())?;
    w(
        "lexicon.md",
        rep.lexicon_md(&format!("round {round}")).as_bytes(),
    )?;
    w(
        "language.json",
        serde_json::to_string_pretty(&rep)
            .expect("a report serialises")
            .as_bytes(),
    )?;
    Ok(Some(rep))
}

/// Arguments of `ether rg show`.
#[derive(Debug, clap::Args)]
pub struct ShowArgs {
    /// Run folder of `ether rg` or of an ETHER / ETHER+ training run.
    pub run: PathBuf,
    /// RG round (an epoch of `ether rg`, an RG update of a training run);
    /// default: the last.
    #[arg(long)]
    pub round: Option<u64>,
    /// Games to show (the first of the dump, which is sorted by stimulus id).
    #[arg(long, default_value_t = 12)]
    pub n: usize,
    /// PNG strip to write (default `RUN/rg/round-NNNN/sample.png`).
    #[arg(long)]
    pub png: Option<PathBuf>,
}

/// Rounds with a dump under `RUN/rg/`, sorted.
fn rounds(run: &Path) -> Vec<u64> {
    let mut r: Vec<u64> = std::fs::read_dir(run.join("rg"))
        .into_iter()
        .flatten()
        .filter_map(|e| e.ok())
        .filter_map(|e| e.file_name().to_str()?.strip_prefix("round-")?.parse().ok())
        .filter(|&n| round_dir(run, n).join("messages.jsonl").is_file())
        .collect();
    r.sort_unstable();
    r
}

/// The first `n` rows of a round's dump.
///
/// # Errors
/// No such run folder or round (the message lists the rounds there are),
/// or a line that is not a dump row (named by file and line).
pub fn read_dump(run: &Path, round: Option<u64>, n: usize) -> Result<(u64, Vec<DumpRow>)> {
    if !run.is_dir() {
        bail!("ether rg show: no run folder {}", run.display());
    }
    let have = rounds(run);
    let round = match round {
        Some(r) => r,
        None => *have.last().ok_or_else(|| {
            anyhow!(
                "ether rg show: {} has no RG round dumps (rg/round-NNNN/messages.jsonl): not an \
                 `ether rg` / ETHER run folder, a run from before the language dumps, or one with \
                 rg.language_sample = 0",
                run.display()
            )
        })?,
    };
    let p = round_dir(run, round).join("messages.jsonl");
    let text = std::fs::read_to_string(&p).map_err(|e| {
        let list = if have.is_empty() {
            "none".to_string()
        } else {
            have.iter()
                .map(u64::to_string)
                .collect::<Vec<_>>()
                .join(", ")
        };
        anyhow!(
            "ether rg show: cannot read {} ({e}); rounds there: {list}",
            p.display()
        )
    })?;
    let rows = text
        .lines()
        .filter(|l| !l.trim().is_empty())
        .take(n)
        .enumerate()
        .map(|(i, l)| {
            serde_json::from_str(l)
                .map_err(|e| anyhow!("{}:{}: not a message dump row: {e}", p.display(), i + 1))
        })
        .collect::<Result<Vec<DumpRow>>>()?;
    Ok((round, rows))
}

/// The printed sample of [`show`].
pub fn show_text(round: u64, rows: &[DumpRow]) -> String {
    let mut s = format!(
        "round {round}: {} game{} (pictures left to right in this order)\n",
        rows.len(),
        if rows.len() == 1 { "" } else { "s" }
    );
    for (i, r) in rows.iter().enumerate() {
        let objs = |o: &[String]| {
            if o.is_empty() {
                "no object".to_string()
            } else {
                o.join(", ")
            }
        };
        let choice = match r.choice {
            Some(c) if c == r.id => format!("#{c} (itself)"),
            Some(c) => format!("#{c} [{}]", objs(&r.choice_objects)),
            None => "no target".to_string(),
        };
        let _ = writeln!(
            s,
            "{:>2}. stimulus #{} [{}] goal \"{}\"\n    message: {}\n    listener chose {} {}",
            i + 1,
            r.id,
            objs(&r.objects),
            r.goal,
            r.words,
            choice,
            if r.correct {
                "✓ correct"
            } else {
                "✗ wrong"
            }
        );
    }
    s
}

/// A PNG strip of the rows' stimuli (the partial RGB view rendered from
/// the symbolic view, 2× tiles), left to right, each above a green
/// (correct) or red (wrong) bar.
///
/// # Errors
/// A row whose view is not 147 hex bytes, or a file that cannot be written.
pub fn write_strip(path: &Path, rows: &[DumpRow]) -> Result<()> {
    let atlas = TileAtlas::new(2 * TILE);
    let side = atlas.view_px();
    let (gap, bar) = (4, 6);
    let n = rows.len().max(1);
    let (w, h) = (n * side + (n + 1) * gap, side + bar + 3 * gap);
    let mut px = vec![255u8; w * h * 3];
    let mut img = vec![0u8; atlas.view_bytes()];
    for (i, r) in rows.iter().enumerate() {
        let view = unhex(&r.view)
            .ok_or_else(|| anyhow!("stimulus #{}: its view is not {VIEW_BYTES} hex bytes", r.id))?;
        atlas.render_view_hwc(&view, &mut img);
        let x0 = gap + i * (side + gap);
        for y in 0..side {
            let d = ((gap + y) * w + x0) * 3;
            px[d..d + side * 3].copy_from_slice(&img[y * side * 3..(y + 1) * side * 3]);
        }
        let rgb = if r.correct {
            [40, 170, 60]
        } else {
            [210, 40, 40]
        };
        for y in 2 * gap + side..2 * gap + side + bar {
            for x in x0..x0 + side {
                px[(y * w + x) * 3..][..3].copy_from_slice(&rgb);
            }
        }
    }
    let mut png = Vec::new();
    image::ImageEncoder::write_image(
        image::codecs::png::PngEncoder::new(&mut png),
        &px,
        w as u32,
        h as u32,
        image::ExtendedColorType::Rgb8,
    )
    .with_context(|| format!("cannot encode {}", path.display()))?;
    crate::run_folder::write_atomic(path, &png)
}

/// `ether rg show RUN [--round N] [--n 12] [--png FILE]`.
///
/// # Errors
/// As [`read_dump`] and [`write_strip`].
pub fn show(a: &ShowArgs) -> Result<()> {
    let (round, rows) = read_dump(&a.run, a.round, a.n)?;
    if rows.is_empty() {
        bail!(
            "ether rg show: {} is empty",
            round_dir(&a.run, round).join("messages.jsonl").display()
        );
    }
    print!("{}", show_text(round, &rows));
    let png = a
        .png
        .clone()
        .unwrap_or_else(|| round_dir(&a.run, round).join("sample.png"));
    write_strip(&png, &rows)?;
    println!("pictures: {}", png.display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn edit_distance_by_hand() {
        assert_eq!(edit_distance(&[], &[]), 0);
        assert_eq!(edit_distance(&[1, 2, 3], &[]), 3);
        assert_eq!(edit_distance(&[1, 2, 3], &[1, 2, 3]), 0);
        assert_eq!(edit_distance(&[1, 2, 3], &[1, 3]), 1); // delete
        assert_eq!(edit_distance(&[1, 2, 3], &[1, 9, 3]), 1); // substitute
        assert_eq!(edit_distance(&[1, 2], &[2, 1]), 2);
        // kitten → sitting: 3
        let k: Vec<u32> = "kitten".bytes().map(u32::from).collect();
        let s: Vec<u32> = "sitting".bytes().map(u32::from).collect();
        assert_eq!(edit_distance(&k, &s), 3);
    }

    #[test]
    fn spearman_with_ties_uses_average_ranks() {
        assert_eq!(
            average_ranks(&[10.0, 20.0, 20.0, 5.0]),
            vec![2.0, 3.5, 3.5, 1.0]
        );
        // scipy.stats.spearmanr([1, 2, 2, 3], [1, 3, 2, 4]): ranks x = 1, 2.5,
        // 2.5, 4; y = 1, 3, 2, 4 → Pearson = 4.5 / sqrt(4.5 · 5) = 0.948683
        let r = spearman(&[1.0, 2.0, 2.0, 3.0], &[1.0, 3.0, 2.0, 4.0]).unwrap();
        assert!((r - 0.948_683_298).abs() < 1e-8, "{r}");
        // monotone but not linear: 1; reversed: −1; constant: None
        assert!((spearman(&[1.0, 2.0, 3.0], &[1.0, 8.0, 27.0]).unwrap() - 1.0).abs() < 1e-12);
        assert!((spearman(&[1.0, 2.0, 3.0], &[3.0, 2.0, 1.0]).unwrap() + 1.0).abs() < 1e-12);
        assert_eq!(spearman(&[1.0, 1.0, 1.0], &[1.0, 2.0, 3.0]), None);
    }

    #[test]
    fn entropy_and_mutual_information_by_hand() {
        assert!((entropy(&[1, 2, 3, 4]) - 4f64.ln()).abs() < 1e-12);
        assert_eq!(entropy(&[7, 7, 7]).to_bits(), 0f64.to_bits()); // +0, not −0
                                                                   // p = (1/2, 1/4, 1/4): 1.5 bits
        assert!((entropy(&[0, 0, 1, 2]) - 1.5 * 2f64.ln()).abs() < 1e-12);
        // y = x: I = H(x); y independent of x (all four pairs once): 0
        let x = [0u32, 0, 1, 1];
        assert!((mutual_information(&x, &x) - 2f64.ln()).abs() < 1e-12);
        assert!(mutual_information(&x, &[0u32, 1, 0, 1]).abs() < 1e-12);
    }

    /// All 16 (colour, shape) pairs of 4 × 4 values, each once.
    fn grid() -> Vec<[u32; 2]> {
        (0..4).flat_map(|c| (0..4).map(move |s| [c, s])).collect()
    }

    /// Hamming distance between the attribute tuples i and j of `attrs`.
    fn hamming(attrs: &[[u32; 2]]) -> impl Fn(usize, usize) -> f64 + '_ {
        |i, j| {
            attrs[i]
                .iter()
                .zip(&attrs[j])
                .filter(|(a, b)| a != b)
                .count() as f64
        }
    }

    fn msg(toks: &[u32]) -> [u32; GOAL_LEN] {
        let mut m = [EOS; GOAL_LEN];
        m[..toks.len()].copy_from_slice(toks);
        m
    }

    #[test]
    fn compositional_language_scores_one() {
        // colour → token 2 + c at position 0, shape → token 10 + s at position 1
        let attrs = grid();
        let msgs: Vec<[u32; GOAL_LEN]> =
            attrs.iter().map(|a| msg(&[2 + a[0], 10 + a[1]])).collect();
        // position 0: I(colour) = H = ln 4, I(shape) = 0 → 1; same for 1; the rest constant
        assert!((posdis(&attrs, &msgs).unwrap() - 1.0).abs() < 1e-12);
        // each symbol's count is a function of one attribute only → 1
        assert!((bosdis(&attrs, &msgs).unwrap() - 1.0).abs() < 1e-12);
        // edit distance = substitutions = attribute Hamming distance → ρ = 1
        let cut: Vec<&[u32]> = msgs.iter().map(|m| &m[..3]).collect();
        let ham = hamming(&attrs);
        assert!((topsim(&cut, ham).unwrap() - 1.0).abs() < 1e-12);
        // a holistic code (one arbitrary token per pair) is not compositional
        let hol: Vec<[u32; GOAL_LEN]> = (0..16).map(|i| msg(&[2 + (i * 7) % 16])).collect();
        let p = posdis(&attrs, &hol).unwrap();
        assert!(p.abs() < 1e-12, "holistic posdis {p}");
        // the shape first, the colour second: still one attribute per position
        let swapped: Vec<[u32; GOAL_LEN]> =
            attrs.iter().map(|a| msg(&[10 + a[1], 2 + a[0]])).collect();
        assert!((posdis(&attrs, &swapped).unwrap() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn random_language_scores_near_zero() {
        // 1000 stimuli with 4 × 4 uniform attributes, messages of 3 tokens
        // drawn independently of them from 4 symbols.
        //
        // posdis / bosdis: the plug-in MI of independent variables is biased
        // up by ≈ (|A| − 1)(|S| − 1) / (2N) = 9 / 2000 nats, against H(s_j)
        // ≈ ln 4 = 1.39 nats, so each gap is ≈ 0.003 (the gap of two such
        // biases is smaller still): 0.05 is over 10× that.
        //
        // topsim: under independence the Mantel correlation of the two
        // distance matrices has mean 0 and, when no item is systematically
        // nearer to all the others (messages of one length, uniform
        // attributes), a standard deviation of order 1/n: about 0.003–0.01
        // for n = 300 (this seed gives −0.009). 0.05 is 5× the worst of that.
        let mut rng = ChaCha8Rng::seed_from_u64(32);
        let n = 1000;
        let attrs: Vec<[u32; 2]> = (0..n)
            .map(|_| [rng.random_range(0..4), rng.random_range(0..4)])
            .collect();
        let msgs: Vec<[u32; GOAL_LEN]> = (0..n)
            .map(|_| {
                msg(&[
                    2 + rng.random_range(0..4),
                    2 + rng.random_range(0..4),
                    2 + rng.random_range(0..4),
                ])
            })
            .collect();
        let p = posdis(&attrs, &msgs).unwrap();
        let b = bosdis(&attrs, &msgs).unwrap();
        assert!(p.abs() < 0.05 && b.abs() < 0.05, "posdis {p}, bosdis {b}");
        let m = 300;
        let cut: Vec<&[u32]> = msgs[..m].iter().map(|x| &x[..3]).collect();
        let ham = hamming(&attrs);
        let t = topsim(&cut, ham).unwrap();
        assert!(t.abs() < 0.05, "random topsim {t}");
    }

    /// A view with a wall in cell 0 and the given objects from cell 10 on.
    fn view(objs: &[(Color, Kind)]) -> [u8; VIEW_BYTES] {
        let mut v = [0u8; VIEW_BYTES];
        for c in v.chunks_exact_mut(3) {
            c[0] = 1; // empty
        }
        v[0] = 2; // a wall: not an object
        for (i, (c, k)) in objs.iter().enumerate() {
            v[(10 + i) * 3] = k.idx();
            v[(10 + i) * 3 + 1] = c.idx();
        }
        v
    }

    fn goal(tok: &Tokenizer, s: &str) -> [u32; GOAL_LEN] {
        tok.encode(s).unwrap()
    }

    #[test]
    fn attributes_are_the_goal_relevant_object() {
        let tok = Tokenizer::default();
        let v = view(&[
            (Color::Blue, Kind::Key),
            (Color::Red, Kind::Ball),
            (Color::Green, Kind::Ball),
        ]);
        // "red ball": the red ball; "ball": the first ball; "green object": the green ball
        assert_eq!(
            attributes(&tok, &goal(&tok, "pick up the red ball"), &v),
            [0, 1]
        );
        assert_eq!(attributes(&tok, &goal(&tok, "pick up a ball"), &v), [0, 1]);
        assert_eq!(
            attributes(&tok, &goal(&tok, "pick up the green object"), &v),
            [1, 1]
        );
        // nothing matches: none / none
        assert_eq!(
            attributes(&tok, &goal(&tok, "pick up the purple box"), &v),
            [6, 3]
        );
        assert_eq!(cell_distance(&v, &v), 0);
        assert_eq!(cell_distance(&v, &view(&[(Color::Blue, Kind::Key)])), 2);
        assert_eq!(
            (object_set(&v)
                ^ object_set(&view(&[(Color::Blue, Kind::Key), (Color::Grey, Kind::Box)])))
            .count_ones(),
            3
        );
    }

    #[test]
    fn lexicon_pmi_by_hand() {
        let tok = Tokenizer::default();
        // token 5 with red (twice), token 6 with a blue key (once), EoS ignored
        let msgs = vec![msg(&[5]), msg(&[5, 6]), msg(&[7])];
        let objs = vec![
            vec![(Color::Red, Kind::Ball)],
            vec![(Color::Red, Kind::Ball), (Color::Blue, Kind::Key)],
            vec![(Color::Blue, Kind::Box)],
        ];
        let lex = lexicon(&tok, &msgs, &objs);
        assert_eq!(
            lex.iter().map(|e| e.token).collect::<Vec<_>>(),
            vec![5, 6, 7]
        );
        let e5 = &lex[0];
        assert_eq!(e5.messages, 2);
        // PMI(5, red) = ln(3 · 2 / (2 · 2)) = ln 1.5; blue: ln(3 · 1 / (2 · 2)) < that
        let (c, p, k) = e5.colour.clone().unwrap();
        assert_eq!((c.as_str(), k), ("red", 2));
        assert!((p - 1.5f64.ln()).abs() < 1e-12);
        // shapes of 5: ball ln(3·2/(2·2)) beats key ln(3·1/(2·1)) = ln 1.5? tie → more co-occurrences (ball)
        assert_eq!(e5.shape.as_ref().unwrap().0, "ball");
        // 6: blue ln(3·1/(1·2)) = ln 1.5 ties red ln(3·1/(1·2)); equal joint → the earlier colour (red)
        assert_eq!(lex[1].colour.as_ref().unwrap().0, "red");
        // 6: key ln(3·1/(1·1)) = ln 3 beats ball ln 1.5
        let (s, p, _) = lex[1].shape.clone().unwrap();
        assert_eq!(s, "key");
        assert!((p - 3f64.ln()).abs() < 1e-12);
        assert_eq!(lex[2].shape.as_ref().unwrap().0, "box");
    }

    #[test]
    fn report_on_a_toy_language_and_its_dump_round_trip() {
        let tok = Tokenizer::default();
        let colours = [Color::Red, Color::Green, Color::Blue];
        let kinds = Kind::PICKABLE;
        let red = tok.id("red").unwrap();
        let mut items = Vec::new();
        for (ci, &c) in colours.iter().enumerate() {
            for (ki, &k) in kinds.iter().enumerate() {
                // a perfectly compositional language naming the goal object by its words
                let ids = msg(&[red + ci as u32, 30 + ki as u32]);
                items.push(Item {
                    id: items.len(),
                    ids,
                    view: view(&[(c, k)]),
                    goal: goal(&tok, &format!("pick up the {} {}", c.name(), k.name())),
                    correct: ki != 0,
                });
            }
        }
        let r = language_report(&tok, &items);
        assert_eq!(r.sample, 9);
        assert!((r.accuracy - 6.0 / 9.0).abs() < 1e-12);
        assert!((r.posdis.unwrap() - 1.0).abs() < 1e-12);
        assert!((r.bosdis.unwrap() - 1.0).abs() < 1e-12);
        // one object, always in the same cell: every two stimuli differ in
        // exactly one cell and two objects, a constant distance: no topsim
        assert_eq!((r.topsim_cells, r.topsim_objects), (None, None));
        assert_eq!(r.distinct_messages, 9);
        assert!((r.msg_entropy - 9f64.ln()).abs() < 1e-12);
        assert!((r.mean_length - 3.0).abs() < 1e-12);
        assert_eq!(r.tokens_used, 6);
        assert!((r.position_entropy[0] - 3f64.ln()).abs() < 1e-12);
        assert_eq!(r.lexicon.len(), 6);
        let keys: Vec<String> = r.rows().into_iter().map(|(k, _)| k).collect();
        for k in [
            "rg_lang/posdis",
            "rg_lang/bosdis",
            "rg_lang/msg_entropy",
            "rg_lang/entropy_9",
        ] {
            assert!(keys.iter().any(|x| x == k), "{k} missing from {keys:?}");
        }
        assert!(r.lexicon_md("t").contains("| red |"));
        let back: LanguageReport =
            serde_json::from_str(&serde_json::to_string(&r).unwrap()).unwrap();
        assert_eq!(back, r);
        let v = view(&[(Color::Red, Kind::Ball)]);
        assert_eq!(unhex(&hex(&v)), Some(v));
        assert_eq!(unhex("zz"), None);
    }

    #[test]
    fn topsim_cells_is_one_when_cells_follow_the_attributes() {
        // colour in cell 10, shape as a ball/key/box of fixed colour in cell 20:
        // cells differ exactly where the attributes do, as the messages do
        let tok = Tokenizer::default();
        let mut items = Vec::new();
        for c in 0..4u8 {
            for k in 0..3usize {
                let mut v = view(&[]);
                v[10 * 3] = Kind::Ball.idx();
                v[10 * 3 + 1] = c;
                v[20 * 3] = Kind::PICKABLE[k].idx();
                v[20 * 3 + 1] = 5;
                items.push(Item {
                    id: items.len(),
                    ids: msg(&[2 + u32::from(c), 20 + k as u32]),
                    view: v,
                    goal: goal(&tok, "pick up a ball"),
                    correct: true,
                });
            }
        }
        let r = language_report(&tok, &items);
        assert!(
            (r.topsim_cells.unwrap() - 1.0).abs() < 1e-12,
            "{:?}",
            r.topsim_cells
        );
        assert!(r.topsim_objects.unwrap() > 0.0);
    }
}
