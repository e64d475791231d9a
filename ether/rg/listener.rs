//! The listener of the ETHER referential game (spec §4.4): its own CNN
//! (conv 7×7/2, 4×4/2, 3×3/2, each pad 1, no bias, BN2d + ReLU), a feature
//! converter {linear → ReLU} ×3 then two BN1d to f_i [·, 256], a message
//! embedding (linear 64 → 64, no bias) read by an LSTM(64 → 256) from a zero
//! state, and per-prefix scores s_{l,i} = ⟨h_l, f_i⟩ [G, 10, K+1]; the
//! descriptive variant appends a learnable no-target logit ν (init 1.0).
//! With `listener_shares_encoder` the CNN is the shared encoder E (passed to
//! [`Listener::forward_with`]) and the converter starts at its flattened
//! features with the last two widths (spec §4.4).
//!
//! Parameters under `<prefix>.`: `conv{i}.weight`, `bn{i}.*`,
//! `convert{i}.{weight,bias}`, `convert_bn{0,1}.*`, `msg_emb.weight`,
//! `lstm.*`, and `nu` (descriptive).

use crate::env::tokenizer::{GOAL_LEN, VOCAB};
use crate::nets::encoder::Encoder;
use crate::rg::config::RgConfig;
use autodiff::{ParamId, Params, Tape, Tensor, Var};
use nn::{
    BatchNorm, BatchNormConfig, Conv2d, Conv2dConfig, Init, Linear, LinearConfig, Lstm, Mode,
    RnnConfig,
};
use rand::Rng;

/// The listener's layers.
#[derive(Clone, Debug)]
pub struct Listener {
    pub convs: Vec<Conv2d>,
    pub bns: Vec<BatchNorm>,
    pub convert: Vec<Linear>,
    pub convert_bns: [BatchNorm; 2],
    pub msg_emb: Linear,
    pub lstm: Lstm,
    /// The descriptive variant's no-target logit ν [1].
    pub nu: Option<ParamId>,
    /// Stimuli go through the shared encoder instead of `convs`.
    pub shares_encoder: bool,
}

impl Listener {
    /// Stimuli of `in_channels` planes and side `side` (56 → a 7×7 map),
    /// with its own CNN (`listener_shares_encoder` off).
    pub fn new<R: Rng + ?Sized>(
        cfg: &RgConfig,
        in_channels: usize,
        side: usize,
        params: &mut Params,
        prefix: &str,
        rng: &mut R,
    ) -> Self {
        Self::build(cfg, in_channels, side, None, params, prefix, rng)
    }

    /// Like [`Listener::new`]; with `listener_shares_encoder` on, the
    /// converter is sized for `encoder`'s flattened output and no CNN is built.
    pub fn new_with<R: Rng + ?Sized>(
        cfg: &RgConfig,
        in_channels: usize,
        side: usize,
        encoder: &Encoder,
        params: &mut Params,
        prefix: &str,
        rng: &mut R,
    ) -> Self {
        let s = encoder.out_side(side);
        let shared = cfg
            .listener_shares_encoder
            .then_some(encoder.out_channels * s * s);
        Self::build(cfg, in_channels, side, shared, params, prefix, rng)
    }

    fn build<R: Rng + ?Sized>(
        cfg: &RgConfig,
        in_channels: usize,
        side: usize,
        shared_feat: Option<usize>,
        params: &mut Params,
        prefix: &str,
        rng: &mut R,
    ) -> Self {
        let p = |s: &str| format!("{prefix}.{s}");
        let mut convs = Vec::new();
        let mut bns = Vec::new();
        // With the shared encoder, the converter's first layer is the
        // encoder's own output: its widths start at the second entry.
        let (mut fin, widths) = match shared_feat {
            Some(feat) => (feat, &cfg.listener_converter[1..]),
            None => {
                let (mut cin, mut s) = (in_channels, side);
                for (i, (&c, k)) in cfg.listener_channels.iter().zip([7, 4, 3]).enumerate() {
                    let cc = Conv2dConfig::new(cin, c, k)
                        .stride(2)
                        .padding(1)
                        .no_bias()
                        .with_init(Init::kaiming_relu());
                    s = cc.out_size(s);
                    convs.push(Conv2d::new(&cc, params, &p(&format!("conv{i}")), rng));
                    bns.push(BatchNorm::new(
                        &BatchNormConfig::new(c),
                        params,
                        &p(&format!("bn{i}")),
                    ));
                    cin = c;
                }
                assert!(
                    s > 0,
                    "Listener::new: stimuli of side {side} vanish in the CNN"
                );
                (cin * s * s, &cfg.listener_converter[..])
            }
        };
        let mut convert = Vec::new();
        for (i, &w) in widths.iter().enumerate() {
            let lc = LinearConfig::new(fin, w).with_init(Init::kaiming_relu());
            convert.push(Linear::new(&lc, params, &p(&format!("convert{i}")), rng));
            fin = w;
        }
        let convert_bns = [0, 1].map(|i| {
            BatchNorm::new(
                &BatchNormConfig::new(fin),
                params,
                &p(&format!("convert_bn{i}")),
            )
        });
        let e = cfg.listener_embed;
        let msg_emb = Linear::new(
            &LinearConfig::new(VOCAB, e).no_bias(),
            params,
            &p("msg_emb"),
            rng,
        );
        let lstm = Lstm::new(&RnnConfig::new(e, fin), params, &p("lstm"), rng);
        let nu = cfg
            .descriptive
            .then(|| params.add(&p("nu"), Tensor::full(&[1], 1.0)));
        Self {
            convs,
            bns,
            convert,
            convert_bns,
            msg_emb,
            lstm,
            nu,
            shares_encoder: shared_feat.is_some(),
        }
    }

    /// Features f [N, 256] of stimuli [N, C, H, W].
    ///
    /// # Panics
    /// If the listener shares the encoder and `encoder` is `None`.
    #[track_caller]
    pub fn features(
        &self,
        tape: &mut Tape,
        params: &Params,
        encoder: Option<&Encoder>,
        x: Var,
        mode: Mode,
    ) -> Var {
        let mut h = x;
        if self.shares_encoder {
            let e = encoder.expect("Listener::features: listener_shares_encoder needs the encoder");
            h = e.forward(tape, params, h, mode);
        }
        if !self.convs.is_empty() {
            // BN + ReLU folded into the next conv (the same values).
            h = nn::conv_bn_relu_stack(tape, params, &self.convs, &self.bns, h, mode);
        }
        let n = tape.shape(h)[0];
        let flat = tape.shape(h)[1..].iter().product();
        h = tape.reshape(h, &[n, flat]);
        for lin in &self.convert {
            let y = lin.forward(tape, params, h);
            h = tape.relu(y);
        }
        for bn in &self.convert_bns {
            h = bn.forward(tape, params, h, mode);
        }
        h
    }

    /// Scores [G, 10, K+1] (K+2 with ν) of `message` [G, 10, 64] against
    /// `stimuli` [G·(K+1), C, H, W], game-major.
    ///
    /// # Panics
    /// If the stimuli do not split into `G` games or the message is not [G, 10, 64].
    #[track_caller]
    pub fn forward(
        &self,
        tape: &mut Tape,
        params: &Params,
        message: Var,
        stimuli: Var,
        mode: Mode,
    ) -> Var {
        self.forward_with(tape, params, None, message, stimuli, mode)
    }

    /// Scores [G, 10, G] of every message of `message` [G, 10, 64] against
    /// every one of the G `stimuli` [G, C, H, W] (`rg.candidates = "batch"`):
    /// game i's candidates are the batch's G listener copies in order, its
    /// own at position i. The same function as [`Listener::forward_with`] on
    /// the G·G stimuli that repeat the G copies for every game (batch-norm
    /// statistics included: each copy then appears G times), with G images
    /// encoded instead of G². Not for the descriptive variant.
    ///
    /// # Panics
    /// If the message is not [G, 10, 64] for the G stimuli, or the listener is descriptive.
    #[track_caller]
    pub fn forward_shared(
        &self,
        tape: &mut Tape,
        params: &Params,
        encoder: Option<&Encoder>,
        message: Var,
        stimuli: Var,
        mode: Mode,
    ) -> Var {
        let ms = tape.shape(message).to_vec();
        let g = tape.shape(stimuli)[0];
        assert!(
            ms.len() == 3 && ms[0] == g && ms[1] == GOAL_LEN && ms[2] == VOCAB,
            "Listener::forward_shared: message {ms:?} must be [{g}, 10, 64] for {g} stimuli"
        );
        assert!(
            self.nu.is_none(),
            "Listener::forward_shared: the descriptive listener needs per-game candidates"
        );
        let f = self.features(tape, params, encoder, stimuli, mode);
        let d = tape.shape(f)[1];
        let flat = tape.reshape(message, &[g * GOAL_LEN, VOCAB]);
        let e = self.msg_emb.forward(tape, params, flat);
        let e = tape.reshape(e, &[g, GOAL_LEN, self.msg_emb.cfg.out_features]);
        let (h, _) = self.lstm.forward(tape, params, e, None);
        let h = tape.reshape(h, &[g * GOAL_LEN, d]);
        let s = tape.matmul_t(h, false, f, true);
        tape.reshape(s, &[g, GOAL_LEN, g])
    }

    /// [`Listener::forward`] with the shared encoder (needed when the
    /// listener shares it).
    #[track_caller]
    pub fn forward_with(
        &self,
        tape: &mut Tape,
        params: &Params,
        encoder: Option<&Encoder>,
        message: Var,
        stimuli: Var,
        mode: Mode,
    ) -> Var {
        let ms = tape.shape(message).to_vec();
        assert!(
            ms.len() == 3 && ms[1] == GOAL_LEN && ms[2] == VOCAB,
            "Listener::forward: message {ms:?} must be [G, 10, 64]"
        );
        let g = ms[0];
        let n = tape.shape(stimuli)[0];
        assert!(
            n.is_multiple_of(g) && n > 0,
            "Listener::forward: {n} stimuli do not split into {g} games"
        );
        let f = self.features(tape, params, encoder, stimuli, mode);
        let d = tape.shape(f)[1];
        let f = tape.reshape(f, &[g, n / g, d]);
        let flat = tape.reshape(message, &[g * GOAL_LEN, VOCAB]);
        let e = self.msg_emb.forward(tape, params, flat);
        let e = tape.reshape(e, &[g, GOAL_LEN, self.msg_emb.cfg.out_features]);
        let (h, _) = self.lstm.forward(tape, params, e, None);
        let s = tape.matmul_t(h, false, f, true);
        match self.nu {
            Some(nu) => {
                let v = tape.param(params, nu);
                let v = tape.reshape(v, &[1, 1, 1]);
                let col = tape.broadcast_to(v, &[g, GOAL_LEN, 1]);
                tape.concat(&[s, col], 2)
            }
            None => s,
        }
    }
}
