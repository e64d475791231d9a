//! One convolution path against the one it replaces, alternated in one
//! process so that a noisy host slows both alike: Winograd F(2×2, 3×3)
//! against im2col for FiLM's 3×3/1 convolutions
//! ([`tensor::winograd::set_enabled`]), or the direct 3×3/2 forward against
//! im2col for the encoder's ([`tensor::direct::set_enabled`]). The work is
//! one acting step of the paper's network ([`AgentNet::act`], BN in train
//! mode) or the shared encoder alone (forward, no-grad tape; or forward +
//! backward). Prints the medians and the median of the pairwise ratios.
//!
//! ```sh
//! cargo run --release --example conv_ab -- [winograd|direct] [act|fwd|fwd_bwd] [N] [PAIRS] [REPS]
//! ```
//! Defaults: `winograd act 32 30 5` (N actors or frames, PAIRS pairs of REPS
//! repetitions each).

mod common;

use autodiff::{Params, Tape, Tensor};
use common::{arg, median};
use ether::config::Config;
use ether::nets::Encoder;
use ether::r2d2::network::{AgentNet, N_ACTIONS};
use nn::Mode;
use rand::{Rng, SeedableRng};
use std::sync::Arc;
use std::time::Instant;

fn word(i: usize, default: &str, allowed: &[&str]) -> String {
    let w = std::env::args().nth(i).unwrap_or_else(|| default.into());
    if !allowed.contains(&w.as_str()) {
        eprintln!("argument {i} ({w:?}) is none of {allowed:?}");
        std::process::exit(2)
    }
    w
}

fn main() {
    ether::alloc::keep_freed_memory();
    let path = word(1, "winograd", &["winograd", "direct"]);
    let work = word(2, "act", &["act", "fwd", "fwd_bwd"]);
    let (n, pairs, reps) = (arg(3, 32).max(2), arg(4, 30).max(1), arg(5, 5).max(1));
    let set = |on: bool| match path.as_str() {
        "winograd" => tensor::winograd::set_enabled(on),
        _ => tensor::direct::set_enabled(on),
    };
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let mut p = Params::new();
    let mut run: Box<dyn FnMut()> = if work == "act" {
        let cfg_path = concat!(env!("CARGO_MANIFEST_DIR"), "/configs/r2d2.toml");
        let cfg = Config::load(Some(std::path::Path::new(cfg_path)), &[])
            .expect("configs/r2d2.toml loads");
        let net = AgentNet::new(&cfg.net, 12, cfg.env.obs_size, &mut p, "r2d2", &mut rng);
        let obs = Arc::new(Tensor::uniform(&net.obs_shape(n), 0.0, 1.0, &mut rng));
        let e = Tensor::normal(&[n, cfg.net.goal_out], 0.0, 1.0, &mut rng);
        let prev_a: Vec<usize> = (0..n).map(|_| rng.random_range(0..N_ACTIONS)).collect();
        let prev_r = vec![0.0f32; n];
        let h = Tensor::zeros(&[n, cfg.net.lstm_hidden]);
        let c = Tensor::zeros(&[n, cfg.net.lstm_hidden]);
        let mut tape = Tape::no_grad();
        let p = &p;
        Box::new(move || {
            let (q, _, _) = net.act(
                &mut tape,
                p,
                &obs,
                &e,
                &prev_a,
                &prev_r,
                (&h, &c),
                Mode::Train,
            );
            std::hint::black_box(q);
            tape.clear();
        })
    } else {
        let backward = work == "fwd_bwd";
        let enc = Encoder::new(12, [32, 32, 64], &mut p, "enc", &mut rng);
        let x = Arc::new(Tensor::uniform(&[n, 12, 56, 56], 0.0, 1.0, &mut rng));
        let gy = Tensor::normal(&[n, 64, 7, 7], 0.0, 1.0, &mut rng);
        let mut t = if backward {
            Tape::new()
        } else {
            Tape::no_grad()
        };
        let p = &p;
        Box::new(move || {
            t.clear();
            let xv = t.input(x.clone());
            let y = enc.forward(&mut t, p, xv, Mode::Train);
            if backward {
                let mut seed = t.alloc(gy.shape());
                seed.data_mut().copy_from_slice(gy.data());
                let g = t.backward_with(y, seed);
                t.recycle(g);
            }
            std::hint::black_box(&t);
        })
    };
    // k = 0: the path off (im2col), k = 1: on.
    let mut ms = [Vec::new(), Vec::new()];
    let warm = 2;
    for it in 0..pairs + warm {
        for k in [it % 2, 1 - it % 2] {
            set(k == 1);
            let t0 = Instant::now();
            for _ in 0..reps {
                run();
            }
            if it >= warm {
                ms[k].push(t0.elapsed().as_secs_f64() * 1e3 / reps as f64);
            }
        }
    }
    let ratio = median(ms[1].iter().zip(&ms[0]).map(|(on, off)| on / off).collect());
    let (off, on) = (median(ms[0].clone()), median(ms[1].clone()));
    println!(
        "{work}, N = {n}, {pairs} pairs of {reps}: im2col {off:.2} ms, {path} {on:.2} ms (medians), median {path}/im2col {ratio:.3}"
    );
}
