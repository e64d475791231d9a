//! Losses of the referential game and the instruction generator
//! (spec §5.2, §5.3, §5.5, §5.6), each a scalar `[]` on the tape:
//! impatient hinge over the 10 positions, the lazy speaker's length
//! penalty, the supervised cross-entropy with teacher forcing, ETHER+'s
//! co-occurrence grounding of the prior cosines, and our optional
//! information bonus and collision penalty against the speaker's language
//! collapsing. To add a
//! loss: a function here taking the tape and the speaker / listener
//! outputs, and a test in `tests/suite/rg_game.rs` against a hand computation.

use crate::env::tokenizer::{EOS, GOAL_LEN, VOCAB};
use crate::rg::config::CoMode;
use autodiff::{Tape, Tensor, Var};
use rand::Rng;

/// `L_imp = (1/10) Σ_l H_l`, batch mean, for scores [B, 10, K] and one target
/// index per game (spec §5.3).
pub fn impatient_hinge(tape: &mut Tape, scores: Var, target: &[usize]) -> Var {
    let h = tape.hinge_impatient(scores, target);
    tape.mean_all(h)
}

/// β(l) = 64·(l − 1) for l = 1…10 (spec §5.5).
pub fn lazy_beta(l: usize) -> f32 {
    64.0 * (l as f32 - 1.0)
}

/// `L_lazy = (1/10) Σ_l β(l)·(−log(p_l(EoS) + 1e-8))`, batch mean, from the
/// decoder distributions p_l [B, 64] (unweighted: the caller applies 1e-5
/// and the accuracy gate, §5.7).
pub fn lazy_loss(tape: &mut Tape, probs: &[Var]) -> Var {
    let mut total = None;
    for (k, &p) in probs.iter().enumerate() {
        let beta = lazy_beta(k + 1);
        if beta == 0.0 {
            continue;
        }
        let nl = tape.neg_log_prob_at(p, EOS as usize, 1e-8);
        let m = tape.mean_all(nl);
        let term = tape.scale(m, beta / probs.len() as f32);
        total = Some(match total {
            Some(t) => tape.add(t, term),
            None => term,
        });
    }
    total.expect("lazy_loss: at least two positions")
}

/// The information bonus of `rg.info_weight` (our deviation [O], not in the
/// paper or the original code): `L_info = −(1/L) Σ_l [H(p̄_l) − mean_b H(p_l)]`
/// over the decoder distributions p_l [B, 64] of all L positions, where
/// p̄_l = mean_b p_l is the batch marginal and H(q) = −Σ_w q_w·log(q_w + 1e-8).
/// It is minus a batch estimate of the mutual information between the
/// stimulus and the token at each position: low when the speaker says
/// different things for different stimuli (marginal spread) and says each
/// one sharply (per-sample entropy low). Bounded by `−ln min(B, 64)` below
/// and 0 above; 0 when every row is the same distribution. Unweighted: the
/// caller applies `rg.info_weight`.
///
/// # Panics
/// If `probs` is empty.
pub fn information_loss(tape: &mut Tape, probs: &[Var]) -> Var {
    assert!(!probs.is_empty(), "information_loss: no positions");
    let mut total = None;
    for &p in probs {
        let b = tape.shape(p)[0] as f32;
        // Σ_w p̄ log p̄ = −H(p̄)
        let m = tape.mean_dim(p, 0, false);
        let me = tape.add_scalar(m, 1e-8);
        let lm = tape.log(me);
        let mlm = tape.mul(m, lm);
        let neg_h_marginal = tape.sum_all(mlm);
        // (1/B) Σ_b Σ_w p log p = −mean_b H(p_b)
        let pe = tape.add_scalar(p, 1e-8);
        let lp = tape.log(pe);
        let plp = tape.mul(p, lp);
        let s = tape.sum_all(plp);
        let neg_h_sample = tape.scale(s, 1.0 / b);
        // −(H(p̄) − mean H(p)) = neg_h_marginal − neg_h_sample
        let d = tape.sub(neg_h_marginal, neg_h_sample);
        let term = tape.scale(d, 1.0 / probs.len() as f32);
        total = Some(match total {
            Some(t) => tape.add(t, term),
            None => term,
        });
    }
    total.expect("non-empty")
}

/// The collision penalty of `rg.collision_weight` (our deviation [O], not in
/// the paper or the original code): the probability that two different
/// stimuli of the batch get the same message, averaged over the B(B − 1)
/// ordered pairs. Messages are compared through their first EoS (the
/// listener reads no further), each position's token drawn independently
/// from its decoder distribution p_l [B, 64]:
/// `P_ij = Σ_l (Π_{m<l} s_m) e_l + Π_m s_m`, with `s_m = Σ_{w≠EoS} p_im(w) p_jm(w)`
/// (both say the same word, not EoS) and `e_l = p_il(EoS) p_jl(EoS)` (both
/// stop at l). Two candidates with one message are what caps the listener
/// (`PassStats::message_ceiling`); the per-position information bonus does
/// not see that the positions repeat one another, this penalty does.
/// 1 when every row says one fixed message, 0 when no two can coincide.
/// Unweighted: the caller applies `rg.collision_weight`.
///
/// # Panics
/// If `probs` is empty or the batch has fewer than 2 rows.
#[track_caller]
pub fn collision_loss(tape: &mut Tape, probs: &[Var]) -> Var {
    assert!(!probs.is_empty(), "collision_loss: no positions");
    let b = tape.shape(probs[0])[0];
    assert!(b >= 2, "collision_loss: batch {b}, needs 2 rows");
    let mut prefix: Option<Var> = None;
    let mut total: Option<Var> = None;
    let add = |tape: &mut Tape, acc: Option<Var>, v: Var| match acc {
        Some(a) => tape.add(a, v),
        None => v,
    };
    for &p in probs {
        let all = tape.matmul_t(p, false, p, true);
        let pe = tape.narrow(p, 1, EOS as usize, 1);
        let e = tape.matmul_t(pe, false, pe, true);
        let s = tape.sub(all, e);
        let stop = match prefix {
            Some(q) => tape.mul(q, e),
            None => e,
        };
        total = Some(add(tape, total, stop));
        prefix = Some(match prefix {
            Some(q) => tape.mul(q, s),
            None => s,
        });
    }
    let full = add(tape, total, prefix.expect("non-empty"));
    // off-diagonal mean: the pair of a stimulus with itself is no collision
    let mut off = vec![1.0f32; b * b];
    off.iter_mut().step_by(b + 1).for_each(|v| *v = 0.0);
    let mask = tape.input(Tensor::from_vec(&[b, b], off));
    let m = tape.mul(full, mask);
    let s = tape.sum_all(m);
    tape.scale(s, 1.0 / (b * (b - 1)) as f32)
}

/// `L_sup = mean_b (1/10) Σ_l CE(z_l, g_l)` over all 10 positions (EoS padding
/// included) on the raw logits z_l [B, 64] of a teacher-forced pass (spec §5.2).
/// `goals` is [B·10].
///
/// # Panics
/// If `goals.len() != B·10`.
#[track_caller]
pub fn supervised_loss(tape: &mut Tape, logits: &[Var], goals: &[u32]) -> Var {
    let b = tape.shape(logits[0])[0];
    assert_eq!(
        goals.len(),
        b * GOAL_LEN,
        "supervised_loss: goals {} for batch {b}",
        goals.len()
    );
    let mut total = None;
    for (l, &z) in logits.iter().enumerate() {
        let t: Vec<usize> = (0..b).map(|i| goals[i * GOAL_LEN + l] as usize).collect();
        let ce = tape.cross_entropy(z, &t, None);
        let term = tape.scale(ce, 1.0 / logits.len() as f32);
        total = Some(match total {
            Some(s) => tape.add(s, term),
            None => term,
        });
    }
    total.expect("supervised_loss: no positions")
}

/// Fraction of correct greedy tokens over the positions where the goal is not
/// EoS (spec §5.2's validation accuracy); `ids` from a teacher-forced pass.
pub fn supervised_accuracy(ids: &[[u32; GOAL_LEN]], goals: &[u32]) -> f64 {
    let (hit, n) = token_hits(ids, goals);
    if n == 0 {
        0.0
    } else {
        hit as f64 / n as f64
    }
}

/// (correct tokens, counted tokens) behind [`supervised_accuracy`], for
/// callers that pool the counts over several batches.
pub fn token_hits(ids: &[[u32; GOAL_LEN]], goals: &[u32]) -> (usize, usize) {
    let (mut hit, mut n) = (0usize, 0usize);
    for (i, row) in ids.iter().enumerate() {
        for (l, &w) in row.iter().enumerate() {
            let g = goals[i * GOAL_LEN + l];
            if g != EOS {
                n += 1;
                hit += usize::from(w == g);
            }
        }
    }
    (hit, n)
}

/// The constant parts of the co-occurrence loss: targets t [B, 64] and
/// weights M [B, 64] (token mask, and in `positives_only` the presence).
pub fn cooccurrence_targets<R: Rng + ?Sized>(
    goals: &[[u32; GOAL_LEN]],
    mode: CoMode,
    eps_max: f64,
    rng: &mut R,
) -> (Tensor, Tensor) {
    let b = goals.len();
    let mut present = vec![false; b * VOCAB];
    for (i, g) in goals.iter().enumerate() {
        for &w in g {
            present[i * VOCAB + w as usize] = true;
        }
    }
    let eps: Vec<f32> = (0..VOCAB)
        .map(|_| rng.random_range(0.0..=eps_max) as f32)
        .collect();
    let mut t = Tensor::zeros(&[b, VOCAB]);
    let mut m = Tensor::zeros(&[b, VOCAB]);
    for w in 0..VOCAB {
        let count = (0..b).filter(|&i| present[i * VOCAB + w]).count();
        // zero entropy over the batch (in every goal or in none): no signal
        let on = count > 0 && count < b;
        for i in 0..b {
            let p = present[i * VOCAB + w];
            t.data_mut()[i * VOCAB + w] = if p { 1.0 - eps[w] } else { eps[w] - 1.0 };
            let keep = on && (p || mode == CoMode::Dual);
            m.data_mut()[i * VOCAB + w] = f32::from(u8::from(keep));
        }
    }
    (t, m)
}

/// `L_co = λ · mean_b (1/64) Σ_w M_w (c_{b,w} − t_{b,w})²` for cosines
/// `cos` [B, 64] (spec §5.6), with `(targets, mask)` from [`cooccurrence_targets`].
pub fn cooccurrence_loss(
    tape: &mut Tape,
    cos: Var,
    targets: Tensor,
    mask: Tensor,
    lambda: f64,
) -> Var {
    let b = tape.shape(cos)[0];
    let t = tape.input(targets);
    let m = tape.input(mask);
    let d = tape.sub(cos, t);
    let sq = tape.square(d);
    let w = tape.mul(sq, m);
    let s = tape.sum_all(w);
    tape.scale(s, (lambda / (VOCAB * b) as f64) as f32)
}
