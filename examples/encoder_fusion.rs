//! The encoder with its BN + ReLU folded into the next convolution
//! (`Encoder::forward`) against the layer-by-layer ops
//! (`Encoder::forward_unfused`), alternating the two in one process so that
//! a noisy host slows both alike. Prints the medians and the median of the
//! pairwise ratios.
//!
//! ```sh
//! cargo run --release --example encoder_fusion -- [FRAMES] [PAIRS] [fwd]
//! ```
//! Defaults: 1280 frames, 20 pairs, forward + backward (`fwd`: forward only,
//! no-grad tape).

mod common;

use autodiff::{Params, Tape, Tensor};
use common::{arg, median};
use ether::nets::Encoder;
use nn::Mode;
use rand::SeedableRng;
use std::sync::Arc;
use std::time::Instant;

fn main() {
    common::set_kernels();
    let (b, pairs) = (arg(1, 1280).max(2), arg(2, 20).max(1));
    let backward = std::env::args().nth(3).as_deref() != Some("fwd");
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let mut p = Params::new();
    let enc = Encoder::new(12, [32, 32, 64], &mut p, "enc", &mut rng);
    let x = Arc::new(Tensor::uniform(&[b, 12, 56, 56], 0.0, 1.0, &mut rng));
    let gy = Tensor::normal(&[b, 64, 7, 7], 0.0, 1.0, &mut rng);
    let tape = || {
        if backward {
            Tape::new()
        } else {
            Tape::no_grad()
        }
    };
    let mut tapes = [tape(), tape()];
    let mut ms = [Vec::new(), Vec::new()];
    let warm = 3;
    for it in 0..pairs + warm {
        // Alternate which of the two goes first.
        for k in [it % 2, 1 - it % 2] {
            let t = &mut tapes[k];
            let t0 = Instant::now();
            t.clear();
            let xv = t.input(x.clone());
            let y = if k == 0 {
                enc.forward(t, &p, xv, Mode::Train)
            } else {
                enc.forward_unfused(t, &p, xv, Mode::Train)
            };
            if backward {
                let mut seed = t.alloc(gy.shape());
                seed.data_mut().copy_from_slice(gy.data());
                let g = t.backward_with(y, seed);
                t.recycle(g);
            }
            if it >= warm {
                ms[k].push(t0.elapsed().as_secs_f64() * 1e3);
            }
        }
    }
    let ratio = median(ms[0].iter().zip(&ms[1]).map(|(f, u)| f / u).collect());
    let (f, u) = (median(ms[0].clone()), median(ms[1].clone()));
    println!(
        "{b} frames, {}, {pairs} pairs: fused {f:.2} ms, unfused {u:.2} ms (medians), median fused/unfused {ratio:.3}",
        if backward { "forward + backward" } else { "forward" }
    );
}
