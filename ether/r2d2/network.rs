//! The R2D2 agent network of spec §4.2 on `nn` layers:
//! encoder E → two FiLM blocks (with coordinate maps) conditioned on the goal
//! encoding → MLP → [m, prev-action embedding, prev reward] → LSTM core →
//! dueling head on [h, prev reward, prev action one-hot].
//!
//! Sequences are time-major everywhere here: row `t·B + b` is step t of
//! sequence b, so one step is a contiguous block of rows and the per-step
//! states concatenate along axis 0 back into `[T·B, H]`.
//!
//! The goal encoder (embedding → GRU over 10 tokens → linear) is the most
//! expensive per-sample piece and goals repeat, so callers encode each
//! distinct goal once ([`distinct_goals`], [`AgentNet::encode_goals`]) and
//! pick rows with `index_select`.
//!
//! To change a size, use [`NetConfig`]; to add an input to the core or the
//! head, extend [`AgentNet::core_inputs`] / [`AgentNet::head`] and the widths
//! computed in [`AgentNet::new`].

use crate::config::NetConfig;
use autodiff::{Params, Tape, Tensor, Var};
use nn::{
    BatchNorm, BatchNormConfig, Conv2d, Conv2dConfig, Dueling, DuelingConfig, Embedding,
    EmbeddingConfig, Film, FilmConfig, Gru, Init, Linear, LinearConfig, Lstm, Mlp, MlpConfig, Mode,
    RnnConfig,
};
use rand::Rng;
use std::collections::HashMap;
use std::sync::Arc;

use crate::nets::encoder::Encoder;

/// BabyAI actions.
pub const N_ACTIONS: usize = 7;
/// Goal embedding rows: 64 words + the EoS row 0, kept at zero (spec §4.2).
pub const GOAL_ROWS: usize = 65;
/// Goal tokens per goal.
pub const GOAL_LEN: usize = 10;

/// The 4 coordinate maps `[4, s, s]` of the FiLM blocks (spec §4.2): x and y
/// are cell-centre coordinates in [−1, 1], transposed with the sign of y
/// flipped as the original code does; ρ is divided by the half-diagonal in
/// *cell* units (so it stays small); θ = atan2(y, x)/π.
pub fn coord_maps(s: usize) -> Tensor {
    let centre = |i: usize| (i as f32 + 0.5) / s as f32 * 2.0 - 1.0;
    let half = s as f32 / 2.0;
    let div = (half * half + half * half).sqrt();
    let mut data = vec![0.0f32; 4 * s * s];
    for i in 0..s {
        for j in 0..s {
            // Transposed meshgrid: x varies along rows, y along columns.
            let x = centre(i);
            let y = -centre(j);
            let k = i * s + j;
            data[k] = x;
            data[s * s + k] = y;
            data[2 * s * s + k] = (x * x + y * y).sqrt() / div;
            data[3 * s * s + k] = y.atan2(x) / std::f32::consts::PI;
        }
    }
    Tensor::from_vec(&[4, s, s], data)
}

/// Distinct goals in order of first appearance and, per input row, the index
/// of its goal in that list.
pub fn distinct_goals(goals: &[[u8; GOAL_LEN]]) -> (Vec<[u8; GOAL_LEN]>, Vec<usize>) {
    let mut seen: HashMap<[u8; GOAL_LEN], usize> = HashMap::new();
    let mut list = Vec::new();
    let idx = goals
        .iter()
        .map(|g| {
            *seen.entry(*g).or_insert_with(|| {
                list.push(*g);
                list.len() - 1
            })
        })
        .collect();
    (list, idx)
}

/// One FiLM block: z = [x, coords]; u = ReLU(BN(conv1×1 z)); v = conv3×3 u;
/// out = ReLU(BN(γ(e)⊙v + β(e))) + u.
#[derive(Clone, Debug)]
pub struct FilmBlock {
    pub conv1: Conv2d,
    pub bn1: BatchNorm,
    pub conv2: Conv2d,
    pub film: Film,
    pub bn2: BatchNorm,
}

impl FilmBlock {
    /// x `[N, C, s, s]`, goal encoding e `[N, cond]`, coordinate maps `[N, 4, s, s]`
    /// (already repeated over the batch) → `[N, C, s, s]`.
    pub fn forward(
        &self,
        tape: &mut Tape,
        params: &Params,
        x: Var,
        e: Var,
        coords: Var,
        mode: Mode,
    ) -> Var {
        let z = tape.concat(&[x, coords], 1);
        let c1 = self.conv1.forward(tape, params, z);
        let u = self.bn1.forward_relu(tape, params, c1, mode);
        let v = self.conv2.forward(tape, params, u);
        let f = self.film.forward(tape, params, v, e);
        let r = self.bn2.forward_relu(tape, params, f, mode);
        tape.add(r, u)
    }
}

/// Inputs of an unroll over T steps of B sequences, time-major (row t·B + b).
#[derive(Clone, Debug)]
pub struct StepInputs {
    pub steps: usize,
    pub batch: usize,
    /// Previous action of each row, `[T·B]`.
    pub prev_actions: Vec<usize>,
    /// Previous env reward of each row, `[T·B]`.
    pub prev_rewards: Vec<f32>,
    /// Start this row from the zero state (the step follows a `done`), `[T·B]`.
    pub reset: Vec<bool>,
}

/// The inputs of one acting step of N actors ([`AgentNet::act`]).
#[derive(Clone, Copy, Debug)]
pub struct ActInputs<'a> {
    /// Frames `[N, C, S, S]` in [0, 1].
    pub obs: &'a Arc<Tensor>,
    /// Goal encodings `[N, goal_out]`.
    pub goal_enc: &'a Tensor,
    /// Previous action and env reward of each actor, `[N]`.
    pub prev_actions: &'a [usize],
    pub prev_rewards: &'a [f32],
}

/// Output of [`AgentNet::unroll`].
#[derive(Clone, Copy, Debug)]
pub struct Unrolled {
    /// Q-values `[T·B, 7]`, time-major.
    pub q: Var,
    /// Final hidden and cell state `[B, H]`.
    pub h: Var,
    pub c: Var,
}

/// The RL agent of spec §4.2.
#[derive(Clone, Debug)]
pub struct AgentNet {
    pub cfg: NetConfig,
    /// Observation planes (12 = 4 stacked RGB frames) and side.
    pub in_channels: usize,
    pub obs_size: usize,
    /// Side of the encoder's output map (7 for 56×56).
    pub feat_side: usize,
    pub encoder: Encoder,
    pub goal_embed: Embedding,
    pub goal_gru: Gru,
    pub goal_out: Linear,
    pub blocks: Vec<FilmBlock>,
    pub mlp: Mlp,
    pub action_embed: Embedding,
    pub core: Lstm,
    pub head: Dueling,
    coords: Tensor,
}

impl AgentNet {
    /// Register every parameter under `prefix` (e.g. `r2d2`). Init per spec
    /// §4.1: Kaiming fan-out ×√2 for encoder, FiLM-block convs and the MLP,
    /// ×1 for the FiLM linears; GRU, LSTM, embeddings, goal-out and dueling
    /// linears keep PyTorch's defaults.
    pub fn new<R: Rng + ?Sized>(
        cfg: &NetConfig,
        in_channels: usize,
        obs_size: usize,
        params: &mut Params,
        prefix: &str,
        rng: &mut R,
    ) -> Self {
        let p = |s: &str| format!("{prefix}.{s}");
        let encoder = Encoder::new(
            in_channels,
            cfg.encoder_channels,
            params,
            &p("encoder"),
            rng,
        );
        let feat_side = encoder.out_side(obs_size);
        let goal_embed = Embedding::new(
            &EmbeddingConfig::new(GOAL_ROWS, cfg.goal_embed).padding_idx(0),
            params,
            &p("goal.embed"),
            rng,
        );
        let goal_gru = Gru::new(
            &RnnConfig::new(cfg.goal_embed, cfg.goal_hidden),
            params,
            &p("goal.gru"),
            rng,
        );
        let goal_out = Linear::new(
            &LinearConfig::new(cfg.goal_hidden, cfg.goal_out),
            params,
            &p("goal.out"),
            rng,
        );
        let fc = cfg.film_channels;
        let mut blocks = Vec::new();
        let mut cin = encoder.out_channels;
        for i in 0..cfg.film_blocks {
            let bp = p(&format!("film.{i}"));
            let conv1 = Conv2d::new(
                &Conv2dConfig::new(cin + 4, fc, 1)
                    .no_bias()
                    .with_init(Init::kaiming_relu()),
                params,
                &format!("{bp}.conv1"),
                rng,
            );
            let bn1 = BatchNorm::new(&BatchNormConfig::new(fc), params, &format!("{bp}.bn1"));
            let conv2 = Conv2d::new(
                &Conv2dConfig::new(fc, fc, 3)
                    .padding(1)
                    .no_bias()
                    .with_init(Init::kaiming_relu()),
                params,
                &format!("{bp}.conv2"),
                rng,
            );
            let film = Film::new(
                &FilmConfig::new(cfg.goal_out, fc).with_init(Init::KaimingNormalFanOut {
                    gain: 1.0,
                    bias_bound: 0.08,
                }),
                params,
                &format!("{bp}.film"),
                rng,
            );
            let bn2 = BatchNorm::new(&BatchNormConfig::new(fc), params, &format!("{bp}.bn2"));
            blocks.push(FilmBlock {
                conv1,
                bn1,
                conv2,
                film,
                bn2,
            });
            cin = fc;
        }
        let flat = cin * feat_side * feat_side;
        let mlp = Mlp::new(
            &MlpConfig::new(flat, &cfg.mlp)
                .with_batch_norm()
                .with_init(Init::kaiming_relu()),
            params,
            &p("mlp"),
            rng,
        );
        let action_embed = Embedding::new(
            &EmbeddingConfig::new(N_ACTIONS, cfg.action_embed),
            params,
            &p("action_embed"),
            rng,
        );
        let core_in = mlp.cfg.out_features() + cfg.action_embed + 1;
        let core = Lstm::new(
            &RnnConfig::new(core_in, cfg.lstm_hidden),
            params,
            &p("core"),
            rng,
        );
        let head = Dueling::new(
            &DuelingConfig::new(cfg.lstm_hidden + 1 + N_ACTIONS, N_ACTIONS),
            params,
            &p("head"),
            rng,
        );
        Self {
            cfg: cfg.clone(),
            in_channels,
            obs_size,
            feat_side,
            encoder,
            goal_embed,
            goal_gru,
            goal_out,
            blocks,
            mlp,
            action_embed,
            core,
            head,
            coords: coord_maps(feat_side),
        }
    }

    /// f32 elements of one observation.
    pub fn obs_len(&self) -> usize {
        self.in_channels * self.obs_size * self.obs_size
    }

    /// Shape of `n` observations as [`AgentNet::act`] takes them: `[n, C, S, S]`.
    pub fn obs_shape(&self, n: usize) -> [usize; 4] {
        [n, self.in_channels, self.obs_size, self.obs_size]
    }

    /// Encode `goals` (ids < 65): embed → GRU over all 10 positions → the
    /// last output → linear; `[G, goal_out]`.
    pub fn encode_goals(&self, tape: &mut Tape, params: &Params, goals: &[[u8; GOAL_LEN]]) -> Var {
        // Token ids time-major (row t·G + g), the GRU kernels' layout.
        let ids: Vec<usize> = (0..GOAL_LEN)
            .flat_map(|t| goals.iter().map(move |g| g[t] as usize))
            .collect();
        let x = self.goal_embed.forward(tape, params, &ids);
        let (_, h) = self
            .goal_gru
            .forward_time_major(tape, params, x, goals.len(), None);
        self.goal_out.forward(tape, params, h)
    }

    /// obs `[N, C, S, S]`, goal encodings e `[N, goal_out]` → m `[N, mlp_out]`.
    pub fn features(&self, tape: &mut Tape, params: &Params, obs: Var, e: Var, mode: Mode) -> Var {
        let n = tape.shape(obs)[0];
        let s = self.feat_side;
        let mut x = self.encoder.forward(tape, params, obs, mode);
        // The coordinate maps repeated over the batch: a constant input.
        let mut coords = tape.alloc(&[n, 4, s, s]);
        for chunk in coords.data_mut().chunks_exact_mut(4 * s * s) {
            chunk.copy_from_slice(self.coords.data());
        }
        let coords = tape.input(coords);
        for b in &self.blocks {
            x = b.forward(tape, params, x, e, coords, mode);
        }
        let c = tape.shape(x)[1];
        let flat = tape.reshape(x, &[n, c * s * s]);
        // The MLP has no dropout, so its RNG is never drawn from.
        let mut no_dropout = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(0);
        self.mlp.forward(tape, params, flat, mode, &mut no_dropout)
    }

    /// [m, embed(prev_action), prev_reward] → `[N, mlp_out + action_embed + 1]`.
    fn core_inputs(
        &self,
        tape: &mut Tape,
        params: &Params,
        m: Var,
        prev_actions: &[usize],
        prev_r: Var,
    ) -> Var {
        let a = self.action_embed.forward(tape, params, prev_actions);
        tape.concat(&[m, a, prev_r], 1)
    }

    /// Dueling Q on [h, prev_reward, one_hot(prev_action)] → `[N, 7]`.
    fn head(
        &self,
        tape: &mut Tape,
        params: &Params,
        h: Var,
        prev_actions: &[usize],
        prev_r: Var,
    ) -> Var {
        let n = prev_actions.len();
        let mut oh = tape.alloc_zeroed(&[n, N_ACTIONS]);
        for (row, &a) in oh.data_mut().chunks_exact_mut(N_ACTIONS).zip(prev_actions) {
            row[a] = 1.0;
        }
        let oh = tape.input(oh);
        let z = tape.concat(&[h, prev_r, oh], 1);
        self.head.forward(tape, params, z)
    }

    /// Unroll over T steps of B sequences from (h0, c0) `[B, H]`: obs
    /// `[T·B, C, S, S]` and goal encodings e `[T·B, goal_out]`, time-major.
    /// The state is set to zero before every row with `reset` (the actor's
    /// state after an episode end). Features run as one batch of T·B frames
    /// (BatchNorm statistics over all of them in train mode).
    ///
    /// # Panics
    /// If the row counts disagree with `inp.steps · inp.batch`.
    #[allow(clippy::too_many_arguments)]
    #[track_caller]
    pub fn unroll(
        &self,
        tape: &mut Tape,
        params: &Params,
        inp: &StepInputs,
        obs: Var,
        e: Var,
        h0: Var,
        c0: Var,
        mode: Mode,
    ) -> Unrolled {
        let (t_len, b) = (inp.steps, inp.batch);
        let rows = t_len * b;
        assert!(
            tape.shape(obs)[0] == rows
                && tape.shape(e)[0] == rows
                && inp.prev_actions.len() == rows
                && inp.prev_rewards.len() == rows
                && inp.reset.len() == rows,
            "AgentNet::unroll: obs {:?}, e {:?}, {} prev actions, {} prev rewards, {} resets for [T {t_len} · B {b}] rows",
            tape.shape(obs),
            tape.shape(e),
            inp.prev_actions.len(),
            inp.prev_rewards.len(),
            inp.reset.len()
        );
        let m = self.features(tape, params, obs, e, mode);
        let mut pr = tape.alloc(&[rows, 1]);
        pr.data_mut().copy_from_slice(&inp.prev_rewards);
        let pr = tape.input(pr);
        let x = self.core_inputs(tape, params, m, &inp.prev_actions, pr);
        // The input projection of all T·B rows in one GEMM, then all steps in
        // one sequence node; a reset zeroes the row's state before its step.
        let keep: Option<Vec<f32>> = inp.reset.iter().any(|&r| r).then(|| {
            inp.reset
                .iter()
                .map(|&r| if r { 0.0 } else { 1.0 })
                .collect()
        });
        let state = nn::LstmState { h: h0, c: c0 };
        let (hs_all, st) = self
            .core
            .forward_time_major(tape, params, x, state, keep.as_deref());
        let (h, c) = (st.h, st.c);
        let q = self.head(tape, params, hs_all, &inp.prev_actions, pr);
        Unrolled { q, h, c }
    }

    /// One acting step for N actors on a no-grad tape (cleared first, reused
    /// across steps): obs `[N, C, S, S]` in [0, 1] (shared with the tape, not
    /// copied: clear the tape before writing the next step's frames, or
    /// `Arc::make_mut` copies them), goal encodings `[N,
    /// goal_out]`, previous actions and rewards `[N]`, state (h, c) `[N, H]`
    /// → (Q `[N, 7]`, h′, c′). BatchNorm in `mode` (train while acting, spec
    /// §3.1); in train mode the batch statistics stay on the tape for
    /// [`AgentNet::fold_bn`].
    #[track_caller]
    pub fn act(
        &self,
        tape: &mut Tape,
        params: &Params,
        inputs: ActInputs<'_>,
        state: (&Tensor, &Tensor),
        mode: Mode,
    ) -> (Tensor, Tensor, Tensor) {
        let ActInputs {
            obs,
            goal_enc,
            prev_actions,
            prev_rewards,
        } = inputs;
        tape.clear();
        let n = prev_actions.len();
        let shape = self.obs_shape(n);
        assert_eq!(
            obs.shape(),
            &shape,
            "AgentNet::act: observations {:?} for {n} actors of {:?}",
            obs.shape(),
            &shape[1..]
        );
        let o = tape.input(Arc::clone(obs));
        let e = tape.input(goal_enc.clone());
        let h0 = tape.input(state.0.clone());
        let c0 = tape.input(state.1.clone());
        let inp = StepInputs {
            steps: 1,
            batch: n,
            prev_actions: prev_actions.to_vec(),
            prev_rewards: prev_rewards.to_vec(),
            reset: vec![false; n],
        };
        let u = self.unroll(tape, params, &inp, o, e, h0, c0, mode);
        (
            tape.value(u.q).clone(),
            tape.value(u.h).clone(),
            tape.value(u.c).clone(),
        )
    }

    /// Fold every train-mode batch statistic recorded on `tape` into `params`'
    /// running buffers, in recording order (as PyTorch updates them).
    pub fn fold_bn(params: &mut Params, tape: &Tape) {
        nn::fold_bn_updates(params, &tape.bn_updates, nn::BN_MOMENTUM);
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use autodiff::gradcheck::{check_directional, CheckOptions};
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    /// A tiny net: 3 input planes of 16×16 → encoder map 2×2.
    pub(crate) fn tiny_cfg() -> NetConfig {
        NetConfig {
            goal_embed: 4,
            goal_hidden: 6,
            goal_out: 5,
            encoder_channels: [3, 3, 4],
            film_channels: 4,
            film_blocks: 2,
            mlp: vec![6, 5],
            action_embed: 3,
            lstm_hidden: 6,
        }
    }

    #[test]
    fn coord_maps_follow_the_spec() {
        let m = coord_maps(7);
        let d = m.data();
        let at = |k: usize, i: usize, j: usize| d[k * 49 + i * 7 + j];
        // x varies along rows, y along columns with the sign flipped.
        assert!((at(0, 0, 3) - (0.5 / 7.0 * 2.0 - 1.0)).abs() < 1e-6);
        assert!((at(1, 3, 0) - -(0.5 / 7.0 * 2.0 - 1.0)).abs() < 1e-6);
        assert_eq!(at(0, 3, 3), 0.0);
        let rho =
            ((at(0, 0, 0).powi(2) + at(1, 0, 0).powi(2)).sqrt()) / (2.0f32 * 3.5 * 3.5).sqrt();
        assert!((at(2, 0, 0) - rho).abs() < 1e-6);
        assert!((at(3, 0, 0) - at(1, 0, 0).atan2(at(0, 0, 0)) / std::f32::consts::PI).abs() < 1e-6);
    }

    #[test]
    fn distinct_goals_are_in_first_appearance_order() {
        let (a, b) = ([1u8; GOAL_LEN], [2u8; GOAL_LEN]);
        let (list, idx) = distinct_goals(&[b, a, b, b, a]);
        assert_eq!(list, vec![b, a]);
        assert_eq!(idx, vec![0, 1, 0, 0, 1]);
    }

    #[test]
    fn paper_shapes() {
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let mut p = Params::new();
        let net = AgentNet::new(&NetConfig::default(), 12, 56, &mut p, "r2d2", &mut rng);
        assert_eq!(net.feat_side, 7);
        assert_eq!(net.mlp.cfg.in_features, 3136);
        assert_eq!(net.core.cfg.input_size, 321);
        assert_eq!(net.head.cfg.in_features, 1032);
        assert_eq!(p.get(net.goal_embed.weight).shape(), &[65, 256]);
        let mut t = Tape::no_grad();
        let g = net.encode_goals(&mut t, &p, &[[3u8; GOAL_LEN], [0u8; GOAL_LEN]]);
        assert_eq!(t.shape(g), &[2, 256]);
        let n = 2;
        let obs: Vec<f32> = (0..n * net.obs_len())
            .map(|i| (i % 255) as f32 / 255.0)
            .collect();
        let obs = Arc::new(Tensor::from_vec(&net.obs_shape(n), obs));
        let e = t.value(g).clone();
        let h = Tensor::zeros(&[n, 1024]);
        let inputs = ActInputs {
            obs: &obs,
            goal_enc: &e,
            prev_actions: &[0, 3],
            prev_rewards: &[0.0, 1.0],
        };
        let (q, h2, c2) = net.act(&mut t, &p, inputs, (&h, &h), Mode::Train);
        assert_eq!(q.shape(), &[2, 7]);
        assert_eq!(h2.shape(), &[2, 1024]);
        assert_eq!(c2.shape(), &[2, 1024]);
        assert!(q.data().iter().all(|v| v.is_finite()));
        // Encoder 3 BN + 2 per FiLM block + 3 MLP BNs recorded their stats.
        assert_eq!(t.bn_updates.len(), 3 + 4 + 3);
    }

    /// T = 3 steps of B = 2 sequences with a reset: unrolling step by step
    /// with `act` (zeroing the state by hand) gives the same Q in eval mode.
    #[test]
    fn unroll_matches_stepping_with_resets() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut p = Params::new();
        let net = AgentNet::new(&tiny_cfg(), 3, 16, &mut p, "r2d2", &mut rng);
        let (t_len, b) = (3, 2);
        let rows = t_len * b;
        let obs = Tensor::uniform(&[rows, 3, 16, 16], 0.0, 1.0, &mut rng);
        let e = Tensor::uniform(&[rows, 5], -1.0, 1.0, &mut rng);
        let h0 = Tensor::uniform(&[b, 6], -0.5, 0.5, &mut rng);
        let c0 = Tensor::uniform(&[b, 6], -0.5, 0.5, &mut rng);
        let inp = StepInputs {
            steps: t_len,
            batch: b,
            prev_actions: vec![0, 1, 2, 3, 4, 5],
            prev_rewards: vec![0.0, 0.5, -1.0, 0.0, 1.0, 0.0],
            reset: vec![false, false, false, true, false, false],
        };
        let mut t = Tape::no_grad();
        let vs = [obs.clone(), e.clone(), h0.clone(), c0.clone()].map(|x| t.input(x));
        let u = net.unroll(&mut t, &p, &inp, vs[0], vs[1], vs[2], vs[3], Mode::Eval);
        let q_all = t.value(u.q).clone();
        let (mut h, mut c) = (h0, c0);
        let ol = 3 * 16 * 16;
        let mut t2 = Tape::no_grad();
        for s in 0..t_len {
            if s == 1 {
                // Sequence 1 resets before step 1.
                h.data_mut()[6..].fill(0.0);
                c.data_mut()[6..].fill(0.0);
            }
            let r = s * b..(s + 1) * b;
            let eo = Tensor::from_vec(&[b, 5], e.data()[r.start * 5..r.end * 5].to_vec());
            let o = Tensor::from_vec(
                &net.obs_shape(b),
                obs.data()[r.start * ol..r.end * ol].to_vec(),
            );
            let inputs = ActInputs {
                obs: &Arc::new(o),
                goal_enc: &eo,
                prev_actions: &inp.prev_actions[r.clone()],
                prev_rewards: &inp.prev_rewards[r.clone()],
            };
            let (q, h2, c2) = net.act(&mut t2, &p, inputs, (&h, &c), Mode::Eval);
            for (a, bq) in q.data().iter().zip(&q_all.data()[r.start * 7..r.end * 7]) {
                assert!((a - bq).abs() < 1e-5, "step {s}: {a} vs {bq}");
            }
            h = h2;
            c = c2;
        }
        assert!(t
            .value(u.h)
            .data()
            .iter()
            .zip(h.data())
            .all(|(a, b)| (a - b).abs() < 1e-5));
    }

    /// Directional derivatives, one direction per parameter tensor and per
    /// input (so a wrong gradient of a bias or a BatchNorm β is not diluted
    /// by the convolutions), through goal encoder, FiLM, MLP, the LSTM
    /// unroll with a reset, and the head, with BatchNorm in `mode`; every
    /// trainable parameter must get a gradient.
    fn agent_net_check(mode: Mode, seed: u64, eps: f32) -> autodiff::gradcheck::CheckReport {
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let mut p = Params::new();
        let net = AgentNet::new(&tiny_cfg(), 3, 16, &mut p, "r2d2", &mut rng);
        let (t_len, b) = (3, 2);
        let rows = t_len * b;
        let inputs = [
            Tensor::uniform(&[rows, 3, 16, 16], 0.0, 1.0, &mut rng),
            Tensor::uniform(&[b, 6], -0.5, 0.5, &mut rng),
            Tensor::uniform(&[b, 6], -0.5, 0.5, &mut rng),
        ];
        let goals = [
            [1u8, 2, 3, 0, 0, 0, 0, 0, 0, 0],
            [4u8, 5, 0, 0, 0, 0, 0, 0, 0, 0],
        ];
        let goal_of_row = [0usize, 1, 0, 1, 1, 1];
        let inp = StepInputs {
            steps: t_len,
            batch: b,
            prev_actions: vec![0, 1, 2, 3, 4, 5],
            prev_rewards: vec![0.0, 0.5, -1.0, 0.0, 1.0, 0.0],
            reset: vec![false, false, false, true, false, false],
        };
        let f = |tape: &mut Tape, p: &Params, v: &[Var]| {
            let g = net.encode_goals(tape, p, &goals);
            let e = tape.index_select(g, 0, &goal_of_row);
            let u = net.unroll(tape, p, &inp, v[0], e, v[1], v[2], mode);
            let q = tape.reshape(u.q, &[rows * 7]);
            let c = tape.reshape(u.c, &[b * 6]);
            tape.concat(&[q, c], 0)
        };
        // Tolerance 0.2: the ReLUs of encoder and FiLM blocks put kinks
        // inside every tensor's directional step (measured at eps 1e-3:
        // 8.9e-2 in eval mode on encoder.conv0.weight, 1.2e-1 in train mode
        // on film.1.conv1.weight; no smaller or larger step does better).
        // What this check adds over the op checks is the wiring: a tensor
        // with no gradient, a non-finite one, or one off by a factor fails.
        let opts = CheckOptions {
            seed,
            eps,
            tol: 0.2,
            ..CheckOptions::default()
        };
        let rep = check_directional(&p, &inputs, f, &opts);
        // Every input and every trainable tensor is compared (or missing,
        // which fails in assert_ok with the names).
        assert_eq!(
            rep.per_tensor.len() + rep.missing.len(),
            inputs.len() + p.trainable_ids().count(),
            "{rep:?}"
        );
        rep
    }

    #[test]
    fn agent_net_directional_gradcheck() {
        for seed in [1u64, 2] {
            agent_net_check(Mode::Eval, seed, 1e-3)
                .assert_ok(&format!("AgentNet unroll T3 B2 eval seed {seed}"));
        }
    }

    /// BatchNorm in train mode, as the learner runs it (statistics of the
    /// 6 rows of the batch).
    #[test]
    fn agent_net_directional_gradcheck_train_mode() {
        for seed in [1u64, 2] {
            agent_net_check(Mode::Train, seed, 1e-3)
                .assert_ok(&format!("AgentNet unroll T3 B2 train seed {seed}"));
        }
    }
}
