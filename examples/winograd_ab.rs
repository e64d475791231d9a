//! FiLM's 3×3 convolutions as Winograd F(2×2, 3×3) against im2col, in one
//! acting step of the paper's network ([`AgentNet::act`], BN in train mode),
//! alternating the two paths in one process ([`tensor::winograd::set_enabled`])
//! so that a noisy host slows both alike. Prints the medians and the median
//! of the pairwise ratios.
//!
//! ```sh
//! cargo run --release --example winograd_ab -- [ACTORS] [PAIRS] [STEPS]
//! ```
//! Defaults: 32 actors, 30 pairs of 5 steps each.

mod common;

use autodiff::{Params, Tape, Tensor};
use common::{arg, median};
use ether::config::Config;
use ether::r2d2::network::{AgentNet, N_ACTIONS};
use nn::Mode;
use rand::{Rng, SeedableRng};
use std::time::Instant;

fn main() {
    ether::alloc::keep_freed_memory();
    let (n, pairs, steps) = (arg(1, 32).max(1), arg(2, 30).max(1), arg(3, 5).max(1));
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/configs/r2d2.toml");
    let cfg = Config::load(Some(std::path::Path::new(path)), &[]).expect("configs/r2d2.toml loads");
    let s = cfg.env.obs_size;
    let channels = 12;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let mut p = Params::new();
    let net = AgentNet::new(&cfg.net, channels, s, &mut p, "r2d2", &mut rng);
    let obs = std::sync::Arc::new(Tensor::uniform(&net.obs_shape(n), 0.0, 1.0, &mut rng));
    let e = Tensor::normal(&[n, cfg.net.goal_out], 0.0, 1.0, &mut rng);
    let prev_a: Vec<usize> = (0..n).map(|_| rng.random_range(0..N_ACTIONS)).collect();
    let prev_r = vec![0.0f32; n];
    let h = Tensor::zeros(&[n, cfg.net.lstm_hidden]);
    let c = Tensor::zeros(&[n, cfg.net.lstm_hidden]);
    let mut tape = Tape::no_grad();
    // k = 0: im2col, k = 1: Winograd.
    let mut ms = [Vec::new(), Vec::new()];
    let warm = 2;
    for it in 0..pairs + warm {
        for k in [it % 2, 1 - it % 2] {
            tensor::winograd::set_enabled(k == 1);
            let t0 = Instant::now();
            for _ in 0..steps {
                let (q, _, _) = net.act(
                    &mut tape,
                    &p,
                    &obs,
                    &e,
                    &prev_a,
                    &prev_r,
                    (&h, &c),
                    Mode::Train,
                );
                std::hint::black_box(q);
                tape.clear();
            }
            if it >= warm {
                ms[k].push(t0.elapsed().as_secs_f64() * 1e3 / steps as f64);
            }
        }
    }
    let ratio = median(ms[1].iter().zip(&ms[0]).map(|(w, i)| w / i).collect());
    let (i, w) = (median(ms[0].clone()), median(ms[1].clone()));
    println!(
        "acting step, {n} actors, {pairs} pairs of {steps} steps: im2col {i:.2} ms, Winograd {w:.2} ms (medians), median Winograd/im2col {ratio:.3}"
    );
}
