//! One R2D2 learner update, exactly as spec §5.1 lists it:
//!
//! 1. sample B sequences (stratified, proportional) with IS weights;
//! 2. encode each distinct goal of the batch once, online (with gradient)
//!    and target;
//! 3. burn-in: online and target nets over the first `burn_in` steps from the
//!    stored state, without gradient;
//! 4. training window: the online net with BPTT from its burned-in state, the
//!    target net from its own; the state is zeroed after every `done`;
//! 5. `sequence_loss` (double-Q mixed n-step targets, masks, priorities), the
//!    backward seeded with ∂loss/∂Q_online, global-norm clip, Adam;
//! 6. BatchNorm running statistics folded (online: burn-in then window;
//!    target: its own forward passes — they are never copied), then Polyak
//!    (or a hard copy every N updates), then the new priorities.
//!
//! Each forward pass runs on its own reused tape: the target's parameters
//! share ids with the online ones, and a tape keeps one leaf per id, so
//! mixing them (or grad and no-grad uses of one id) on one tape would be
//! wrong. To add a variant of the update, add a config field and branch here.
//!
//! Every update records its per-phase wall times in [`Learner::phases`]
//! (the phases of `../shared/peers/torch_peer.py`'s `r2d2_update/64x20`, so
//! the two breakdowns compare line by line); `benches/r2d2.rs` prints their
//! medians and the training loop logs their means to `timing.jsonl`.

use super::loss::{sequence_loss, LossParams, SequenceBatch};
use super::network::{distinct_goals, AgentNet, StepInputs, Unrolled, N_ACTIONS};
use super::replay::{Replay, SampledBatch, Sequence};
use crate::config::{R2d2Config, TargetUpdate};
use autodiff::tape::BnUpdate;
use autodiff::{Params, Tape, Tensor, Var};
use nn::{Adam, AdamConfig, Buffers, LstmState, Mode};
use rand::Rng;
use rayon::prelude::*;
use std::ops::Range;
use std::sync::Arc;
use std::time::Instant;

/// Diagnostics of one update.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct UpdateStats {
    pub loss: f64,
    /// Global gradient norm before clipping.
    pub grad_norm: f64,
    pub mean_abs_td: f64,
}

/// Wall time of each phase of the last update, in milliseconds. The
/// target net's burn-in counts under `target_fwd` (as in the peer, whose
/// target runs over all steps at once).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct UpdatePhases {
    /// Online and target goal encoders over the batch's distinct goals.
    pub goal_enc: f64,
    /// Online burn-in (no gradient).
    pub burn_in: f64,
    /// Online training window (recorded for BPTT).
    pub online_fwd: f64,
    /// Target burn-in and training window (no gradient).
    pub target_fwd: f64,
    /// Sequence loss, priorities and ∂loss/∂Q.
    pub loss: f64,
    /// Backward through the online training tape.
    pub backward: f64,
    /// Global-norm gradient clip.
    pub clip: f64,
    /// Adam step and the BatchNorm running-statistic folds.
    pub adam: f64,
    /// Polyak average (or hard copy) of the target, and the new priorities.
    pub polyak: f64,
}

impl UpdatePhases {
    /// `(name, ms)` in update order; the names are the peer's.
    pub fn named(&self) -> [(&'static str, f64); 9] {
        [
            ("goal_enc", self.goal_enc),
            ("burn_in", self.burn_in),
            ("online_fwd", self.online_fwd),
            ("target_fwd", self.target_fwd),
            ("loss", self.loss),
            ("backward", self.backward),
            ("clip", self.clip),
            ("adam", self.adam),
            ("polyak", self.polyak),
        ]
    }

    /// Sum of the phases.
    pub fn total(&self) -> f64 {
        self.named().iter().map(|(_, v)| v).sum()
    }
}

/// Milliseconds since `*t`, and restart `*t`.
fn lap(t: &mut Instant) -> f64 {
    let now = Instant::now();
    let ms = (now - *t).as_secs_f64() * 1e3;
    *t = now;
    ms
}

/// The learner: online and target parameters, the optimiser, reused tapes.
pub struct Learner {
    pub net: AgentNet,
    pub online: Params,
    pub target: Params,
    pub adam: Adam,
    pub updates: u64,
    pub cfg: R2d2Config,
    /// Phase times of the last update (not deterministic: never a metric).
    pub phases: UpdatePhases,
    burn_tape: Tape,
    train_tape: Tape,
    target_tape: Tape,
}

/// One sampled batch laid out time-major (row t·B + b) for the networks.
struct Batch {
    b: usize,
    len: usize,
    goal_list: Vec<[u8; 10]>,
    goal_idx: Vec<usize>,
    h0: Tensor,
    c0: Tensor,
    /// Per-row inputs over the whole sequence.
    inputs: StepInputs,
    actions: Vec<usize>,
    rewards: Vec<f32>,
    dones: Vec<bool>,
}

impl Batch {
    fn new(seqs: &[&Sequence], hidden: usize) -> Self {
        let b = seqs.len();
        let len = seqs[0].steps.len();
        let rows = b * len;
        let mut goals = Vec::with_capacity(rows);
        let mut inputs = StepInputs {
            steps: len,
            batch: b,
            prev_actions: Vec::with_capacity(rows),
            prev_rewards: Vec::with_capacity(rows),
            reset: Vec::with_capacity(rows),
        };
        let (mut actions, mut rewards, mut dones) = (vec![], vec![], vec![]);
        for t in 0..len {
            for s in seqs {
                let tr = &s.steps[t];
                goals.push(tr.goal);
                inputs.prev_actions.push(tr.prev_action as usize);
                inputs.prev_rewards.push(tr.prev_reward);
                inputs.reset.push(t > 0 && s.steps[t - 1].done);
                actions.push(tr.action as usize);
                rewards.push(tr.reward);
                dones.push(tr.done);
            }
        }
        let (goal_list, goal_idx) = distinct_goals(&goals);
        let mut h0 = Vec::with_capacity(b * hidden);
        let mut c0 = Vec::with_capacity(b * hidden);
        for s in seqs {
            h0.extend_from_slice(&s.steps[0].state_h);
            c0.extend_from_slice(&s.steps[0].state_c);
        }
        Self {
            b,
            len,
            goal_list,
            goal_idx,
            h0: Tensor::from_vec(&[b, hidden], h0),
            c0: Tensor::from_vec(&[b, hidden], c0),
            inputs,
            actions,
            rewards,
            dones,
        }
    }

    /// Inputs of steps `t0..t1`.
    fn segment(&self, t0: usize, t1: usize) -> StepInputs {
        let r = t0 * self.b..t1 * self.b;
        StepInputs {
            steps: t1 - t0,
            batch: self.b,
            prev_actions: self.inputs.prev_actions[r.clone()].to_vec(),
            prev_rewards: self.inputs.prev_rewards[r.clone()].to_vec(),
            reset: self.inputs.reset[r].to_vec(),
        }
    }
}

/// Steps `steps` of a batch with their frames, `[len·B, C, S, S]` f32 in
/// [0, 1] (time-major).
struct Segment {
    steps: Range<usize>,
    obs: Arc<Tensor>,
}

/// The [`Segment`] of steps `steps`, its frames in a buffer from `tape`'s
/// pool. The online and target nets read the same frames, so
/// [`Learner::forward`] converts each segment once and hands the tensor to
/// both tapes; it is taken from the target tape, which is cleared last and
/// so gets the buffer back for the next update.
fn segment(tape: &mut Tape, net: &AgentNet, seqs: &[&Sequence], steps: Range<usize>) -> Segment {
    let ol = net.obs_len();
    let s = net.obs_size;
    let b = seqs.len();
    let t0 = steps.start;
    let mut o = tape.alloc(&[steps.len() * b, net.in_channels, s, s]);
    // One frame per row, rows split over the threads: each element is the
    // same division whatever the split.
    o.data_mut()
        .par_chunks_exact_mut(ol)
        .enumerate()
        .for_each(|(row, dst)| {
            let src = &seqs[row % b].steps[t0 + row / b].obs;
            for (d, &v) in dst.iter_mut().zip(src) {
                *d = v as f32 / 255.0;
            }
        });
    Segment {
        steps,
        obs: Arc::new(o),
    }
}

/// Run `net` with `params` over a segment of the batch from `state`.
fn run_segment(
    tape: &mut Tape,
    net: &AgentNet,
    params: &Params,
    batch: &Batch,
    seg: &Segment,
    goal_enc: Var,
    state: LstmState,
) -> Unrolled {
    let (t0, t1) = (seg.steps.start, seg.steps.end);
    let obs = tape.input(Arc::clone(&seg.obs));
    let e = tape.index_select(goal_enc, 0, &batch.goal_idx[t0 * batch.b..t1 * batch.b]);
    let inp = batch.segment(t0, t1);
    net.unroll(tape, params, &inp, obs, e, state.h, state.c, Mode::Train)
}

/// `[T·B, A]` time-major rows → `[B, T, A]`, or back with `to_time_major`.
fn transpose_bt(x: &[f32], t_len: usize, b: usize, a: usize, to_time_major: bool) -> Vec<f32> {
    let mut out = vec![0.0; x.len()];
    for t in 0..t_len {
        for s in 0..b {
            let tm = (t * b + s) * a;
            let bm = (s * t_len + t) * a;
            let (src, dst) = if to_time_major { (bm, tm) } else { (tm, bm) };
            out[dst..dst + a].copy_from_slice(&x[src..src + a]);
        }
    }
    out
}

/// `[T, B]` time-major scalars → `[B, T]`.
fn bt<T: Copy + Default>(x: &[T], t_len: usize, b: usize) -> Vec<T> {
    let mut out = vec![T::default(); x.len()];
    for t in 0..t_len {
        for s in 0..b {
            out[s * t_len + t] = x[t * b + s];
        }
    }
    out
}

impl Learner {
    /// A learner whose target starts as a copy of `online` (buffers included).
    pub fn new(net: AgentNet, online: Params, cfg: &R2d2Config) -> Self {
        let adam = Adam::new(AdamConfig {
            lr: cfg.learning_rate as f32,
            beta1: cfg.adam_beta1,
            beta2: cfg.adam_beta2,
            eps: cfg.adam_eps as f32,
        });
        Self {
            net,
            target: online.clone(),
            online,
            adam,
            updates: 0,
            cfg: cfg.clone(),
            phases: UpdatePhases::default(),
            burn_tape: Tape::no_grad(),
            train_tape: Tape::new(),
            target_tape: Tape::no_grad(),
        }
    }

    /// Draw a stratified proportional batch of `batch_size` sequences.
    pub fn sample<R: Rng>(&self, replay: &Replay, rng: &mut R) -> SampledBatch {
        let u: Vec<f64> = (0..self.cfg.batch_size).map(|_| rng.random()).collect();
        replay.sample(&u)
    }

    /// Forward both nets over the batch, returning the loss terms; leaves the
    /// online training-window Q node on `train_tape` for the backward.
    fn forward(
        &mut self,
        replay: &Replay,
        sampled: &SampledBatch,
    ) -> (super::loss::SequenceLoss, Var, usize, usize) {
        let seqs: Vec<&Sequence> = sampled.slots.iter().map(|&s| replay.get(s)).collect();
        let hidden = self.net.cfg.lstm_hidden;
        let batch = Batch::new(&seqs, hidden);
        let (b, len, burn) = (batch.b, batch.len, self.cfg.burn_in);
        let t_len = len - burn;
        let net = &self.net;
        for t in [
            &mut self.burn_tape,
            &mut self.train_tape,
            &mut self.target_tape,
        ] {
            t.clear();
        }

        let mut clock = Instant::now();
        // Goal encodings, once per distinct goal.
        let e_on = net.encode_goals(&mut self.train_tape, &self.online, &batch.goal_list);
        let e_tg = net.encode_goals(&mut self.target_tape, &self.target, &batch.goal_list);
        self.phases.goal_enc = lap(&mut clock);

        // The frames of both segments, converted once and shared by the
        // online and target tapes (the conversion counts under burn_in).
        let seg_burn = (burn > 0).then(|| segment(&mut self.target_tape, net, &seqs, 0..burn));
        let seg_win = segment(&mut self.target_tape, net, &seqs, burn..len);

        // Online burn-in without gradient from the stored state.
        let (mut h_on, mut c_on) = (batch.h0.clone(), batch.c0.clone());
        if let Some(seg) = &seg_burn {
            let bt_ = &mut self.burn_tape;
            let e = bt_.input(self.train_tape.value(e_on).clone());
            let h = bt_.input(batch.h0.clone());
            let c = bt_.input(batch.c0.clone());
            let u = run_segment(bt_, net, &self.online, &batch, seg, e, LstmState { h, c });
            h_on = bt_.value(u.h).clone();
            c_on = bt_.value(u.c).clone();
        }
        self.phases.burn_in = lap(&mut clock);

        // Training window: online with BPTT.
        let tt = &mut self.train_tape;
        let h = tt.input(h_on);
        let c = tt.input(c_on);
        let on = run_segment(
            tt,
            net,
            &self.online,
            &batch,
            &seg_win,
            e_on,
            LstmState { h, c },
        );
        self.phases.online_fwd = lap(&mut clock);

        // Target without gradient: burn-in from the stored state, then the
        // window (its own tape, so the order relative to the online passes
        // changes nothing).
        let mut h_tg = self.target_tape.input(batch.h0.clone());
        let mut c_tg = self.target_tape.input(batch.c0.clone());
        if let Some(seg) = &seg_burn {
            let u = run_segment(
                &mut self.target_tape,
                net,
                &self.target,
                &batch,
                seg,
                e_tg,
                LstmState { h: h_tg, c: c_tg },
            );
            h_tg = u.h;
            c_tg = u.c;
        }
        let tg = run_segment(
            &mut self.target_tape,
            net,
            &self.target,
            &batch,
            &seg_win,
            e_tg,
            LstmState { h: h_tg, c: c_tg },
        );
        self.phases.target_fwd = lap(&mut clock);

        let w = b * t_len;
        let r = burn * b..len * b;
        let q_on = transpose_bt(
            self.train_tape.value(on.q).data(),
            t_len,
            b,
            N_ACTIONS,
            false,
        );
        let q_tg = transpose_bt(
            self.target_tape.value(tg.q).data(),
            t_len,
            b,
            N_ACTIONS,
            false,
        );
        let taken = bt(&batch.actions[r.clone()], t_len, b);
        let rewards = bt(&batch.rewards[r.clone()], t_len, b);
        let dones = bt(&batch.dones[r], t_len, b);
        debug_assert_eq!(taken.len(), w);
        let loss = sequence_loss(
            &SequenceBatch {
                batch: b,
                steps: t_len,
                actions: N_ACTIONS,
                q_online: &q_on,
                q_target: &q_tg,
                taken: &taken,
                rewards: &rewards,
                dones: &dones,
                is_weights: &sampled.weights,
            },
            &LossParams {
                discount: self.cfg.discount,
                n_step: self.cfg.n_step,
                priority_eta: self.cfg.priority_eta,
                priority_exponent: self.cfg.priority_exponent,
            },
        );
        self.phases.loss = lap(&mut clock);
        (loss, on.q, t_len, b)
    }

    /// The loss of the current parameters on `sampled` (forward only; nothing
    /// is updated, BN statistics are discarded).
    pub fn loss_on(&mut self, replay: &Replay, sampled: &SampledBatch) -> f64 {
        let (loss, ..) = self.forward(replay, sampled);
        loss.loss
    }

    /// One full update on `sampled` (spec §5.1), then the new priorities.
    pub fn update(&mut self, replay: &mut Replay, sampled: &SampledBatch) -> UpdateStats {
        let (loss, q_var, t_len, b) = self.forward(replay, sampled);
        let mut clock = Instant::now();
        let seed = transpose_bt(&loss.grad_q_online, t_len, b, N_ACTIONS, true);
        let mut grads = self
            .train_tape
            .backward_with(q_var, Tensor::from_vec(&[t_len * b, N_ACTIONS], seed));
        self.phases.backward = lap(&mut clock);
        let grad_norm = nn::clip_grad_norm(&mut grads, self.cfg.grad_clip_norm as f32) as f64;
        self.phases.clip = lap(&mut clock);
        // Take the BN statistics, then drop the tapes' shares of the
        // parameters so the in-place updates below do not copy them.
        let online_bn: Vec<BnUpdate> = std::mem::take(&mut self.burn_tape.bn_updates)
            .into_iter()
            .chain(std::mem::take(&mut self.train_tape.bn_updates))
            .collect();
        let target_bn = std::mem::take(&mut self.target_tape.bn_updates);
        for t in [
            &mut self.burn_tape,
            &mut self.train_tape,
            &mut self.target_tape,
        ] {
            t.clear();
        }
        self.adam.step(&mut self.online, &grads);
        self.train_tape.recycle(grads);
        nn::fold_bn_updates(&mut self.online, &online_bn, nn::BN_MOMENTUM);
        nn::fold_bn_updates(&mut self.target, &target_bn, nn::BN_MOMENTUM);
        self.phases.adam = lap(&mut clock);
        self.updates += 1;
        match self.cfg.target_update {
            TargetUpdate::Polyak => nn::soft_update(
                &mut self.target,
                &self.online,
                self.cfg.polyak_tau as f32,
                Buffers::Keep,
            ),
            TargetUpdate::Hard => {
                if self
                    .updates
                    .is_multiple_of(self.cfg.hard_update_interval as u64)
                {
                    nn::hard_update(&mut self.target, &self.online, Buffers::Keep);
                }
            }
        }
        replay.update_priorities(&sampled.slots, &loss.priorities);
        self.phases.polyak = lap(&mut clock);
        UpdateStats {
            loss: loss.loss,
            grad_norm,
            mean_abs_td: loss.mean_abs_td,
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::config::IsWeights;
    use crate::r2d2::replay::{SequenceDeque, Transition};
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    pub(crate) use crate::r2d2::network::tests::tiny_cfg as tiny_net_cfg;

    /// A replay of random tiny sequences (3 planes of 16×16).
    fn tiny_replay(cfg: &R2d2Config, rng: &mut ChaCha8Rng) -> Replay {
        let mut replay = Replay::new(16, cfg.is_exponent, IsWeights::Original);
        let mut deque = SequenceDeque::new(cfg.unroll, cfg.overlap);
        for i in 0..120 {
            let done = rng.random::<f32>() < 0.15;
            let t = Transition {
                obs: (0..3 * 16 * 16).map(|_| rng.random::<u8>()).collect(),
                goal: [(i % 3 + 1) as u8, 2, 0, 0, 0, 0, 0, 0, 0, 0],
                prev_action: rng.random_range(0..7),
                prev_reward: 0.0,
                action: rng.random_range(0..7),
                reward: if done { 0.7 } else { -1.0 },
                done,
                state_h: (0..6).map(|_| rng.random_range(-0.1..0.1)).collect(),
                state_c: (0..6).map(|_| rng.random_range(-0.1..0.1)).collect(),
            };
            if let Some(s) = deque.push(t) {
                replay.push(s);
            }
        }
        replay
    }

    fn tiny_cfg() -> R2d2Config {
        R2d2Config {
            unroll: 8,
            overlap: 4,
            burn_in: 3,
            n_step: 2,
            batch_size: 4,
            learning_rate: 1e-3,
            ..R2d2Config::default()
        }
    }

    fn learner(cfg: &R2d2Config) -> Learner {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut p = Params::new();
        let net = AgentNet::new(&tiny_net_cfg(), 3, 16, &mut p, "r2d2", &mut rng);
        Learner::new(net, p, cfg)
    }

    fn one_update(cfg: &R2d2Config) -> (f64, f64, UpdateStats, Learner) {
        let mut rng = ChaCha8Rng::seed_from_u64(4);
        let mut replay = tiny_replay(cfg, &mut rng);
        let mut l = learner(cfg);
        let batch = l.sample(&replay, &mut rng);
        let before = l.loss_on(&replay, &batch);
        let stats = l.update(&mut replay, &batch);
        let after = l.loss_on(&replay, &batch);
        (before, after, stats, l)
    }

    #[test]
    fn one_update_decreases_the_loss_and_is_reproducible() {
        let cfg = tiny_cfg();
        let (before, after, stats, l1) = one_update(&cfg);
        eprintln!(
            "learner tiny: loss {before:.6} -> {after:.6}, grad norm {:.4}",
            stats.grad_norm
        );
        assert_eq!(stats.loss, before, "the update's loss is the forward loss");
        assert!(after < before, "loss did not decrease: {before} -> {after}");
        assert!(stats.grad_norm > 0.0 && stats.grad_norm.is_finite());
        let (b2, a2, s2, l2) = one_update(&cfg);
        assert_eq!((before, after, stats), (b2, a2, s2));
        for id in l1.online.ids() {
            assert_eq!(
                l1.online.get(id),
                l2.online.get(id),
                "{}",
                l1.online.name(id)
            );
            assert_eq!(
                l1.target.get(id),
                l2.target.get(id),
                "{}",
                l1.target.name(id)
            );
        }
        // The target moved by Polyak; its BN running stats were folded from
        // its own passes, not copied from the online net.
        let fresh = learner(&cfg);
        let w = l1.online.id("r2d2.head.value.weight").unwrap();
        assert_ne!(l1.target.get(w), fresh.target.get(w));
        assert_ne!(l1.target.get(w), l1.online.get(w));
        let rm = l1.online.id("r2d2.encoder.bn0.running_mean").unwrap();
        assert_ne!(l1.target.get(rm), fresh.target.get(rm));
        // (Equal to the online stats here only because both nets started
        // equal and saw the same frames.)
        assert_eq!(l1.target.get(rm), l1.online.get(rm));
    }

    #[test]
    fn no_burn_in_and_hard_target_variants_run() {
        let cfg = R2d2Config {
            burn_in: 0,
            target_update: TargetUpdate::Hard,
            hard_update_interval: 1,
            ..tiny_cfg()
        };
        let (before, after, _, l) = one_update(&cfg);
        assert!(after < before, "{before} -> {after}");
        let w = l.online.id("r2d2.core.w_ih").unwrap();
        assert_eq!(l.target.get(w), l.online.get(w), "hard copy after 1 update");
    }
}
