//! R2D2's masked sequence loss on plain arrays (spec §5.1, steps 3–7).
//!
//! The networks run on the tape and produce Q-values for the training window;
//! everything after that is scalar bookkeeping per (sequence, step), so it is
//! computed here directly, together with its gradient with respect to the
//! online Q-values. The learner seeds `Tape::backward_with` with that gradient.
//! This keeps the TD target (double-Q, mixed n-step, masks) in one readable
//! function with its own tests instead of spread over tape ops.

/// One batch of training windows, row-major `[B, T]` (or `[B, T, A]`).
#[derive(Clone, Debug)]
pub struct SequenceBatch<'a> {
    pub batch: usize,
    pub steps: usize,
    pub actions: usize,
    /// Online Q(s_t, ·) over the training window, `[B, T, A]`.
    pub q_online: &'a [f32],
    /// Target-network Q(s_t, ·), `[B, T, A]`.
    pub q_target: &'a [f32],
    /// Action taken at each step, `[B, T]`.
    pub taken: &'a [usize],
    /// Stored feedback of each transition, `[B, T]`.
    pub rewards: &'a [f32],
    /// Whether each transition ended its episode, `[B, T]`.
    pub dones: &'a [bool],
    /// Importance-sampling weight of each sequence, `[B]`.
    pub is_weights: &'a [f32],
}

/// Hyper-parameters of the loss (spec §3.1).
#[derive(Clone, Copy, Debug)]
pub struct LossParams {
    pub discount: f64,
    pub n_step: usize,
    /// η: mix of max and mean |δ| in the sequence priority.
    pub priority_eta: f64,
    /// α: priority exponent.
    pub priority_exponent: f64,
}

/// Loss value, gradient and new priorities for one batch.
#[derive(Clone, Debug)]
pub struct SequenceLoss {
    /// `0.5 · mean_{b,t}(w_b δ² m)`.
    pub loss: f64,
    /// ∂loss/∂Q_online, `[B, T, A]`: non-zero only at the taken action.
    pub grad_q_online: Vec<f32>,
    /// New sequence priorities `(η max|δm| + (1−η) mean|δm| + 2e-4)^α`, `[B]`.
    pub priorities: Vec<f64>,
    /// Mean |δ·m| over the batch (a diagnostic).
    pub mean_abs_td: f64,
}

use tensor::reduce::argmax;

/// Double-Q, mixed n-step targets, masks, loss, gradient and priorities.
///
/// # Panics
/// If an array length does not match the batch dimensions or `n_step` ≥ T.
#[track_caller]
pub fn sequence_loss(b: &SequenceBatch, p: &LossParams) -> SequenceLoss {
    let (bs, t_len, na) = (b.batch, b.steps, b.actions);
    assert_eq!(
        b.q_online.len(),
        bs * t_len * na,
        "sequence_loss: q_online length"
    );
    assert_eq!(
        b.q_target.len(),
        bs * t_len * na,
        "sequence_loss: q_target length"
    );
    for (name, len) in [
        ("taken", b.taken.len()),
        ("rewards", b.rewards.len()),
        ("dones", b.dones.len()),
    ] {
        assert_eq!(
            len,
            bs * t_len,
            "sequence_loss: {name} has {len}, [{bs}, {t_len}] expected"
        );
    }
    assert_eq!(b.is_weights.len(), bs, "sequence_loss: is_weights length");
    assert!(
        p.n_step >= 1 && p.n_step < t_len,
        "sequence_loss: n_step {} must be in 1..{t_len}",
        p.n_step
    );
    let n = p.n_step;
    let mut grad = vec![0.0f32; bs * t_len * na];
    let mut priorities = Vec::with_capacity(bs);
    let mut loss_sum = 0.0f64;
    let mut abs_sum = 0.0f64;
    let norm = (bs * t_len) as f64;
    let mut qbar = vec![0.0f64; t_len];
    for s in 0..bs {
        let row = s * t_len;
        // Step 3: double-Q bootstrap values.
        for (t, q) in qbar.iter_mut().enumerate() {
            let off = (row + t) * na;
            let a_star = argmax(&b.q_online[off..off + na]);
            *q = b.q_target[off + a_star] as f64;
        }
        let mut max_abs = 0.0f64;
        let mut mean_abs = 0.0f64;
        for t in 0..t_len {
            // Step 4: y_t, with r = 0, nd = 1 and q̄_{T} beyond the window.
            let mut y = 0.0f64;
            let mut disc = 1.0f64;
            let mut alive = 1.0f64;
            for k in 0..n {
                let i = t + k;
                if i < t_len {
                    y += disc * alive * b.rewards[row + i] as f64;
                    if b.dones[row + i] {
                        alive = 0.0;
                    }
                }
                disc *= p.discount;
            }
            y += disc * alive * qbar[(t + n).min(t_len - 1)];
            // Steps 5–6.
            let off = (row + t) * na;
            let a = b.taken[row + t];
            assert!(a < na, "sequence_loss: action {a} out of range 0..{na}");
            let delta = y - b.q_online[off + a] as f64;
            let m = if t + n < t_len || b.dones[row + t] {
                1.0
            } else {
                0.0
            };
            let w = b.is_weights[s] as f64;
            loss_sum += w * delta * delta * m;
            grad[off + a] = (-w * delta * m / norm) as f32;
            let ad = (delta * m).abs();
            max_abs = max_abs.max(ad);
            mean_abs += ad;
        }
        mean_abs /= t_len as f64;
        abs_sum += mean_abs;
        let mix = p.priority_eta * max_abs + (1.0 - p.priority_eta) * mean_abs + 2e-4;
        priorities.push(mix.powf(p.priority_exponent));
    }
    SequenceLoss {
        loss: 0.5 * loss_sum / norm,
        grad_q_online: grad,
        priorities,
        mean_abs_td: abs_sum / bs as f64,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params() -> LossParams {
        LossParams {
            discount: 0.5,
            n_step: 2,
            priority_eta: 0.9,
            priority_exponent: 1.0,
        }
    }

    /// One sequence of 4 steps, 2 actions, worked by hand.
    #[test]
    fn targets_masks_and_priorities_by_hand() {
        // Online Q: argmax is action 1 at every step; target Q at action 1 = 10, 20, 30, 40.
        let q_on = [0.0, 1.0, 0.0, 1.0, 0.0, 1.0, 0.0, 1.0];
        let q_tg = [0.0, 10.0, 0.0, 20.0, 0.0, 30.0, 0.0, 40.0];
        let taken = [0, 0, 0, 0];
        let rewards = [1.0, 2.0, 3.0, 4.0];
        let dones = [false, true, false, false];
        let batch = SequenceBatch {
            batch: 1,
            steps: 4,
            actions: 2,
            q_online: &q_on,
            q_target: &q_tg,
            taken: &taken,
            rewards: &rewards,
            dones: &dones,
            is_weights: &[1.0],
        };
        let out = sequence_loss(&batch, &params());
        // t0: 1 + 0.5·2 (done at t1 cuts the bootstrap) = 2
        // t1: 2 (done)                                   = 2
        // t2: 3 + 0.5·4 + 0.25·q̄_3(=40)                 = 15  (index 4 clamps to 3)
        // t3: 4 + 0 + 0.25·40                            = 14
        // masks: t0, t1 = 1 (t + n < T); t2, t3 = done_t = 0.
        // δ = y − Q_on(s, a=0) = y − 0.
        let want_loss = 0.5 * (2.0f64.powi(2) + 2.0f64.powi(2)) / 4.0;
        assert!((out.loss - want_loss).abs() < 1e-12, "{}", out.loss);
        assert_eq!(out.grad_q_online[0], -2.0 / 4.0);
        assert_eq!(out.grad_q_online[2], -2.0 / 4.0);
        assert_eq!(out.grad_q_online[4], 0.0);
        assert_eq!(out.grad_q_online[1], 0.0);
        let want_p = 0.9 * 2.0 + 0.1 * (4.0 / 4.0) + 2e-4;
        assert!((out.priorities[0] - want_p).abs() < 1e-12);
    }

    #[test]
    fn gradient_matches_finite_differences() {
        let (bs, t, na) = (2, 5, 3);
        let q_on: Vec<f32> = (0..bs * t * na)
            .map(|i| ((i * 37 % 11) as f32) * 0.1)
            .collect();
        let q_tg: Vec<f32> = (0..bs * t * na)
            .map(|i| ((i * 17 % 7) as f32) * 0.2)
            .collect();
        let taken: Vec<usize> = (0..bs * t).map(|i| i % na).collect();
        let rewards: Vec<f32> = (0..bs * t)
            .map(|i| if i % 4 == 0 { 1.0 } else { -1.0 })
            .collect();
        let dones: Vec<bool> = (0..bs * t).map(|i| i == 6 || i == 9).collect();
        let w = [0.7, 1.3];
        let p = LossParams {
            discount: 0.98,
            n_step: 3,
            priority_eta: 0.9,
            priority_exponent: 0.9,
        };
        let eval = |q: &[f32]| {
            let b = SequenceBatch {
                batch: bs,
                steps: t,
                actions: na,
                q_online: q,
                q_target: &q_tg,
                taken: &taken,
                rewards: &rewards,
                dones: &dones,
                is_weights: &w,
            };
            sequence_loss(&b, &p)
        };
        let base = eval(&q_on);
        for (s, &a) in taken.iter().enumerate() {
            let i = s * na + a;
            let h = 1e-3f32;
            let mut qp = q_on.clone();
            qp[i] += h;
            let mut qm = q_on.clone();
            qm[i] -= h;
            let (lp, lm) = (eval(&qp), eval(&qm));
            let num = (lp.loss - lm.loss) / (2.0 * h as f64);
            let ana = base.grad_q_online[i] as f64;
            // Targets are detached, so a perturbation that flips the double-Q
            // argmax would move the target too: skip near-ties for the max.
            let off = s * na;
            let row = &q_on[off..off + na];
            let mx = row.iter().cloned().fold(f32::MIN, f32::max);
            let near_tie = row.iter().filter(|&&v| (mx - v).abs() < 2e-3).count() > 1;
            if !near_tie {
                assert!(
                    (num - ana).abs() < 1e-4,
                    "step {s}: numeric {num} vs analytic {ana}"
                );
            }
        }
    }
}
