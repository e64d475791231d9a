//! The hindsight agents' hooks on the R2D2 actor loop (spec §7.3–7.9):
//! [`Hindsight`] owns the instruction generator / speaker (an [`RgModel`]:
//! encoder, speaker, listener, the RG optimiser) with its own supervised
//! optimiser, D_sup, D_RG, the per-actor successor info of the running
//! episodes, the RNG streams and the gate state.
//!
//! The loop calls [`Hindsight::record_step`] after every env step,
//! [`Hindsight::end_of_episode`] at an episode end (fills D_RG and D_sup,
//! returns the relabelled copies to push after the original), and
//! [`Hindsight::after_step`] once per loop iteration (supervised training
//! every `sup_period` transitions, RG training every `rg_period` once D_RG is
//! full).
//!
//! Encoder sharing (ETHER, `her.share_encoder`): the speaker's encoder
//! parameters are the RL agent's. The generator keeps a copy under
//! `encoder.*` that is overwritten from the agent's `r2d2.encoder.*` before
//! every use (decoding, supervised or RG training) and written back after
//! every training call, so both optimisers (R2D2's and the RG's / the
//! supervised one's, each with its own moments, as in the original) update
//! one set of weights and BN statistics. Nothing else runs in between, so
//! this is the same function as one shared instance. Its values are saved
//! once, with the agent (`online.safetensors`); a resume copies them in.
//!
//! Counts of "transitions" for the schedules are env transitions (all
//! actors), checked once per loop iteration [O].
//!
//! To add a hook, add a method here and call it at the matching comment in
//! `r2d2/train.rs`; to add state, add it to [`HerState`] (JSON) or, for an
//! array, to `her.safetensors` in [`super::persist`].

use super::config::{AgentKind, Gate, HerConfig, Predicate, Strategy};
use super::dsup::{SupData, SupItem};
use super::relabel::{self, Oracle};
use crate::config::{Config, FeedbackConfig};
use crate::env::tokenizer::{Tokenizer, EOS, GOAL_LEN};
use crate::env::vec_env::stream_seed;
use crate::env::view::VIEW_BYTES;
use crate::env::world::Obj;
use crate::env::wrappers::Outcome;
use crate::logging::Logger;
use crate::r2d2::replay::Transition;
use crate::rg::data::{Split, Stimuli};
use crate::rg::game::RgModel;
use crate::rg::losses;
use crate::rg::metrics::message_length;
use crate::rg::speaker::{argmax, one_hot_ids, MessageMode, SpeakerOutput};
pub use crate::run_folder::RngState;
use crate::run_folder::{rng_from, rng_state};
use anyhow::Result;
use autodiff::{Gradients, ParamId, Params, Tape, Tensor, Var};
use nn::{Adam, AdamConfig, Mode, BN_MOMENTUM};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap};
use std::time::Instant;

/// What the loop records per step for hindsight: the symbolic view of the
/// successor observation s_{t+1} and the object picked at t (ground truth,
/// used by the oracle and the diagnostics only).
#[derive(Clone, Debug, PartialEq)]
pub struct StepInfo {
    pub view: [u8; VIEW_BYTES],
    pub picked: Option<Obj>,
}

/// Counts over the current block of finished episodes (logged and reset
/// with each training block).
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct HerBlock {
    pub episodes: u64,
    /// Failed episodes of the kind that is relabelled (wrong pickups, and
    /// timeouts with `relabel_timeouts`).
    pub eligible: u64,
    /// Eligible episodes relabelled (gate open).
    pub relabelled: u64,
    pub copies: u64,
    /// Final-cut copies of episodes that picked something, and how many of
    /// their goals describe the picked object.
    pub correct: u64,
    pub correct_n: u64,
    /// Copy steps where the predicate agrees with the oracle.
    pub agree: u64,
    pub agree_n: u64,
    pub goal_len_sum: u64,
}

/// Counters, accuracies and RNG positions saved with each checkpoint.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct HerState {
    pub sup_rng: RngState,
    pub rg_rng: RngState,
    pub cut_rng: RngState,
    /// Validation accuracy of the generator after the last training call.
    pub sup_val_acc: f64,
    pub sup_train_acc: f64,
    pub sup_loss: f64,
    pub rg_train_acc: f64,
    pub rg_val_acc: f64,
    pub sup_calls: u64,
    pub sup_updates: u64,
    pub sup_restores: u64,
    pub rg_updates: u64,
    pub rg_epochs: u64,
    pub block: HerBlock,
}

/// The hindsight machinery of one run.
pub struct Hindsight {
    pub kind: AgentKind,
    pub cfg: HerConfig,
    fb: FeedbackConfig,
    max_steps: u32,
    /// Speaker / instruction generator, listener and the RG optimiser.
    pub model: RgModel,
    /// Optimiser of the supervised path (§3.3: eps 1e-12, clip 10).
    pub sup_adam: Adam,
    tok: Tokenizer,
    oracle: Oracle,
    pub dsup: SupData,
    /// D_RG (ETHER family only).
    pub drg: Option<Stimuli>,
    /// Per actor, the running episode's step info.
    pub steps: Vec<Vec<StepInfo>>,
    pub(super) sup_rng: ChaCha8Rng,
    pub(super) rg_rng: ChaCha8Rng,
    pub(super) cut_rng: ChaCha8Rng,
    pub state: HerState,
    /// (agent id, generator id) of the shared encoder's tensors.
    enc_map: Vec<(ParamId, ParamId)>,
    /// Wall clock spent in supervised and RG training (not checkpointed);
    /// `rg_seconds` leaves out the supervised calls inside RG epochs.
    pub sup_seconds: f64,
    pub rg_seconds: f64,
    /// Where the supervised calls spend it (not checkpointed).
    pub sup_profile: SupProfile,
}

/// The supervised calls' cost by part (wall clock, seconds; images
/// encoded), logged under `time/sup_*` with every supervised row.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SupProfile {
    /// Validation passes (one before a call's first update, one after each)
    /// and the D_sup validation images they encoded (eval mode, no tape).
    pub val_passes: u64,
    pub val_images: u64,
    pub val_seconds: f64,
    /// Teacher-forced training passes (forward + backward + step) and their images.
    pub update_images: u64,
    pub update_seconds: f64,
    /// Keep-best snapshots and restores of the weights and the optimiser.
    pub snapshot_seconds: f64,
}

fn to_byte(v: f32) -> u8 {
    (v * 255.0).round().clamp(0.0, 255.0) as u8
}

/// Greedy ids per row from per-position log-probabilities `[B, 64]`.
fn greedy_rows(tape: &Tape, logp: &[Var], b: usize) -> Vec<[u32; GOAL_LEN]> {
    let mut out = vec![[EOS; GOAL_LEN]; b];
    for (l, &lp) in logp.iter().enumerate() {
        let v = tape.value(lp).data();
        let n = v.len() / b;
        for (i, row) in out.iter_mut().enumerate() {
            row[l] = argmax(&v[i * n..(i + 1) * n]) as u32;
        }
    }
    out
}

/// Per-item mean cross-entropy over the 10 positions, from raw logits.
fn per_item_ce(tape: &Tape, logits: &[Var], goals: &[u32], b: usize) -> Vec<f64> {
    let mut out = vec![0.0f64; b];
    for (l, &z) in logits.iter().enumerate() {
        let v = tape.value(z).data();
        let c = v.len() / b;
        for (i, o) in out.iter_mut().enumerate() {
            let row = &v[i * c..(i + 1) * c];
            let m = row.iter().cloned().fold(f32::NEG_INFINITY, f32::max) as f64;
            let lse = m + row.iter().map(|&x| (x as f64 - m).exp()).sum::<f64>().ln();
            *o += (lse - row[goals[i * GOAL_LEN + l] as usize] as f64) / logits.len() as f64;
        }
    }
    out
}

impl Hindsight {
    /// The hooks of `cfg.agent` (None for R2D2). `online` is the RL agent's
    /// parameters (the shared encoder lives there under `r2d2.encoder.`).
    ///
    /// # Panics
    /// If the encoder is shared and the agent's encoder has other names or
    /// shapes (a programming error).
    pub fn new(cfg: &Config, online: &Params, in_channels: usize, n_actors: usize) -> Option<Self> {
        if !cfg.agent.hindsight() {
            return None;
        }
        let side = cfg.env.obs_size;
        let mut init = ChaCha8Rng::seed_from_u64(stream_seed(cfg.seed, "her.init", 0));
        let model = RgModel::new(
            &cfg.rg,
            in_channels,
            side,
            cfg.net.encoder_channels,
            &mut init,
        );
        let enc_map = if cfg.her.share_encoder {
            model
                .params
                .ids()
                .filter(|&m| model.params.name(m).starts_with("encoder."))
                .map(|m| {
                    let name = format!("r2d2.{}", model.params.name(m));
                    let o = online
                        .id(&name)
                        .unwrap_or_else(|| panic!("Hindsight: the agent has no `{name}`"));
                    assert_eq!(online.get(o).shape(), model.params.get(m).shape(), "{name}");
                    (o, m)
                })
                .collect()
        } else {
            Vec::new()
        };
        let h = &cfg.her;
        let tok = Tokenizer::new(cfg.env.truncate_last_goal_word);
        let seed =
            |name: &str| rng_state(&ChaCha8Rng::seed_from_u64(stream_seed(cfg.seed, name, 0)));
        let state = HerState {
            sup_rng: seed("her.sup"),
            rg_rng: seed("her.rg"),
            cut_rng: seed("her.cut"),
            ..HerState::default()
        };
        let obs_len = in_channels * side * side;
        Some(Self {
            kind: cfg.agent,
            cfg: h.clone(),
            fb: cfg.feedback.clone(),
            max_steps: cfg.env.max_steps,
            model,
            sup_adam: Adam::new(
                AdamConfig::new(h.sup_learning_rate as f32).with_eps(h.sup_adam_eps as f32),
            ),
            oracle: Oracle::new(&tok),
            tok,
            dsup: SupData::new(
                h.sup_train_capacity,
                h.sup_val_capacity,
                h.sup_val_every,
                h.sup_val_frozen,
                h.sup_priority_exponent,
                h.sup_is_exponent,
            ),
            drg: cfg.agent.ether_family().then(|| {
                let cap = if h.rg_capacity > 0 {
                    h.rg_capacity
                } else {
                    cfg.rg.capacity
                };
                Stimuli::new(obs_len, cap, cfg.rg.train_frac)
            }),
            steps: vec![Vec::new(); n_actors],
            sup_rng: rng_from(&state.sup_rng),
            rg_rng: rng_from(&state.rg_rng),
            cut_rng: rng_from(&state.cut_rng),
            state,
            enc_map,
            sup_seconds: 0.0,
            rg_seconds: 0.0,
            sup_profile: SupProfile::default(),
        })
    }

    /// The generator's ids of the encoder it shares with the agent (empty
    /// when it has its own).
    pub(super) fn shared_ids(&self) -> Vec<ParamId> {
        self.enc_map.iter().map(|&(_, m)| m).collect()
    }

    /// Copy the agent's encoder into the generator.
    pub fn sync_in(&mut self, online: &Params) {
        for &(o, m) in &self.enc_map {
            self.model.params.set(m, online.get(o).clone());
        }
    }

    /// Copy the generator's (trained) encoder back into the agent.
    pub fn sync_out(&self, online: &mut Params) {
        for &(o, m) in &self.enc_map {
            online.set(o, self.model.params.get(m).clone());
        }
    }

    /// Record actor `i`'s step: the successor's symbolic view and the picked object.
    pub fn record_step(&mut self, i: usize, view: &[u8], picked: Option<Obj>) {
        let mut v = [0u8; VIEW_BYTES];
        v.copy_from_slice(view);
        self.steps[i].push(StepInfo { view: v, picked });
    }

    /// Is relabelling allowed now?
    pub fn gate_open(&self) -> bool {
        self.gate_reading()
            .is_none_or(|a| a >= self.cfg.gate_threshold)
    }

    /// The accuracy the gate reads (`her.gate`): the generator's or the
    /// RG's validation accuracy; None for `always`.
    pub fn gate_reading(&self) -> Option<f64> {
        match self.cfg.gate {
            Gate::Always => None,
            Gate::SupValAcc => Some(self.state.sup_val_acc),
            Gate::RgValAcc => Some(self.state.rg_val_acc),
        }
    }

    /// Stimuli `[B, C, S, S]` in [0, 1] from byte observations.
    fn batch_input(&self, obs: &[&[u8]]) -> Tensor {
        let (c, s) = (self.model.channels, self.model.side);
        let mut data = Vec::with_capacity(obs.len() * c * s * s);
        for o in obs {
            data.extend(o.iter().map(|&b| f32::from(b) / 255.0));
        }
        Tensor::from_vec(&[obs.len(), c, s, s], data)
    }

    /// The speaker on stimuli `input`, greedy (or teacher-forced on
    /// `teacher`), on a fresh no-grad tape, in eval mode or with the batch's
    /// BatchNorm statistics (`Mode::Train`: dropout drawn from a fixed
    /// seed; the statistics it records are dropped with the tape).
    fn speak(&self, input: Tensor, teacher: Option<&[u32]>, mode: Mode) -> (Tape, SpeakerOutput) {
        let mut tape = Tape::no_grad();
        let x = tape.input(input);
        // Dropout draws from it in training mode only; eval mode has none.
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let out = self.model.speaker.forward(
            &mut tape,
            &self.model.params,
            &self.model.encoder,
            x,
            mode,
            MessageMode::Greedy,
            teacher,
            &mut rng,
        );
        (tape, out)
    }

    /// [`Self::speak`] in eval mode.
    fn speak_eval(&self, input: Tensor, teacher: Option<&[u32]>) -> (Tape, SpeakerOutput) {
        self.speak(input, teacher, Mode::Eval)
    }

    /// Greedy descriptions (eval mode) of byte observations.
    pub fn decode(&self, obs: &[&[u8]]) -> Vec<[u32; GOAL_LEN]> {
        self.speak_eval(self.batch_input(obs), None).1.ids
    }

    /// Listener scores (eval mode, K = 0) of each stimulus under `goal`,
    /// read at the goal's EoS position; the descriptive game's softmax
    /// against ν when it is on.
    pub fn listener_scores(&self, goal: &[u32; GOAL_LEN], obs: &[&[u8]]) -> Vec<f32> {
        let g = obs.len();
        let mut tape = Tape::no_grad();
        let msg = tape.input(one_hot_ids(&vec![*goal; g]));
        let st = tape.input(self.batch_input(obs));
        let m = &self.model;
        let s =
            m.listener
                .forward_with(&mut tape, &m.params, Some(&m.encoder), msg, st, Mode::Eval);
        let v = tape.value(s).data();
        let k = v.len() / (g * GOAL_LEN);
        let l = relabel::score_position(goal);
        (0..g)
            .map(|i| {
                let at = (i * GOAL_LEN + l) * k;
                if m.listener.nu.is_some() {
                    relabel::descriptive_score(v[at], v[at + 1])
                } else {
                    v[at]
                }
            })
            .collect()
    }

    /// END_OF_EPISODE hooks for actor `i` (spec §7.3–7.6): `ep` is the
    /// episode with feedbacks, `final_obs` the last successor observation
    /// s_T. Fills D_RG and D_sup and returns the relabelled copies, to be
    /// pushed after the original in this order.
    ///
    /// # Panics
    /// If the recorded step info does not match the episode length.
    #[track_caller]
    pub fn end_of_episode(
        &mut self,
        i: usize,
        ep: &[Transition],
        final_obs: &[f32],
        success: bool,
        outcome: Option<Outcome>,
        online: &Params,
    ) -> Vec<Vec<Transition>> {
        let info = std::mem::take(&mut self.steps[i]);
        let t_len = ep.len();
        assert_eq!(info.len(), t_len, "Hindsight: step info of actor {i}");
        let fin: Vec<u8> = final_obs.iter().map(|&v| to_byte(v)).collect();
        let all: Vec<&[u8]> = (0..t_len)
            .map(|t| {
                if t + 1 < t_len {
                    ep[t + 1].obs.as_slice()
                } else {
                    fin.as_slice()
                }
            })
            .collect();
        let mut goal = [EOS; GOAL_LEN];
        for (g, &w) in goal.iter_mut().zip(&ep[0].goal) {
            *g = w as u32;
        }
        if let Some(d) = &mut self.drg {
            for (t, s) in all.iter().enumerate() {
                d.push_bytes(s, goal, info[t].view);
            }
            // one episode id per episode (the object-centric game pairs frames of one episode)
            d.end_episode();
        }
        if success {
            self.dsup.add_positive(SupItem {
                obs: fin.clone(),
                goal,
            });
            // HIGhER++: (s_{T−k}, all-EoS), k = 1..n, training side only
            for k in 1..=self.cfg.n_neg.min(t_len) {
                self.dsup.add_train(SupItem {
                    obs: ep[t_len - k].obs.clone(),
                    goal: [EOS; GOAL_LEN],
                });
            }
        }
        let b = &mut self.state.block;
        b.episodes += 1;
        let eligible = !success
            && match outcome {
                Some(Outcome::WrongPickup) => true,
                Some(Outcome::Timeout) => self.cfg.relabel_timeouts,
                _ => false,
            };
        if !eligible {
            return Vec::new();
        }
        b.eligible += 1;
        if !self.gate_open() {
            return Vec::new();
        }
        self.state.block.relabelled += 1;
        self.sync_in(online);
        let future = self.cfg.strategy == Strategy::Future;
        let cuts = relabel::cut_points(t_len, self.cfg.future_k, future, &mut self.cut_rng);
        let need_all = future || self.cfg.predicate == Predicate::Derived;
        let decoded = if need_all {
            self.decode(&all)
        } else {
            self.decode(&all[t_len - 1..])
        };
        let picked: Vec<Option<Obj>> = info.iter().map(|s| s.picked).collect();
        let mut copies = Vec::with_capacity(cuts.len());
        for &c in &cuts {
            let g = if need_all { decoded[c] } else { decoded[0] };
            let truth = self.oracle.steps(&g, &picked[..=c]);
            let ok = match self.cfg.predicate {
                Predicate::FinalOnly => relabel::final_only(c + 1),
                Predicate::Oracle => truth.clone(),
                Predicate::Derived => relabel::derived(&decoded[..=c], &g),
                Predicate::Listener => {
                    let s = self.listener_scores(&g, &all[..=c]);
                    relabel::listener(&s, self.cfg.listener_margin)
                }
            };
            let b = &mut self.state.block;
            b.agree += ok.iter().zip(&truth).filter(|(a, t)| a == t).count() as u64;
            b.agree_n += ok.len() as u64;
            if c + 1 == t_len && picked[c].is_some() {
                b.correct_n += 1;
                b.correct += u64::from(truth[c]);
            }
            b.goal_len_sum += message_length(&g) as u64;
            b.copies += 1;
            copies.push(relabel::relabelled_copy(
                ep,
                c,
                &g,
                &ok,
                &self.fb,
                self.max_steps,
                self.cfg.terminal_at_cut,
            ));
        }
        copies
    }

    /// Generator's validation accuracy on the whole validation side (0
    /// until it holds more than `sup_val_min` pairs).
    pub fn val_accuracy(&self) -> f64 {
        match self.val_inputs() {
            Some(v) => self.val_accuracy_on(&v),
            None => 0.0,
        }
    }

    /// Teacher-forced greedy token accuracy (§5.2) of the generator on
    /// `items`, in eval mode (running BatchNorm statistics, as every
    /// validation pass) or in training mode (the batch's statistics,
    /// dropout drawn from a fixed seed); nothing is updated. A diagnostic:
    /// `examples/sup_probe.rs` compares the two on both sides of D_sup.
    pub fn token_accuracy(&self, items: &[SupItem], mode: Mode) -> f64 {
        self.accuracy_on(&self.inputs_of(items), mode)
    }

    /// Pairs as encoder inputs, chunks of 256: stimuli `[B, C, S, S]` and
    /// their goals `[B·10]`.
    fn inputs_of(&self, items: &[SupItem]) -> Vec<(Tensor, Vec<u32>)> {
        items
            .chunks(256)
            .map(|chunk| {
                let obs: Vec<&[u8]> = chunk.iter().map(|it| it.obs.as_slice()).collect();
                let goals: Vec<u32> = chunk.iter().flat_map(|it| it.goal).collect();
                (self.batch_input(&obs), goals)
            })
            .collect()
    }

    /// The validation side as encoder inputs ([`Self::inputs_of`]), or None
    /// while it holds `sup_val_min` pairs or fewer. A training call builds
    /// them once: the side cannot change during the call.
    fn val_inputs(&self) -> Option<Vec<(Tensor, Vec<u32>)>> {
        let val = self.dsup.val();
        (val.len() > self.cfg.sup_val_min).then(|| self.inputs_of(val))
    }

    /// [`Self::val_accuracy`] on inputs from [`Self::val_inputs`].
    fn val_accuracy_on(&self, val: &[(Tensor, Vec<u32>)]) -> f64 {
        self.accuracy_on(val, Mode::Eval)
    }

    /// Teacher-forced greedy token accuracy on encoder inputs.
    fn accuracy_on(&self, inputs: &[(Tensor, Vec<u32>)], mode: Mode) -> f64 {
        let (mut hit, mut n) = (0usize, 0usize);
        for (input, goals) in inputs {
            let b = input.shape()[0];
            let (tape, out) = self.speak(input.clone(), Some(goals), mode);
            let (h, k) = losses::token_hits(&greedy_rows(&tape, &out.logp, b), goals);
            hit += h;
            n += k;
        }
        if n == 0 {
            0.0
        } else {
            hit as f64 / n as f64
        }
    }

    /// One supervised optimiser step (spec §5.2): `sup_accum` prioritised
    /// batches of `sup_batch`, IS-weighted teacher-forced CE, gradients
    /// averaged, clipped, one Adam step; new priorities = per-item loss.
    /// Returns (mean loss, train token accuracy).
    fn sup_update(&mut self) -> (f64, f64) {
        let (accum, batch) = (self.cfg.sup_accum, self.cfg.sup_batch);
        let mut sum: BTreeMap<ParamId, Tensor> = BTreeMap::new();
        let (mut loss_sum, mut hit, mut n) = (0.0f64, 0usize, 0usize);
        for _ in 0..accum {
            let u: Vec<f64> = (0..batch).map(|_| self.sup_rng.random()).collect();
            let (slots, mut w) = self.dsup.sample(&u);
            if self.cfg.rectify_contrastive {
                // (1/N)Σ w'_i CE_i with w'_i = w_i·N/n_group(i) is the sum of
                // the per-group means (spec §7.5).
                let neg: Vec<bool> = slots
                    .iter()
                    .map(|&s| self.dsup.train_item(s).goal == [EOS; GOAL_LEN])
                    .collect();
                let nn_ = neg.iter().filter(|&&x| x).count();
                let np = neg.len() - nn_;
                for (wi, &isn) in w.iter_mut().zip(&neg) {
                    *wi *= neg.len() as f32 / if isn { nn_ } else { np } as f32;
                }
            }
            let obs: Vec<&[u8]> = slots
                .iter()
                .map(|&s| self.dsup.train_item(s).obs.as_slice())
                .collect();
            let goals: Vec<u32> = slots
                .iter()
                .flat_map(|&s| self.dsup.train_item(s).goal)
                .collect();
            let x0 = self.batch_input(&obs);
            let mut tape = Tape::new();
            let x = tape.input(x0);
            let out = self.model.speaker.forward(
                &mut tape,
                &self.model.params,
                &self.model.encoder,
                x,
                Mode::Train,
                MessageMode::Greedy,
                Some(&goals),
                &mut self.sup_rng,
            );
            let b = slots.len();
            let mut total: Option<Var> = None;
            for (l, &z) in out.logits.iter().enumerate() {
                let t: Vec<usize> = (0..b).map(|i| goals[i * GOAL_LEN + l] as usize).collect();
                let ce = tape.cross_entropy(z, &t, Some(&w));
                let term = tape.scale(ce, 1.0 / out.logits.len() as f32);
                total = Some(match total {
                    Some(s) => tape.add(s, term),
                    None => term,
                });
            }
            let total = total.expect("10 positions");
            let per_item = per_item_ce(&tape, &out.logits, &goals, b);
            self.dsup.update_priorities(&slots, &per_item);
            loss_sum += tape.value(total).item() as f64;
            let (h, k) = losses::token_hits(&greedy_rows(&tape, &out.logp, b), &goals);
            hit += h;
            n += k;
            let grads = tape.backward(total);
            let bn = std::mem::take(&mut tape.bn_updates);
            drop(tape);
            nn::fold_bn_updates(&mut self.model.params, &bn, BN_MOMENTUM);
            for (id, g) in grads.params {
                match sum.get_mut(&id) {
                    Some(acc) => {
                        for (a, &v) in acc.data_mut().iter_mut().zip(g.data()) {
                            *a += v;
                        }
                    }
                    None => {
                        sum.insert(id, g);
                    }
                }
            }
        }
        if accum > 1 {
            for g in sum.values_mut() {
                for v in g.data_mut() {
                    *v /= accum as f32;
                }
            }
        }
        let mut grads = Gradients {
            params: sum,
            leaves: HashMap::new(),
        };
        nn::clip_grad_norm(&mut grads, self.cfg.sup_grad_clip as f32);
        self.sup_adam.step(&mut self.model.params, &grads);
        let acc = if n == 0 { 0.0 } else { hit as f64 / n as f64 };
        (loss_sum / accum as f64, acc)
    }

    /// A supervised training call (spec §3.3): if D_sup holds enough pairs,
    /// up to `sup_max_updates` updates, stopping at `sup_stop_acc`
    /// validation accuracy, with the keep-best guard (validation accuracy
    /// on the whole validation side; a worse update restores the previous
    /// weights and optimiser state). Returns whether it ran.
    pub fn train_supervised(&mut self) -> bool {
        if self.dsup.len() < self.cfg.sup_min_pairs || self.dsup.train_len() == 0 {
            return false;
        }
        let t0 = Instant::now();
        self.state.sup_calls += 1;
        // the validation side does not change during a call: its inputs are made once
        let val = self.val_inputs();
        let valid = val.is_some();
        let images = self.dsup.val().len() as u64;
        let validate = |hs: &mut Self| -> f64 {
            let Some(v) = &val else { return 0.0 };
            let t = Instant::now();
            let a = hs.val_accuracy_on(v);
            let p = &mut hs.sup_profile;
            p.val_passes += 1;
            p.val_images += images;
            p.val_seconds += t.elapsed().as_secs_f64();
            a
        };
        let mut best_acc = validate(self);
        let t = Instant::now();
        let mut best = (self.cfg.keep_best && valid)
            .then(|| (self.model.params.clone(), self.sup_adam.clone()));
        self.sup_profile.snapshot_seconds += t.elapsed().as_secs_f64();
        for _ in 0..self.cfg.sup_max_updates {
            if valid && best_acc >= self.cfg.sup_stop_acc {
                break;
            }
            let t = Instant::now();
            let (loss, acc) = self.sup_update();
            self.sup_profile.update_seconds += t.elapsed().as_secs_f64();
            self.sup_profile.update_images += (self.cfg.sup_accum * self.cfg.sup_batch) as u64;
            self.state.sup_updates += 1;
            self.state.sup_loss = loss;
            self.state.sup_train_acc = acc;
            let a = validate(self);
            let t = Instant::now();
            // the parameters are copy-on-write (a clone shares them); the
            // optimiser's moments are copied into the buffers already held
            match &mut best {
                Some((p, o)) if a < best_acc => {
                    self.model.params = p.clone();
                    self.sup_adam.clone_from(o);
                    self.state.sup_restores += 1;
                }
                Some((p, o)) => {
                    *p = self.model.params.clone();
                    o.clone_from(&self.sup_adam);
                    best_acc = a;
                }
                None => best_acc = a,
            }
            self.sup_profile.snapshot_seconds += t.elapsed().as_secs_f64();
        }
        self.state.sup_val_acc = best_acc;
        self.sup_seconds += t0.elapsed().as_secs_f64();
        true
    }

    /// One RG update (spec §7.6): up to `rg.epochs` epochs, each a
    /// supervised call (with `rg_supervised_in_epoch`), a training pass and
    /// a validation pass, stopping at `rg.early_stop_acc`. Logs the last
    /// epoch's passes (accuracy, losses, lengths, alignment) and the
    /// language of its validation pass (`rg::language`: `rg_lang/*`, the
    /// files of `rg/round-NNNN/`, NNNN = `rg_updates`) as one row.
    fn train_rg(&mut self, log: &mut Logger, step: u64) -> Result<()> {
        let t0 = Instant::now();
        // The in-epoch supervised calls count as supervised time, not RG.
        let sup0 = self.sup_seconds;
        let mut last = None;
        let epochs = if self.cfg.rg_epochs > 0 {
            self.cfg.rg_epochs
        } else {
            self.model.cfg.epochs
        };
        for _ in 0..epochs {
            if self.cfg.rg_supervised_in_epoch {
                self.train_supervised();
            }
            let drg = self.drg.as_ref().expect("RG training needs D_RG");
            let tr = self
                .model
                .pass(drg, &self.tok, Split::Train, &mut self.rg_rng);
            let va = self
                .model
                .pass(drg, &self.tok, Split::Validation, &mut self.rg_rng);
            self.state.rg_epochs += 1;
            let stop = va.accuracy() >= self.model.cfg.early_stop_acc;
            last = Some((tr, va));
            if stop {
                break;
            }
        }
        let (tr, va) = last.expect("rg.epochs > 0");
        self.state.rg_updates += 1;
        self.state.rg_train_acc = tr.accuracy();
        self.state.rg_val_acc = va.accuracy();
        self.rg_seconds += t0.elapsed().as_secs_f64() - (self.sup_seconds - sup0);
        for (k, v) in tr.rows("rg").into_iter().chain(va.rows("rg_val")) {
            log.record(&k, v);
        }
        // The language of this round's last validation pass (issue 32).
        let drg = self.drg.as_ref().expect("RG training needs D_RG");
        let n = self.model.cfg.language_sample;
        crate::rg::language::record_round(log, self.state.rg_updates, drg, &self.tok, &va, n)?;
        log.record("her/rg_updates", self.state.rg_updates as f64);
        log.record("her/rg_epochs", self.state.rg_epochs as f64);
        self.record_sup(log);
        log.record("time/rg_seconds", self.rg_seconds);
        log.dump(step)?;
        Ok(())
    }

    fn record_sup(&self, log: &mut Logger) {
        log.record("her/sup_val_acc", self.state.sup_val_acc);
        log.record("her/sup_train_acc", self.state.sup_train_acc);
        log.record("her/sup_loss", self.state.sup_loss);
        log.record("her/sup_updates", self.state.sup_updates as f64);
        log.record("her/sup_restores", self.state.sup_restores as f64);
        log.record("her/dsup_train", self.dsup.train_len() as f64);
        log.record("her/dsup_val", self.dsup.val().len() as f64);
        log.record("time/sup_seconds", self.sup_seconds);
        let p = &self.sup_profile;
        log.record("time/sup_val_seconds", p.val_seconds);
        log.record("time/sup_update_seconds", p.update_seconds);
        log.record("time/sup_snapshot_seconds", p.snapshot_seconds);
        log.record("time/sup_val_passes", p.val_passes as f64);
        log.record("time/sup_val_images", p.val_images as f64);
        log.record("time/sup_update_images", p.update_images as f64);
    }

    /// Whether [`Self::after_step`] from `before` to `after` transitions
    /// will run (supervised training, an RG round).
    pub fn due(&self, before: u64, after: u64) -> (bool, bool) {
        let crossed = |p: u64| p > 0 && after / p > before / p;
        let sup_due = crossed(self.cfg.sup_period) && self.dsup.len() >= self.cfg.sup_min_pairs;
        let rg_due =
            self.drg.as_ref().is_some_and(|d| d.len() == d.capacity) && crossed(self.cfg.rg_period);
        (sup_due, rg_due)
    }

    /// AFTER_TRANSITION hooks, once per loop iteration that took the env
    /// transition count from `before` to `after`: supervised training when
    /// a multiple of `sup_period` was crossed, RG training when D_RG is
    /// full and a multiple of `rg_period` was crossed. Each call that ran
    /// writes one metrics row at `after`.
    ///
    /// # Errors
    /// If the metrics row cannot be written.
    pub fn after_step(
        &mut self,
        before: u64,
        after: u64,
        online: &mut Params,
        log: &mut Logger,
    ) -> Result<()> {
        let (sup_due, rg_due) = self.due(before, after);
        if !sup_due && !rg_due {
            return Ok(());
        }
        self.sync_in(online);
        if sup_due && self.train_supervised() {
            self.record_sup(log);
            log.dump(after)?;
        }
        if rg_due {
            self.train_rg(log, after)?;
        }
        self.sync_out(online);
        Ok(())
    }

    /// The relabelling counts of the block that has just filled, and a fresh
    /// block for the episodes after it (called the moment the training
    /// block reaches its size, so episodes that end later in the same step
    /// count in the next block, as they do in the outcome ratios).
    pub fn take_block(&mut self) -> HerBlock {
        std::mem::take(&mut self.state.block)
    }

    /// Log a block's relabelling counts (from [`Self::take_block`]) and the
    /// current sizes and accuracies, before the block row is dumped.
    pub fn record_block(&self, b: &HerBlock, log: &mut Logger) {
        let frac = |a: u64, n: u64| if n == 0 { 0.0 } else { a as f64 / n as f64 };
        log.record("her/relabelled_frac", frac(b.relabelled, b.episodes));
        log.record("her/eligible_frac", frac(b.eligible, b.episodes));
        log.record("her/copies", b.copies as f64);
        if b.correct_n > 0 {
            log.record("her/relabel_correct", frac(b.correct, b.correct_n));
        }
        if b.agree_n > 0 {
            log.record("her/predicate_agreement", frac(b.agree, b.agree_n));
        }
        if b.copies > 0 {
            log.record("her/goal_length", frac(b.goal_len_sum, b.copies));
        }
        log.record("her/gate_open", f64::from(u8::from(self.gate_open())));
        if let Some(a) = self.gate_reading() {
            log.record("her/gate_reading", a);
        }
        log.record("her/dsup_train", self.dsup.train_len() as f64);
        log.record("her/dsup_val", self.dsup.val().len() as f64);
        log.record("her/sup_val_acc", self.state.sup_val_acc);
        if let Some(d) = &self.drg {
            log.record("her/drg_size", d.len() as f64);
            log.record("her/rg_val_acc", self.state.rg_val_acc);
            log.record("her/rg_train_acc", self.state.rg_train_acc);
        }
    }
}
