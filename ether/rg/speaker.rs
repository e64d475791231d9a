//! The speaker / instruction generator (spec §4.3), one module for HIGhER's
//! captioner and ETHER's RG speaker: the shared encoder `E` (borrowed, so the
//! RL agent's instance is the one trained), an MLP to `v` [B, 256], an
//! initial-state MLP to h0, a GRU over 10 positions fed with token
//! embeddings (SoS first, then the greedy id or, with teacher forcing, the
//! goal id), a token decoder to logits z_l, the optional semantic prior
//! π(v) mixed in as ½(softmax z_l + π), and per-position STGS messages with a
//! learned temperature τ_l = 1/(softplus(u·h_l) + 0.2).
//!
//! Parameters under `<prefix>.`: `mlp.*`, `init_h.*`, `init_h_out.*`,
//! `tok_emb.weight`, `gru.*`, `decoder.*`, `decoder_out.*`, `temperature.weight`,
//! and with the prior `prior_emb.weight`, `prior_a.weight`, `prior_b.weight`.
//! To add a decoding variant, add a [`MessageMode`] arm in `forward`.

use crate::env::tokenizer::{EOS, GOAL_LEN, SOS, VOCAB};
use crate::nets::encoder::Encoder;
use crate::rg::config::{CoMode, RgConfig};
use autodiff::ops::random::gumbel_noise;
use autodiff::{Params, Tape, Tensor, Var};
use nn::{
    Embedding, EmbeddingConfig, Gru, Init, Linear, LinearConfig, Mlp, MlpConfig, Mode, RnnConfig,
};
use rand::Rng;

/// How the message sent to the listener is formed.
#[derive(Clone, Copy, Debug)]
pub enum MessageMode<'a> {
    /// `onehot(greedy ids)` (eval; no gradient to the speaker).
    Greedy,
    /// STGS: `onehot(argmax((ℓ_l + G_l)/τ_l))` forward, soft gradient;
    /// one noise tensor [B, 64] per position.
    Stgs(&'a [Tensor]),
    /// The soft Gumbel sample `softmax((ℓ_l + G_l)/τ_l)` itself.
    Soft(&'a [Tensor]),
}

/// What one decoding pass produced (l = position, B = batch).
#[derive(Clone, Debug)]
pub struct SpeakerOutput {
    /// Message [B, 10, 64] for the listener.
    pub message: Var,
    /// Raw decoder logits z_l [B, 64] (the supervised loss uses these).
    pub logits: Vec<Var>,
    /// Decoder distribution p_l [B, 64] (prior mixed in when on).
    pub probs: Vec<Var>,
    /// ℓ_l = log(p_l + 1e-8) [B, 64].
    pub logp: Vec<Var>,
    /// τ_l [B, 1].
    pub tau: Vec<Var>,
    /// Greedy ids, row-major [B][10], every position after the first EoS set to EoS.
    pub ids: Vec<[u32; GOAL_LEN]>,
    /// Cosines c_w = ⟨norm(A λ_w), norm(Bv v)⟩ [B, 64] (semantic prior or
    /// co-occurrence loss on).
    pub cos: Option<Var>,
}

/// The speaker's own layers (the encoder is passed to `forward`).
#[derive(Clone, Debug)]
pub struct Speaker {
    pub mlp: Mlp,
    pub init_h: Mlp,
    pub init_h_out: Linear,
    pub tok_emb: Embedding,
    pub gru: Gru,
    pub decoder: Mlp,
    pub decoder_out: Linear,
    pub temperature: Linear,
    /// The word embeddings λ_w and their projections A, Bv: built when the
    /// semantic prior is mixed in or the co-occurrence loss reads the
    /// cosines (ETHER+ with `rg.semantic_prior = false`, the paper's loss).
    pub prior: Option<Prior>,
    /// Mix π(v) = softmax(cos) into p_l (`rg.semantic_prior`).
    pub mix_prior: bool,
    pub hidden: usize,
}

/// Semantic prior layers: λ (64 × d), A and Bv (d → hidden, no bias).
#[derive(Clone, Debug)]
pub struct Prior {
    pub emb: Embedding,
    pub a: Linear,
    pub b: Linear,
}

impl Speaker {
    /// `feat` = flattened encoder features (3136 for 56×56 input).
    pub fn new<R: Rng + ?Sized>(
        cfg: &RgConfig,
        feat: usize,
        params: &mut Params,
        prefix: &str,
        rng: &mut R,
    ) -> Self {
        let p = |s: &str| format!("{prefix}.{s}");
        let h = cfg.speaker_hidden;
        let mlp_cfg = MlpConfig::new(feat, &cfg.speaker_mlp)
            .with_batch_norm()
            .with_dropout(cfg.speaker_dropout)
            .with_init(Init::kaiming_relu());
        let mlp = Mlp::new(&mlp_cfg, params, &p("mlp"), rng);
        let d = mlp_cfg.out_features();
        let init_h = Mlp::new(
            &MlpConfig::new(d, &[h, h]).with_batch_norm(),
            params,
            &p("init_h"),
            rng,
        );
        let init_h_out = Linear::new(&LinearConfig::new(h, h), params, &p("init_h_out"), rng);
        let tok_emb = Embedding::new(
            &EmbeddingConfig::new(VOCAB, cfg.token_embed),
            params,
            &p("tok_emb"),
            rng,
        );
        let gru = Gru::new(&RnnConfig::new(cfg.token_embed, h), params, &p("gru"), rng);
        let decoder = Mlp::new(
            &MlpConfig::new(h, &[h, h]).with_batch_norm(),
            params,
            &p("decoder"),
            rng,
        );
        let decoder_out = Linear::new(&LinearConfig::new(h, VOCAB), params, &p("decoder_out"), rng);
        let temperature = Linear::new(
            &LinearConfig::new(h, 1).no_bias(),
            params,
            &p("temperature"),
            rng,
        );
        let cosines = cfg.semantic_prior || cfg.cooccurrence != CoMode::Off;
        let prior = cosines.then(|| Prior {
            emb: Embedding::new(
                &EmbeddingConfig::new(VOCAB, d),
                params,
                &p("prior_emb"),
                rng,
            ),
            a: Linear::new(
                &LinearConfig::new(d, h).no_bias(),
                params,
                &p("prior_a"),
                rng,
            ),
            b: Linear::new(
                &LinearConfig::new(d, h).no_bias(),
                params,
                &p("prior_b"),
                rng,
            ),
        });
        Self {
            mlp,
            init_h,
            init_h_out,
            tok_emb,
            gru,
            decoder,
            decoder_out,
            temperature,
            prior,
            mix_prior: cfg.semantic_prior,
            hidden: h,
        }
    }

    /// Gumbel noise for one batch: 10 tensors [batch, 64] (spec §4.5's G).
    pub fn draw_noise<R: Rng + ?Sized>(batch: usize, rng: &mut R) -> Vec<Tensor> {
        (0..GOAL_LEN)
            .map(|_| gumbel_noise(&[batch, VOCAB], rng))
            .collect()
    }

    /// Cosines c [B, 64] between every prior word and `v` [B, d].
    fn prior_cosine(&self, tape: &mut Tape, params: &Params, prior: &Prior, v: Var) -> Var {
        let all: Vec<usize> = (0..VOCAB).collect();
        let lam = prior.emb.forward(tape, params, &all);
        let a = prior.a.forward(tape, params, lam);
        let a = tape.l2_normalize(a);
        let b = prior.b.forward(tape, params, v);
        let b = tape.l2_normalize(b);
        tape.matmul_t(b, false, a, true)
    }

    /// Decode 10 positions from stimuli `x` [B, C, H, W] through `encoder`.
    /// `teacher` [B·10] goal ids feed position l+1 with emb(g_l) instead of
    /// the greedy id. `rng` drives dropout (train mode).
    ///
    /// # Panics
    /// If `teacher` has the wrong length, or a noise tensor is not [B, 64].
    #[allow(clippy::too_many_arguments)]
    #[track_caller]
    pub fn forward<R: Rng>(
        &self,
        tape: &mut Tape,
        params: &Params,
        encoder: &Encoder,
        x: Var,
        mode: Mode,
        message: MessageMode,
        teacher: Option<&[u32]>,
        rng: &mut R,
    ) -> SpeakerOutput {
        let b = tape.shape(x)[0];
        if let Some(t) = teacher {
            assert_eq!(
                t.len(),
                b * GOAL_LEN,
                "Speaker::forward: teacher ids {} for batch {b}",
                t.len()
            );
        }
        let f = encoder.forward(tape, params, x, mode);
        let feat = tape.shape(f)[1..].iter().product();
        let f = tape.reshape(f, &[b, feat]);
        let v = self.mlp.forward(tape, params, f, mode, rng);
        let h0 = self.init_h.forward(tape, params, v, mode, rng);
        let mut h = self.init_h_out.forward(tape, params, h0);
        let (cos, prior) = match &self.prior {
            Some(pr) => {
                let c = self.prior_cosine(tape, params, pr, v);
                let pi = self.mix_prior.then(|| tape.softmax(c, 1));
                (Some(c), pi)
            }
            None => (None, None),
        };
        let mut input = self.tok_emb.forward(tape, params, &vec![SOS as usize; b]);
        let ones = tape.input(Tensor::ones(&[b, 1]));
        let mut out = SpeakerOutput {
            message: input,
            logits: Vec::new(),
            probs: Vec::new(),
            logp: Vec::new(),
            tau: Vec::new(),
            ids: vec![[EOS; GOAL_LEN]; b],
            cos,
        };
        let mut msgs = Vec::with_capacity(GOAL_LEN);
        for l in 0..GOAL_LEN {
            h = self.gru.step(tape, params, input, h);
            let d = self.decoder.forward(tape, params, h, mode, rng);
            let z = self.decoder_out.forward(tape, params, d);
            let sm = tape.softmax(z, 1);
            let p = match prior {
                Some(pi) => {
                    let s = tape.add(sm, pi);
                    tape.scale(s, 0.5)
                }
                None => sm,
            };
            let pe = tape.add_scalar(p, 1e-8);
            let lp = tape.log(pe);
            let u = self.temperature.forward(tape, params, h);
            let sp = tape.softplus(u);
            let sp = tape.add_scalar(sp, 0.2);
            let tau = tape.div(ones, sp);
            let lpv = tape.value(lp).data();
            let greedy: Vec<usize> = lpv.chunks_exact(VOCAB).map(argmax).collect();
            for (row, &w) in out.ids.iter_mut().zip(&greedy) {
                row[l] = w as u32;
            }
            let y = match message {
                MessageMode::Greedy => None,
                MessageMode::Stgs(noise) => Some(tape.gumbel_softmax_st(lp, &noise[l], tau)),
                MessageMode::Soft(noise) => Some(tape.gumbel_softmax(lp, &noise[l], tau)),
            };
            if let Some(y) = y {
                msgs.push(tape.reshape(y, &[b, 1, VOCAB]));
            }
            let next: Vec<usize> = match teacher {
                Some(t) => (0..b).map(|i| t[i * GOAL_LEN + l] as usize).collect(),
                None => greedy,
            };
            input = self.tok_emb.forward(tape, params, &next);
            out.logits.push(z);
            out.probs.push(p);
            out.logp.push(lp);
            out.tau.push(tau);
        }
        for row in &mut out.ids {
            mask_after_eos(row);
        }
        out.message = if msgs.is_empty() {
            tape.input(one_hot_ids(&out.ids))
        } else {
            tape.concat(&msgs, 1)
        };
        out
    }
}

pub use tensor::reduce::argmax;

/// Every position after the first EoS becomes EoS.
pub fn mask_after_eos(ids: &mut [u32]) {
    if let Some(k) = ids.iter().position(|&w| w == EOS) {
        ids[k..].fill(EOS);
    }
}

/// One-hot [B, 10, 64] of id rows.
pub fn one_hot_ids(ids: &[[u32; GOAL_LEN]]) -> Tensor {
    let mut t = Tensor::zeros(&[ids.len(), GOAL_LEN, VOCAB]);
    let d = t.data_mut();
    for (b, row) in ids.iter().enumerate() {
        for (l, &w) in row.iter().enumerate() {
            d[(b * GOAL_LEN + l) * VOCAB + w as usize] = 1.0;
        }
    }
    t
}
