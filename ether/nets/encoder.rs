//! The shared observation encoder `E` (spec §4.1), used by the RL agent and,
//! in ETHER, by the speaker through the same instance:
//! 3 × {conv 3×3, stride 2, pad 1, no bias → BN2d → ReLU}, channels 32, 32, 64,
//! `[B, 12, 56, 56] → [B, 64, 7, 7]` (`[B, 64, 8, 8]` for 64×64 input).

use autodiff::{Params, Tape, Var};
use nn::{BatchNorm, BatchNormConfig, Conv2d, Conv2dConfig, Init, Mode};
use rand::Rng;

/// The encoder's layers (parameter names `<prefix>.conv{i}.weight`, `<prefix>.bn{i}.*`).
#[derive(Clone, Debug)]
pub struct Encoder {
    pub convs: Vec<Conv2d>,
    pub bns: Vec<BatchNorm>,
    pub out_channels: usize,
}

impl Encoder {
    /// `in_channels` input planes (12 = 4 stacked RGB frames), `channels` per conv.
    pub fn new<R: Rng + ?Sized>(
        in_channels: usize,
        channels: [usize; 3],
        params: &mut Params,
        prefix: &str,
        rng: &mut R,
    ) -> Self {
        let mut convs = Vec::new();
        let mut bns = Vec::new();
        let mut cin = in_channels;
        for (i, &c) in channels.iter().enumerate() {
            let cfg = Conv2dConfig::new(cin, c, 3)
                .stride(2)
                .padding(1)
                .no_bias()
                .with_init(Init::kaiming_relu());
            convs.push(Conv2d::new(&cfg, params, &format!("{prefix}.conv{i}"), rng));
            bns.push(BatchNorm::new(
                &BatchNormConfig::new(c),
                params,
                &format!("{prefix}.bn{i}"),
            ));
            cin = c;
        }
        Self {
            convs,
            bns,
            out_channels: cin,
        }
    }

    /// Side of the output map for an input of side `n` (56 → 7, 64 → 8).
    pub fn out_side(&self, n: usize) -> usize {
        self.convs.iter().fold(n, |s, c| c.cfg.out_size(s))
    }

    /// x `[B, C, H, W]` → `[B, 64, H/8, W/8]`. In train mode each BN records its
    /// batch statistics on the tape; fold them with [`Encoder::fold_bn`].
    ///
    /// Each BN + ReLU but the last runs inside the next convolution
    /// (`nn::conv_bn_relu_stack`), so those activations are never stored;
    /// the values are those of the layer-by-layer [`Encoder::forward_unfused`].
    pub fn forward(&self, tape: &mut Tape, params: &Params, x: Var, mode: Mode) -> Var {
        nn::conv_bn_relu_stack(tape, params, &self.convs, &self.bns, x, mode)
    }

    /// [`Encoder::forward`] one op per layer (conv, then BN + ReLU), for
    /// comparison.
    pub fn forward_unfused(&self, tape: &mut Tape, params: &Params, x: Var, mode: Mode) -> Var {
        let mut h = x;
        for (conv, bn) in self.convs.iter().zip(&self.bns) {
            let c = conv.forward(tape, params, h);
            h = bn.forward_relu(tape, params, c, mode);
        }
        h
    }

    /// Fold the batch statistics recorded on `tape` into the running buffers.
    pub fn fold_bn(&self, params: &mut Params, tape: &Tape) {
        for bn in &self.bns {
            bn.fold(params, tape);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use autodiff::Tensor;
    use rand::SeedableRng;

    #[test]
    fn shapes_and_names_follow_the_spec() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let mut p = Params::new();
        let e = Encoder::new(12, [32, 32, 64], &mut p, "enc", &mut rng);
        assert_eq!(e.out_side(56), 7);
        assert_eq!(e.out_side(64), 8);
        assert!(p.id("enc.conv0.weight").is_some());
        assert!(p.id("enc.bn2.running_var").is_some());
        let mut t = Tape::no_grad();
        let x = t.input(Tensor::uniform(&[2, 12, 56, 56], 0.0, 1.0, &mut rng));
        let y = e.forward(&mut t, &p, x, Mode::Train);
        assert_eq!(t.shape(y), &[2, 64, 7, 7]);
        assert!(t.value(y).data().iter().all(|&v| v >= 0.0));
        let before = p.get(p.id("enc.bn0.running_mean").unwrap()).clone();
        e.fold_bn(&mut p, &t);
        assert_ne!(&before, p.get(p.id("enc.bn0.running_mean").unwrap()));
    }

    /// The fused forward gives the layer-by-layer values, gradients and batch
    /// statistics, in train and eval mode.
    #[test]
    fn fused_forward_matches_the_unfused_one() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let mut p = Params::new();
        let e = Encoder::new(6, [4, 5, 3], &mut p, "enc", &mut rng);
        let x = Tensor::uniform(&[3, 6, 16, 16], 0.0, 1.0, &mut rng);
        let seed = Tensor::uniform(&[3, 3, 2, 2], -1.0, 1.0, &mut rng);
        for mode in [Mode::Train, Mode::Eval] {
            let run = |fused: bool| {
                let mut t = Tape::new();
                let xv = t.input(x.clone());
                let y = if fused {
                    e.forward(&mut t, &p, xv, mode)
                } else {
                    e.forward_unfused(&mut t, &p, xv, mode)
                };
                let stats: Vec<_> = t.bn_updates.iter().map(|u| u.batch_mean.clone()).collect();
                let out = t.value(y).clone();
                let g = t.backward_with(y, seed.clone());
                let grads: Vec<Tensor> = g.params.into_values().collect();
                (out, grads, stats)
            };
            assert!(run(true) == run(false), "fused encoder differs ({mode:?})");
        }
    }
}
