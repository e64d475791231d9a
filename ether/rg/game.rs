//! One referential game: the model (shared encoder, speaker, listener and
//! one Adam over all of them), batch assembly (speaker's target, the
//! listener's independently augmented copy at a random position among K
//! distractors — in the object-centric mode another frame of the target's
//! episode; descriptive variant: target replaced w.p. 1/(K+2), label K+1),
//! the total loss of spec §5.7 and train / validation passes with their
//! metrics. To add a loss term: compute it in [`RgModel::batch`] and
//! add it to the total and to [`PassStats`].

use crate::env::tokenizer::{Tokenizer, GOAL_LEN, VOCAB};
use crate::nets::encoder::Encoder;
use crate::rg::augment::augment;
use crate::rg::config::{Candidates, CoMode, RgConfig};
use crate::rg::data::{Split, Stimuli};
use crate::rg::listener::Listener;
use crate::rg::losses;
use crate::rg::metrics::{self, Alignment};
use crate::rg::speaker::{MessageMode, Speaker};
use autodiff::{Params, Tape, Tensor};
use nn::{Adam, AdamConfig, Mode, BN_MOMENTUM};
use rand::seq::SliceRandom;
use rand::Rng;

/// Parameters and layers of the game.
pub struct RgModel {
    pub cfg: RgConfig,
    pub params: Params,
    pub encoder: Encoder,
    pub speaker: Speaker,
    pub listener: Listener,
    pub adam: Adam,
    /// Stimulus planes and side.
    pub channels: usize,
    pub side: usize,
}

/// Totals of one pass (means over batches; accuracy over games).
#[derive(Clone, Debug, Default)]
pub struct PassStats {
    pub games: usize,
    pub correct: usize,
    pub batches: usize,
    pub loss: f64,
    pub hinge: f64,
    pub lazy: f64,
    pub co: f64,
    /// −`L_info` (nats): the batch estimate of the mutual information
    /// between stimulus and token, averaged over positions.
    pub info: f64,
    /// The batch message-collision probability (`losses::collision_loss`).
    pub collision: f64,
    pub sup: f64,
    pub sup_acc: f64,
    pub lengths: [usize; GOAL_LEN],
    pub entropy: [f64; GOAL_LEN],
    /// STGS temperature τ_l per position: batch means, summed over batches.
    pub tau: [f64; GOAL_LEN],
    /// Largest decoder probability max_w p_l(w) per position: batch means,
    /// summed over batches (how sharp the speaker's choices are; the training
    /// message is a sample, so a low value means a noisy channel).
    pub max_prob: [f64; GOAL_LEN],
    pub alignment: Alignment,
    /// The distinct messages of the pass's targets with how often each was
    /// said (greedy in validation, the sampled message in training; every
    /// position after the first EoS is EoS). A language that names fewer
    /// messages than there are distinguishable stimuli caps the accuracy:
    /// [`PassStats::message_ceiling`].
    pub messages: std::collections::HashMap<[u32; GOAL_LEN], usize>,
    /// Distractors per game of the pass (for the ceiling).
    pub k: usize,
    /// Wall time of the pass's batches (assembly, forward, backward, step), seconds.
    pub seconds: f64,
    /// Every game of a validation pass (empty for training passes), in the
    /// pass's order: what `rg::language` analyses and dumps.
    pub games_log: Vec<GameRecord>,
}

/// One validation game as played: the target's slot, the greedy message,
/// the listener's decision and the label, and the slot it chose.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct GameRecord {
    pub slot: usize,
    pub ids: [u32; GOAL_LEN],
    /// Candidate position the listener picked (K + 1: "no target", descriptive).
    pub choice: usize,
    pub label: usize,
    /// The D_RG slot at that position (None for "no target", or a batch
    /// assembled without candidate slots).
    pub chosen: Option<usize>,
}

impl GameRecord {
    pub fn correct(&self) -> bool {
        self.choice == self.label
    }
}

impl PassStats {
    pub fn accuracy(&self) -> f64 {
        if self.games == 0 {
            0.0
        } else {
            self.correct as f64 / self.games as f64
        }
    }

    pub fn mean_length(&self) -> f64 {
        let n: usize = self.lengths.iter().sum();
        let s: usize = self
            .lengths
            .iter()
            .enumerate()
            .map(|(i, c)| (i + 1) * c)
            .sum();
        if n == 0 {
            0.0
        } else {
            s as f64 / n as f64
        }
    }

    /// τ_l averaged over positions and batches.
    pub fn mean_temperature(&self) -> f64 {
        self.mean(self.tau.iter().sum::<f64>()) / GOAL_LEN as f64
    }

    /// max_w p_l(w) averaged over positions and batches.
    pub fn mean_max_prob(&self) -> f64 {
        self.mean(self.max_prob.iter().sum::<f64>()) / GOAL_LEN as f64
    }

    /// The batch mutual-information estimate −`L_info` (nats), averaged over
    /// positions and batches (0: every stimulus gets the same distributions).
    pub fn mean_information(&self) -> f64 {
        self.mean(self.info)
    }

    /// Distinct first tokens among the pass's greedy messages (the first
    /// position is the one the listener reads first; few values there
    /// mean the speaker's first choice ignores the stimulus).
    pub fn distinct_first_tokens(&self) -> usize {
        let first: std::collections::HashSet<u32> = self.messages.keys().map(|m| m[0]).collect();
        first.len()
    }

    /// The accuracy a listener could reach if it told apart every pair of
    /// candidates with different messages and guessed among those with the
    /// target's message ([`metrics::class_ceiling`] over the message
    /// counts, K = [`PassStats::k`]). An estimate: it takes the pass's own
    /// targets as the distractor pool, while validation also draws
    /// distractors from the train split, whose messages follow the same
    /// speaker. Far below 1: the speaker's vocabulary is what limits the game.
    pub fn message_ceiling(&self) -> f64 {
        // sorted: a hash map's order changes from run to run, and so would the f64 sum
        let mut sizes: Vec<usize> = self.messages.values().copied().collect();
        sizes.sort_unstable();
        metrics::class_ceiling(sizes, self.k)
    }

    /// Mean wall time of one batch (for a training pass: one RG update), milliseconds.
    pub fn ms_per_batch(&self) -> f64 {
        1e3 * self.mean(self.seconds)
    }

    fn mean(&self, v: f64) -> f64 {
        v / self.batches.max(1) as f64
    }

    /// `(key, value)` rows for the logger under `area/` (`rg/` or `rg_val/`).
    pub fn rows(&self, area: &str) -> Vec<(String, f64)> {
        let mut r = vec![
            (format!("{area}/accuracy"), self.accuracy()),
            (format!("{area}/loss"), self.mean(self.loss)),
            (format!("{area}/hinge"), self.mean(self.hinge)),
            (format!("{area}/lazy"), self.mean(self.lazy)),
            (format!("{area}/cooccurrence"), self.mean(self.co)),
            (format!("{area}/information"), self.mean(self.info)),
            (format!("{area}/collision"), self.mean(self.collision)),
            (format!("{area}/supervised"), self.mean(self.sup)),
            (
                format!("{area}/supervised_accuracy"),
                self.mean(self.sup_acc),
            ),
            (format!("{area}/mean_length"), self.mean_length()),
            (
                format!("{area}/distinct_messages"),
                self.messages.len() as f64,
            ),
            (format!("{area}/message_ceiling"), self.message_ceiling()),
            (
                format!("{area}/distinct_first_tokens"),
                self.distinct_first_tokens() as f64,
            ),
            (format!("{area}/temperature"), self.mean_temperature()),
            (format!("{area}/max_prob"), self.mean_max_prob()),
        ];
        for (l, e) in self.entropy.iter().enumerate() {
            r.push((format!("{area}/entropy_{l}"), self.mean(*e)));
        }
        for (l, t) in self.tau.iter().enumerate() {
            r.push((format!("{area}/temperature_{l}"), self.mean(*t)));
        }
        for (l, p) in self.max_prob.iter().enumerate() {
            r.push((format!("{area}/max_prob_{l}"), self.mean(*p)));
        }
        for (l, c) in self.lengths.iter().enumerate() {
            r.push((format!("{area}/length_{}", l + 1), *c as f64));
        }
        for (k, v) in self.alignment.percent() {
            r.push((format!("{area}/{k}"), v));
        }
        r
    }
}

/// One assembled batch of games.
pub struct Batch {
    /// Speaker inputs [G, C, S, S].
    pub speaker_x: Tensor,
    /// Listener stimuli [G·(K+1), C, S, S], game-major; with `shared`, the
    /// G listener copies [G, C, S, S] every game is scored against.
    pub stimuli: Tensor,
    /// Candidates from the batch (`rg.candidates = "batch"`): label i is game i's own copy.
    pub shared: bool,
    /// Label per game (position of the target, or K+1 when it was removed).
    pub label: Vec<usize>,
    /// Slots of the targets.
    pub targets: Vec<usize>,
    /// D_RG slot of every listener candidate in `stimuli`'s order (empty
    /// when unknown, e.g. a batch built by hand).
    pub candidates: Vec<usize>,
}

impl RgModel {
    /// A fresh game for stimuli of `channels` × `side` × `side`, the encoder
    /// built with `encoder_channels` (the ETHER agent passes its own instead).
    pub fn new<R: Rng + ?Sized>(
        cfg: &RgConfig,
        channels: usize,
        side: usize,
        encoder_channels: [usize; 3],
        rng: &mut R,
    ) -> Self {
        let mut params = Params::new();
        let encoder = Encoder::new(channels, encoder_channels, &mut params, "encoder", rng);
        let s = encoder.out_side(side);
        let speaker = Speaker::new(
            cfg,
            encoder.out_channels * s * s,
            &mut params,
            "speaker",
            rng,
        );
        let listener =
            Listener::new_with(cfg, channels, side, &encoder, &mut params, "listener", rng);
        let adam =
            Adam::new(AdamConfig::new(cfg.learning_rate as f32).with_eps(cfg.adam_eps as f32));
        Self {
            cfg: cfg.clone(),
            params,
            encoder,
            speaker,
            listener,
            adam,
            channels,
            side,
        }
    }

    /// Distractors per game in `split`.
    pub fn k(&self, split: Split) -> usize {
        match split {
            Split::Train => self.cfg.k_train,
            Split::Validation => self.cfg.k_val,
        }
    }

    /// Assemble games for `targets` of `split`: every stimulus augmented independently.
    pub fn assemble<R: Rng + ?Sized>(
        &self,
        data: &Stimuli,
        split: Split,
        targets: &[usize],
        rng: &mut R,
    ) -> Batch {
        let (n, k) = (data.obs_len, self.k(split));
        let g = targets.len();
        let mut sx = vec![0.0f32; g * n];
        let mut st = vec![0.0f32; g * (k + 1) * n];
        let mut label = Vec::with_capacity(g);
        let mut candidates = Vec::with_capacity(g * (k + 1));
        for (gi, &t) in targets.iter().enumerate() {
            let s = &mut sx[gi * n..(gi + 1) * n];
            data.write_obs(t, s);
            augment(s, self.side, &self.cfg, rng);
            let (slots, removed, pos) = if self.cfg.object_centric {
                self.object_centric_slots(data, split, t, k, rng)
            } else {
                let mut others =
                    data.distractors(split, t, k + usize::from(self.cfg.descriptive), rng);
                let pos = rng.random_range(0..=k);
                // descriptive: w.p. 1/(K+2) the listener's target is a different stimulus
                let removed = self.cfg.descriptive && rng.random_range(0..k + 2) == 0;
                let spare = if self.cfg.descriptive {
                    others.pop()
                } else {
                    None
                };
                let mut slots = others;
                let first = if removed {
                    spare.expect("descriptive draws a spare")
                } else {
                    t
                };
                slots.insert(pos, first);
                (slots, removed, pos)
            };
            label.push(if removed { k + 1 } else { pos });
            candidates.extend_from_slice(&slots);
            for (j, &slot) in slots.iter().enumerate() {
                let o = &mut st[(gi * (k + 1) + j) * n..][..n];
                data.write_obs(slot, o);
                augment(o, self.side, &self.cfg, rng);
            }
        }
        let (c, sd) = (self.channels, self.side);
        Batch {
            speaker_x: Tensor::from_vec(&[g, c, sd, sd], sx),
            stimuli: Tensor::from_vec(&[g * (k + 1), c, sd, sd], st),
            shared: false,
            label,
            targets: targets.to_vec(),
            candidates,
        }
    }

    /// Assemble the games of `rg.candidates = "batch"` for `targets` (drawn
    /// without replacement from the split): the speaker's copy and the
    /// listener's copy of every target, each augmented independently, once
    /// per batch; game i scores its message against all G listener copies,
    /// its own at position i (label i). Consumes no RNG besides the augmentations.
    pub fn assemble_shared<R: Rng + ?Sized>(
        &self,
        data: &Stimuli,
        targets: &[usize],
        rng: &mut R,
    ) -> Batch {
        let n = data.obs_len;
        let g = targets.len();
        let mut sx = vec![0.0f32; g * n];
        let mut st = vec![0.0f32; g * n];
        for (gi, &t) in targets.iter().enumerate() {
            for buf in [&mut sx, &mut st] {
                let o = &mut buf[gi * n..(gi + 1) * n];
                data.write_obs(t, o);
                augment(o, self.side, &self.cfg, rng);
            }
        }
        let (c, sd) = (self.channels, self.side);
        Batch {
            speaker_x: Tensor::from_vec(&[g, c, sd, sd], sx),
            stimuli: Tensor::from_vec(&[g, c, sd, sd], st),
            shared: true,
            label: (0..g).collect(),
            targets: targets.to_vec(),
            candidates: targets.to_vec(),
        }
    }

    /// The listener's K + 1 slots of one object-centric game for `target`:
    /// its copy is another frame of the same episode ([`Stimuli::same_episode`]),
    /// at a uniform position; descriptive: w.p. 1/(K+2) replaced by a frame of
    /// another episode; the K distractors avoid the target, the copy and the
    /// replacement. Returns the slots, whether the target was removed, and its position.
    fn object_centric_slots<R: Rng + ?Sized>(
        &self,
        data: &Stimuli,
        split: Split,
        target: usize,
        k: usize,
        rng: &mut R,
    ) -> (Vec<usize>, bool, usize) {
        let copy = data.same_episode(split, target, rng);
        let pos = rng.random_range(0..=k);
        let removed = self.cfg.descriptive && rng.random_range(0..k + 2) == 0;
        let first = if removed {
            data.other_episodes(split, target, 1, rng)[0]
        } else {
            copy
        };
        let mut slots = data.distractors_excluding(split, &[target, copy, first], k, rng);
        slots.insert(pos, first);
        (slots, removed, pos)
    }

    /// Forward one batch (and, when `train`, backward + one Adam step + BN fold);
    /// adds its metrics to `stats`, the pass so far. The lazy term applies in
    /// training once the pass's running accuracy exceeds `rg.lazy_gate_acc`.
    pub fn batch<R: Rng>(
        &mut self,
        data: &Stimuli,
        tok: &Tokenizer,
        b: &Batch,
        train: bool,
        stats: &mut PassStats,
        rng: &mut R,
    ) {
        let lazy_on = train && stats.accuracy() > self.cfg.lazy_gate_acc;
        let mode = if train { Mode::Train } else { Mode::Eval };
        let mut tape = if train { Tape::new() } else { Tape::no_grad() };
        let p = &self.params;
        let g = b.targets.len();
        let x = tape.input(b.speaker_x.clone());
        let noise = Speaker::draw_noise(g, rng);
        let msg_mode = match (train, self.cfg.straight_through) {
            (false, _) => MessageMode::Greedy,
            (true, true) => MessageMode::Stgs(&noise),
            (true, false) => MessageMode::Soft(&noise),
        };
        let out = self
            .speaker
            .forward(&mut tape, p, &self.encoder, x, mode, msg_mode, None, rng);
        let stim = tape.input(b.stimuli.clone());
        let scores = if b.shared {
            self.listener
                .forward_shared(&mut tape, p, Some(&self.encoder), out.message, stim, mode)
        } else {
            self.listener
                .forward_with(&mut tape, p, Some(&self.encoder), out.message, stim, mode)
        };
        let hinge = losses::impatient_hinge(&mut tape, scores, &b.label);
        let mut total = hinge;
        let info = losses::information_loss(&mut tape, &out.probs);
        stats.info -= tape.value(info).item() as f64;
        if train && self.cfg.info_weight > 0.0 {
            let l = tape.scale(info, self.cfg.info_weight as f32);
            total = tape.add(total, l);
        }
        if g >= 2 {
            let collision = losses::collision_loss(&mut tape, &out.probs);
            stats.collision += tape.value(collision).item() as f64;
            if train && self.cfg.collision_weight > 0.0 {
                let l = tape.scale(collision, self.cfg.collision_weight as f32);
                total = tape.add(total, l);
            }
        }
        let lazy = losses::lazy_loss(&mut tape, &out.probs);
        stats.lazy += tape.value(lazy).item() as f64;
        if lazy_on {
            let l = tape.scale(lazy, self.cfg.lazy_factor as f32);
            total = tape.add(total, l);
        }
        let goals: Vec<[u32; GOAL_LEN]> = b.targets.iter().map(|&t| *data.goal(t)).collect();
        if self.cfg.cooccurrence != CoMode::Off {
            // the speaker builds λ_w, A and Bv whenever the loss is on
            let cos = out
                .cos
                .expect("RgModel::batch: rg.cooccurrence is on but the speaker has no cosines");
            let (t, m) = losses::cooccurrence_targets(
                &goals,
                self.cfg.cooccurrence,
                self.cfg.co_eps_max,
                rng,
            );
            let co = losses::cooccurrence_loss(&mut tape, cos, t, m, self.cfg.co_lambda);
            stats.co += tape.value(co).item() as f64;
            total = tape.add(total, co);
        }
        if self.cfg.supervised {
            let flat: Vec<u32> = goals.iter().flatten().copied().collect();
            let tf = self.speaker.forward(
                &mut tape,
                p,
                &self.encoder,
                x,
                mode,
                MessageMode::Greedy,
                Some(&flat),
                rng,
            );
            let sup = losses::supervised_loss(&mut tape, &tf.logits, &flat);
            let raw: Vec<[u32; GOAL_LEN]> = (0..g)
                .map(|i| {
                    let mut r = [0u32; GOAL_LEN];
                    for (l, lp) in tf.logp.iter().enumerate() {
                        let v = tape.value(*lp).data();
                        let n = v.len() / g;
                        r[l] = crate::rg::speaker::argmax(&v[i * n..(i + 1) * n]) as u32;
                    }
                    r
                })
                .collect();
            stats.sup_acc += losses::supervised_accuracy(&raw, &flat);
            stats.sup += tape.value(sup).item() as f64;
            total = tape.add(total, sup);
        }
        stats.hinge += tape.value(hinge).item() as f64;
        stats.loss += tape.value(total).item() as f64;
        let n = tape.shape(scores)[2];
        let dec = metrics::decisions(tape.value(scores).data(), n, &out.ids);
        stats.correct += dec.iter().zip(&b.label).filter(|(d, l)| d == l).count();
        if !train {
            let per = if b.shared {
                g
            } else {
                b.candidates.len() / g.max(1)
            };
            for (gi, (&d, &l)) in dec.iter().zip(&b.label).enumerate() {
                let chosen = if b.shared {
                    b.candidates.get(d).copied()
                } else {
                    (d < per)
                        .then(|| b.candidates.get(gi * per + d).copied())
                        .flatten()
                };
                stats.games_log.push(GameRecord {
                    slot: b.targets[gi],
                    ids: out.ids[gi],
                    choice: d,
                    label: l,
                    chosen,
                });
            }
        }
        stats.games += g;
        stats.batches += 1;
        for (h, c) in stats
            .lengths
            .iter_mut()
            .zip(metrics::length_histogram(&out.ids))
        {
            *h += c;
        }
        for (e, v) in stats
            .entropy
            .iter_mut()
            .zip(metrics::position_entropy(&out.ids))
        {
            *e += v;
        }
        for (l, (&tau, &p)) in out.tau.iter().zip(&out.probs).enumerate() {
            let tv = tape.value(tau).data();
            stats.tau[l] += tv.iter().map(|&v| v as f64).sum::<f64>() / g as f64;
            let pv = tape.value(p).data();
            stats.max_prob[l] += pv
                .chunks_exact(VOCAB)
                .map(|r| r.iter().fold(0.0f32, |m, &v| m.max(v)) as f64)
                .sum::<f64>()
                / g as f64;
        }
        for (row, &t) in out.ids.iter().zip(&b.targets) {
            stats.alignment.add(tok, row, data.view(t));
            *stats.messages.entry(*row).or_insert(0) += 1;
        }
        if train {
            let grads = tape.backward(total);
            self.adam.step(&mut self.params, &grads);
            nn::fold_bn_updates(&mut self.params, &tape.bn_updates, BN_MOMENTUM);
        }
    }

    /// One pass over `split`'s targets in shuffled batches (a trailing batch
    /// of one game is dropped: batch norm needs two rows).
    pub fn pass<R: Rng>(
        &mut self,
        data: &Stimuli,
        tok: &Tokenizer,
        split: Split,
        rng: &mut R,
    ) -> PassStats {
        self.pass_with(data, tok, split, rng, &mut |_, _, _| {})
    }

    /// [`RgModel::pass`], calling `progress(batches done, batches in the
    /// pass, stats so far)` after every batch (for progress lines).
    pub fn pass_with<R: Rng>(
        &mut self,
        data: &Stimuli,
        tok: &Tokenizer,
        split: Split,
        rng: &mut R,
        progress: &mut dyn FnMut(usize, usize, &PassStats),
    ) -> PassStats {
        let mut order: Vec<usize> = data.targets(split).collect();
        order.shuffle(rng);
        let train = split == Split::Train;
        // candidates from the batch: K = G − 1 (rg.k_train unused)
        let shared = train && self.cfg.candidates == Candidates::Batch;
        let k = if shared {
            self.cfg.batch_size.min(order.len()).saturating_sub(1)
        } else {
            self.k(split)
        };
        let mut stats = PassStats {
            k,
            ..PassStats::default()
        };
        let total = order
            .chunks(self.cfg.batch_size)
            .filter(|c| c.len() >= 2)
            .count();
        for chunk in order.chunks(self.cfg.batch_size) {
            if chunk.len() < 2 {
                continue;
            }
            let t0 = std::time::Instant::now();
            let b = if shared {
                self.assemble_shared(data, chunk, rng)
            } else {
                self.assemble(data, split, chunk, rng)
            };
            self.batch(data, tok, &b, train, &mut stats, rng);
            stats.seconds += t0.elapsed().as_secs_f64();
            progress(stats.batches, total, &stats);
        }
        stats
    }
}
