//! One convolution path against the one it replaces, alternated so that a
//! noisy host slows both alike: Winograd F(2×2, 3×3) against im2col for
//! FiLM's 3×3/1 convolutions, or the direct 3×3/2 forward against im2col
//! for the encoder's. The kernel policy is one per process, so the two
//! sides are two child processes of this one (`ETHER_KERNELS` set to the
//! policy of `ETHER_KERNELS`, default `auto`, with the path on and off),
//! each building the work once and timing a round when asked. The work is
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
use ether::r2d2::network::{ActInputs, AgentNet, N_ACTIONS};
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

/// Set in the children, whose stdin asks for rounds.
const CHILD: &str = "CONV_AB_CHILD";

fn main() {
    let path = word(1, "winograd", &["winograd", "direct"]);
    let work = word(2, "act", &["act", "fwd", "fwd_bwd"]);
    let (n, pairs, reps) = (arg(3, 32).max(2), arg(4, 30).max(1), arg(5, 5).max(1));
    if std::env::var_os(CHILD).is_some() {
        return child(&work, n, reps);
    }
    let base = std::env::var("ETHER_KERNELS").unwrap_or_else(|_| "auto".into());
    let base = tensor::KernelPolicy::parse(&base).unwrap_or_else(|e| {
        eprintln!("ETHER_KERNELS: {e}");
        std::process::exit(2)
    });
    // k = 0: the path off (im2col), k = 1: on.
    let mut sides: Vec<_> = [false, true]
        .into_iter()
        .map(|on| {
            let mut p = base.clone();
            match path.as_str() {
                "winograd" => p.kernels.winograd = on,
                _ => p.kernels.direct = on,
            }
            let mut c = std::process::Command::new(std::env::current_exe().expect("own path"))
                .args(std::env::args().skip(1))
                .env(CHILD, "1")
                .env("ETHER_KERNELS", p.spec())
                .stdin(std::process::Stdio::piped())
                .stdout(std::process::Stdio::piped())
                .spawn()
                .expect("a child process");
            let out = std::io::BufReader::new(c.stdout.take().expect("piped"));
            (c, out)
        })
        .collect();
    let mut round = |k: usize| -> f64 {
        use std::io::{BufRead, Write};
        let (c, out) = &mut sides[k];
        let stdin = c.stdin.as_mut().expect("piped");
        stdin
            .write_all(b"\n")
            .and_then(|()| stdin.flush())
            .expect("child alive");
        let mut line = String::new();
        out.read_line(&mut line).expect("child answers");
        line.trim()
            .parse()
            .unwrap_or_else(|_| panic!("child said {line:?}"))
    };
    let mut ms = [Vec::new(), Vec::new()];
    let warm = 2;
    for it in 0..pairs + warm {
        for k in [it % 2, 1 - it % 2] {
            let t = round(k);
            if it >= warm {
                ms[k].push(t);
            }
        }
    }
    for (mut c, _) in sides {
        drop(c.stdin.take());
        c.wait().expect("child exits");
    }
    let ratio = median(ms[1].iter().zip(&ms[0]).map(|(on, off)| on / off).collect());
    let (off, on) = (median(ms[0].clone()), median(ms[1].clone()));
    println!(
        "{work}, N = {n}, {pairs} pairs of {reps}: im2col {off:.2} ms, {path} {on:.2} ms (medians), median {path}/im2col {ratio:.3}"
    );
}

/// One side: the policy of `ETHER_KERNELS`, the work built once, then per
/// line of stdin `reps` runs and their mean in ms on stdout.
fn child(work: &str, n: usize, reps: usize) {
    common::set_kernels();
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
            let inputs = ActInputs {
                obs: &obs,
                goal_enc: &e,
                prev_actions: &prev_a,
                prev_rewards: &prev_r,
            };
            let (q, _, _) = net.act(&mut tape, p, inputs, (&h, &c), Mode::Train);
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
    use std::io::{BufRead, Write};
    for line in std::io::stdin().lock().lines() {
        if line.is_err() {
            break;
        }
        let t0 = Instant::now();
        for _ in 0..reps {
            run();
        }
        let ms = t0.elapsed().as_secs_f64() * 1e3 / reps as f64;
        let mut out = std::io::stdout().lock();
        writeln!(out, "{ms}")
            .and_then(|()| out.flush())
            .expect("parent listens");
    }
}
