//! `RgConfig`: the `[rg]` section of the run config — the referential game's
//! sizes and hyper-parameters (spec §3.4–3.5, §4.3–4.4), defaults from the
//! spec. To add a field: a documented field and default here, its range in
//! [`RgConfig::validate`], and a line in `configs/smoke.toml` if the smoke run
//! needs a smaller value.

use anyhow::{bail, Result};
use serde::{Deserialize, Serialize};

/// Co-occurrence grounding loss of ETHER+ (spec §5.6).
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum CoMode {
    /// Not used (plain ETHER).
    Off,
    /// +(1−ε) if the token is in the sample's goal, −(1−ε) otherwise (the paper's text).
    Dual,
    /// Absent entries masked out (the version most likely behind the numbers).
    PositivesOnly,
}

/// Where a training game's K distractors come from (`rg.candidates`).
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum Candidates {
    /// K distractors drawn per game from the split, each stimulus of each
    /// game augmented on its own (the original code: the listener encodes
    /// G·(K+1) images per update).
    Sampled,
    /// The batch's own targets: each message is scored against the
    /// listener's copies of all G targets of the batch (drawn without
    /// replacement from the split, so for each game the other G − 1 are a
    /// uniform draw without replacement that excludes the target; K = G − 1,
    /// `rg.k_train` unused). The listener encodes G images per update; each
    /// listener copy is one augmentation draw per image per batch, shared by
    /// the G games. Validation keeps per-game sampling with `rg.k_val`.
    Batch,
}

/// Referential-game settings.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct RgConfig {
    /// Speaker MLP widths after the flattened encoder features.
    pub speaker_mlp: Vec<usize>,
    /// Dropout of the speaker MLP blocks.
    pub speaker_dropout: f32,
    /// Token embedding width of the speaker.
    pub token_embed: usize,
    /// Speaker GRU hidden size (also the initial-state MLP and decoder width).
    pub speaker_hidden: usize,
    /// Mix the semantic prior π(v) into the decoder's distribution (ETHER: on).
    pub semantic_prior: bool,
    /// Channels of the listener's three convs (7×7/2, 4×4/2, 3×3/2).
    pub listener_channels: [usize; 3],
    /// Widths of the listener's feature converter (the last is the score width).
    pub listener_converter: [usize; 3],
    /// Width of the listener's message embedding (linear 64 → this, no bias).
    pub listener_embed: usize,
    /// Learnable no-target logit ν and target replacement w.p. 1/(K+2).
    pub descriptive: bool,
    /// The listener reads stimuli through the shared encoder E (the paper's
    /// figure) instead of its own CNN; its converter then starts at the
    /// flattened E features (3136 → widths 1 and 2 of `listener_converter`).
    pub listener_shares_encoder: bool,
    /// Distractors per training game.
    pub k_train: usize,
    /// Distractors per validation game.
    pub k_val: usize,
    /// Targets per batch.
    pub batch_size: usize,
    /// D_RG capacity (stimuli).
    pub capacity: usize,
    /// Fraction of buffer slots in the training split (the rest validate).
    pub train_frac: f64,
    /// RG epochs per update.
    pub epochs: usize,
    /// Stop early when validation accuracy reaches this.
    pub early_stop_acc: f64,
    pub learning_rate: f64,
    pub adam_eps: f64,
    /// Weight of the lazy loss.
    pub lazy_factor: f64,
    /// The lazy loss is on only while the running train accuracy exceeds this.
    pub lazy_gate_acc: f64,
    /// Hard forward, soft backward (STGS). `false` sends the soft Gumbel sample.
    pub straight_through: bool,
    /// Probability of blurring each stimulus.
    pub blur_p: f64,
    /// Range of the blur's σ, drawn per 3-channel frame.
    pub blur_sigma: [f64; 2],
    /// Side of the blur kernel (odd).
    pub blur_kernel: usize,
    /// Random affine per stimulus (off, as the original's runs; applied
    /// before the blur): angle ~ U[±affine_degrees], whole-pixel shifts ~
    /// U[±affine_translate_px], bilinear, fill 0.
    pub affine: bool,
    /// Largest rotation of the random affine, degrees.
    pub affine_degrees: f64,
    /// Largest shift of the random affine along x and along y, pixels.
    pub affine_translate_px: f64,
    /// Colour jitter per stimulus (off, as the original's runs; applied
    /// after the blur), factors drawn per 3-channel frame.
    pub color_jitter: bool,
    /// Probability of jittering a stimulus.
    pub jitter_p: f64,
    /// Brightness factor ~ U[max(0, 1 − s), 1 + s] (0 = no brightness change).
    pub jitter_brightness: f64,
    /// Contrast factor ~ U[max(0, 1 − s), 1 + s].
    pub jitter_contrast: f64,
    /// Saturation factor ~ U[max(0, 1 − s), 1 + s].
    pub jitter_saturation: f64,
    /// Hue shift ~ U[−h, h] turns of the colour wheel (h ≤ 0.5).
    pub jitter_hue: f64,
    /// Object-centric game: the listener's copy of the target is another
    /// frame of the same episode (another viewpoint on the same scene) from
    /// the same pool, not the speaker's frame; the descriptive replacement
    /// and the distractors then avoid the speaker's frame and that copy, and
    /// the replacement avoids the whole episode. Off (as the original's
    /// runs): the listener gets an independently augmented copy of the
    /// speaker's frame.
    pub object_centric: bool,
    /// Training candidates: `sampled` (per-game distractors, the original
    /// code) or `batch` (the batch's other targets, see [`Candidates`]).
    pub candidates: Candidates,
    /// Co-occurrence loss mode (ETHER+).
    pub cooccurrence: CoMode,
    /// λ of the co-occurrence loss.
    pub co_lambda: f64,
    /// ε_noise ~ U[0, co_eps_max].
    pub co_eps_max: f64,
    /// Weight λ of the information bonus `λ·L_info` (`losses::information_loss`):
    /// minus the batch mutual information between stimulus and token per
    /// position, added to the training loss. Our deviation [O] against the
    /// speaker's language collapsing onto a few messages; 0 (the paper and
    /// the original code) leaves it out.
    pub info_weight: f64,
    /// Weight of the collision penalty `losses::collision_loss`: the batch
    /// probability that two stimuli get the same message (through the first
    /// EoS), added to the training loss. Our deviation [O]: the listener
    /// sits at the ceiling the speaker's few messages allow
    /// (`rg_val/message_ceiling`), and this penalty acts on that ceiling
    /// directly. 0 (the paper and the original code) leaves it out.
    pub collision_weight: f64,
    /// Also train the speaker with the supervised CE on (stimulus, goal) (§5.2).
    pub supervised: bool,
    /// Validation stimuli (the first this many slots of the validation
    /// split, by slot) the language analysis of every RG round reads
    /// (`rg::language`: topographic similarity, posdis, bosdis, entropies,
    /// lexicon, the message dump `rg/round-NNNN/messages.jsonl`); 0 turns
    /// it off. An analysis, not part of the algorithm [O].
    pub language_sample: usize,
}

impl Default for RgConfig {
    fn default() -> Self {
        Self {
            speaker_mlp: vec![1024, 512, 256],
            speaker_dropout: 0.25,
            token_embed: 256,
            speaker_hidden: 1024,
            semantic_prior: true,
            listener_channels: [32, 64, 128],
            listener_converter: [32, 64, 256],
            listener_embed: 64,
            descriptive: false,
            listener_shares_encoder: false,
            k_train: 31,
            k_val: 7,
            batch_size: 32,
            capacity: 4096,
            train_frac: 0.75,
            epochs: 8,
            early_stop_acc: 0.99,
            learning_rate: 3e-4,
            adam_eps: 1e-16,
            lazy_factor: 1e-5,
            lazy_gate_acc: 0.1,
            straight_through: true,
            blur_p: 0.5,
            blur_sigma: [0.1, 2.0],
            blur_kernel: 5,
            affine: false,
            affine_degrees: 15.0,
            affine_translate_px: 10.0,
            color_jitter: false,
            jitter_p: 0.8,
            jitter_brightness: 0.8,
            jitter_contrast: 0.8,
            jitter_saturation: 0.8,
            jitter_hue: 0.1,
            object_centric: false,
            candidates: Candidates::Sampled,
            cooccurrence: CoMode::Off,
            co_lambda: 100.0,
            co_eps_max: 0.2,
            info_weight: 0.0,
            collision_weight: 0.0,
            supervised: false,
            language_sample: 1000,
        }
    }
}

impl RgConfig {
    /// Check ranges.
    ///
    /// # Errors
    /// The first violated rule, naming the `rg.` key.
    pub fn validate(&self) -> Result<()> {
        let checks: Vec<(bool, String)> = vec![
            (
                !self.speaker_mlp.is_empty() && self.speaker_mlp.iter().all(|&w| w > 0),
                "rg.speaker_mlp widths must be > 0 (at least one)".into(),
            ),
            (
                (0.0..1.0).contains(&self.speaker_dropout),
                format!(
                    "rg.speaker_dropout must be in [0, 1), got {}",
                    self.speaker_dropout
                ),
            ),
            (
                self.token_embed > 0 && self.speaker_hidden > 0 && self.listener_embed > 0,
                "rg.token_embed, rg.speaker_hidden and rg.listener_embed must be > 0".into(),
            ),
            (
                self.listener_channels.iter().all(|&c| c > 0)
                    && self.listener_converter.iter().all(|&c| c > 0),
                "rg.listener_channels and rg.listener_converter must be > 0".into(),
            ),
            (
                self.k_train > 0 && self.k_val > 0,
                "rg.k_train and rg.k_val must be > 0".into(),
            ),
            (
                self.batch_size > 1,
                "rg.batch_size must be > 1 (batch norm)".into(),
            ),
            (
                self.train_frac > 0.0 && self.train_frac < 1.0,
                format!("rg.train_frac must be in (0, 1), got {}", self.train_frac),
            ),
            (
                self.capacity > self.k_train + 1,
                format!(
                    "rg.capacity must exceed rg.k_train + 1 = {}",
                    self.k_train + 1
                ),
            ),
            (self.epochs > 0, "rg.epochs must be > 0".into()),
            (
                self.learning_rate > 0.0 && self.learning_rate.is_finite(),
                format!("rg.learning_rate must be > 0, got {}", self.learning_rate),
            ),
            (self.adam_eps > 0.0, "rg.adam_eps must be > 0".into()),
            (
                self.lazy_factor >= 0.0,
                "rg.lazy_factor must be >= 0".into(),
            ),
            (
                (0.0..=1.0).contains(&self.blur_p),
                "rg.blur_p must be in [0, 1]".into(),
            ),
            (
                self.blur_sigma[0] > 0.0 && self.blur_sigma[0] <= self.blur_sigma[1],
                "rg.blur_sigma must be [lo, hi] with 0 < lo <= hi".into(),
            ),
            (
                self.blur_kernel % 2 == 1,
                format!("rg.blur_kernel must be odd, got {}", self.blur_kernel),
            ),
            (
                (0.0..=180.0).contains(&self.affine_degrees)
                    && (0.0..=1e4).contains(&self.affine_translate_px),
                "rg.affine_degrees must be in [0, 180] and rg.affine_translate_px >= 0".into(),
            ),
            (
                (0.0..=1.0).contains(&self.jitter_p),
                "rg.jitter_p must be in [0, 1]".into(),
            ),
            (
                [
                    self.jitter_brightness,
                    self.jitter_contrast,
                    self.jitter_saturation,
                ]
                .iter()
                .all(|s| (0.0..=1e3).contains(s))
                    && (0.0..=0.5).contains(&self.jitter_hue),
                "rg.jitter_brightness / _contrast / _saturation must be >= 0 and \
                 rg.jitter_hue in [0, 0.5]"
                    .into(),
            ),
            (self.co_lambda >= 0.0, "rg.co_lambda must be >= 0".into()),
            (
                self.info_weight >= 0.0 && self.info_weight.is_finite(),
                format!("rg.info_weight must be >= 0, got {}", self.info_weight),
            ),
            (
                self.collision_weight >= 0.0 && self.collision_weight.is_finite(),
                format!(
                    "rg.collision_weight must be >= 0, got {}",
                    self.collision_weight
                ),
            ),
            (
                (0.0..1.0).contains(&self.co_eps_max),
                "rg.co_eps_max must be in [0, 1)".into(),
            ),
            (
                self.candidates == Candidates::Sampled
                    || !(self.descriptive || self.object_centric),
                "rg.candidates = \"batch\" scores the batch's own listener copies; \
                 it has no descriptive replacement or object-centric copy \
                 (set rg.descriptive = false and rg.object_centric = false, \
                 or rg.candidates = \"sampled\")"
                    .into(),
            ),
        ];
        for (ok, msg) in checks {
            if !ok {
                bail!("invalid config: {msg}");
            }
        }
        Ok(())
    }
}
