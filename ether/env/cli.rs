//! The `ether env ...` subcommands: `replay` checks a fixture directory,
//! `show` draws one episode as a GIF or a PNG grid, `baseline` measures a
//! fixed policy's success, wrong-pickup and timeout ratios, `bench` measures
//! the vectorised env's steps per second.
//!
//! `main.rs` holds the top-level command enum and routes `ether env` here;
//! to add an env subcommand, add a variant to [`EnvCmd`] and a function
//! called from [`run`].

use super::expert::Expert;
use super::fixtures::FixtureSet;
use super::level::PickupDist;
use super::render::TileAtlas;
use super::vec_env::{stream_seed, VecEnv};
use super::world::Action;
use super::wrappers::{Outcome, PaperConfig, PaperEnv, Shared};
use anyhow::{bail, Context, Result};
use clap::{Subcommand, ValueEnum};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Who acts in `ether env show` and `ether env baseline`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Policy {
    /// The privileged BFS expert.
    Expert,
    /// Uniformly random actions.
    Random,
}

impl Policy {
    /// The next action: the expert's plan, or a uniform draw from `rng`.
    fn act(self, expert: &mut Expert, rng: &mut ChaCha8Rng, level: &PickupDist) -> Action {
        match self {
            Policy::Expert => expert.act(level),
            Policy::Random => Action::from_id(rng.random_range(0..Action::COUNT)).expect("id < 7"),
        }
    }
}

/// Subcommands of `ether env`.
#[derive(Debug, Subcommand)]
pub enum EnvCmd {
    /// Replay every fixture episode and compare with what was recorded.
    Replay {
        /// Fixture directory (holds meta.json, episodes.jsonl, rgb.bin, tiles.*).
        #[arg(long)]
        fixtures: PathBuf,
    },
    /// Play one generated episode (paper wrappers) and write its frames:
    /// full room on the left, the agent's 7x7 view on the right.
    Show {
        /// Seed of the generated layout (and of the random policy).
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Who acts.
        #[arg(long, value_enum, default_value_t = Policy::Expert)]
        policy: Policy,
        /// Output file: .gif (animation) or .png (grid of frames).
        #[arg(long)]
        out: PathBuf,
        /// Tile size of the pictures in pixels.
        #[arg(long, default_value_t = 32)]
        tile_size: usize,
    },
    /// Success, wrong-pickup and timeout ratios of a fixed policy over fresh
    /// episodes with the paper's wrappers (one pickup, 40-step limit): the
    /// floor (random) and ceiling (expert) for a trained agent's ratios.
    Baseline {
        /// Who acts.
        #[arg(long, value_enum, default_value_t = Policy::Random)]
        policy: Policy,
        /// Number of episodes.
        #[arg(long, default_value_t = 10_000)]
        episodes: usize,
        /// Seed of the generated layouts (and of the random policy).
        #[arg(long, default_value_t = 0)]
        seed: u64,
    },
    /// Steps per second of the vectorised env (RGB frames, frame stack,
    /// one-pickup and 40-step wrappers), on 1 and 2 threads.
    Bench {
        /// Number of envs stepped together.
        #[arg(long, default_value_t = 32)]
        envs: usize,
        /// Env steps per measurement (summed over envs).
        #[arg(long, default_value_t = 2_000_000)]
        steps: usize,
        /// Thread counts to measure.
        #[arg(long, value_delimiter = ',', default_values_t = vec![1, 2])]
        threads: Vec<usize>,
    },
}

/// Runs one `ether env` subcommand.
///
/// # Errors
/// Unreadable or malformed input, or (replay) any failing case.
pub fn run(cmd: EnvCmd) -> Result<()> {
    match cmd {
        EnvCmd::Replay { fixtures } => replay(&fixtures),
        EnvCmd::Show {
            seed,
            policy,
            out,
            tile_size,
        } => show(seed, policy, &out, tile_size),
        EnvCmd::Baseline {
            policy,
            episodes,
            seed,
        } => {
            let b = baseline(policy, episodes, seed)?;
            print!("{}", b.report());
            Ok(())
        }
        EnvCmd::Bench {
            envs,
            steps,
            threads,
        } => bench(envs, steps, &threads),
    }
}

fn replay(dir: &std::path::Path) -> Result<()> {
    let set = FixtureSet::load(dir)?;
    let rep = set.replay();
    for (case, diffs) in &rep.failures {
        println!("FAIL {case}");
        for d in diffs {
            println!("    {d}");
        }
    }
    println!(
        "episodes: {} passed, {} failed ({} steps, {} RGB images at tile size {}, full frames at {})",
        rep.episodes_passed,
        rep.episodes_failed,
        rep.steps,
        rep.images,
        set.rgb_tile_size,
        set.full_frame_tile_size
    );
    println!(
        "tiles: {} passed, {} failed",
        rep.tiles_passed, rep.tiles_failed
    );
    println!("{} passed, {} failed", rep.passed(), rep.failed());
    if rep.failed() > 0 {
        bail!("{} fixture cases failed", rep.failed());
    }
    Ok(())
}

fn show(seed: u64, policy: Policy, out: &Path, tile_size: usize) -> Result<()> {
    let ext = out
        .extension()
        .and_then(|e| e.to_str())
        .unwrap_or("")
        .to_ascii_lowercase();
    if ext != "gif" && ext != "png" {
        bail!("--out {}: the file must end in .gif or .png", out.display());
    }
    if !(1..=64).contains(&tile_size) {
        bail!("--tile-size {tile_size}: use 1..=64");
    }
    let shared = Shared::new(PaperConfig::default());
    let mut env = PaperEnv::new(
        shared,
        ChaCha8Rng::seed_from_u64(stream_seed(seed, "show", 0)),
    );
    let mut actions = ChaCha8Rng::seed_from_u64(stream_seed(seed, "show-policy", 0));
    let mut expert = Expert::new();
    let atlas = TileAtlas::new(tile_size);
    let mut frames = vec![picture(&env, &atlas)];
    println!("mission: {}", env.level().mission.text);
    let outcome = loop {
        let a = policy.act(&mut expert, &mut actions, env.level());
        let t = env.step(a);
        frames.push(picture(&env, &atlas));
        println!("step {:2}: {:?} -> reward {}", t.episode_step, a, t.reward);
        if let Some(o) = t.outcome {
            break (o, t);
        }
    };
    let (o, t) = outcome;
    let picked = t.picked.map_or("nothing".to_string(), |p| {
        format!("{} {}", p.color.name(), p.kind.name())
    });
    println!(
        "outcome: {o:?} after {} steps (reward {}, picked {picked})",
        t.episode_step, t.reward
    );
    let (w, h) = (2 * atlas.view_px() + GAP, atlas.view_px());
    if ext == "gif" {
        write_gif(out, &frames, w, h)?;
    } else {
        write_png_grid(out, &frames, w, h)?;
    }
    println!("wrote {} frames to {}", frames.len(), out.display());
    Ok(())
}

/// Outcome counts of one policy over fresh episodes ([`baseline`]).
#[derive(Clone, Debug, PartialEq)]
pub struct Baseline {
    /// Who acted.
    pub policy: Policy,
    /// The seed the episodes (and random actions) came from.
    pub seed: u64,
    /// Rows: type only, colour only, colour and type (the mission's
    /// description). Columns: success, wrong pickup, timeout.
    pub counts: [[usize; 3]; 3],
    /// Steps summed over all episodes.
    pub steps: u64,
    /// The wrappers' step limit and one-pickup rule the episodes ran under.
    pub time_limit: Option<u32>,
    pub one_pickup: bool,
}

/// Row names of [`Baseline::counts`].
const BY_DESCRIPTION: [&str; 3] = ["type only", "colour only", "colour and type"];

impl Baseline {
    /// Episodes played.
    pub fn episodes(&self) -> usize {
        self.counts.iter().flatten().sum()
    }

    /// Success, wrong-pickup and timeout ratios over all episodes.
    pub fn ratios(&self) -> [f64; 3] {
        let n = self.episodes().max(1) as f64;
        std::array::from_fn(|j| self.counts.iter().map(|r| r[j]).sum::<usize>() as f64 / n)
    }

    /// The table `ether env baseline` prints: each ratio with its binomial
    /// standard error, then the success ratio per kind of description.
    pub fn report(&self) -> String {
        let n = self.episodes();
        let limit = self
            .time_limit
            .map_or("no step limit".to_string(), |t| format!("{t}-step limit"));
        let pickup = if self.one_pickup {
            "one pickup"
        } else {
            "pickups until the goal"
        };
        let mut s = format!(
            "{:?} policy, {n} episodes (seed {}), wrappers: {pickup}, {limit}; ± one binomial standard error\n",
            self.policy, self.seed
        );
        let se = |p: f64, n: usize| (p * (1.0 - p) / n.max(1) as f64).sqrt();
        for (name, p) in ["success", "wrong pickup", "timeout"]
            .iter()
            .zip(self.ratios())
        {
            s += &format!("{name:<13} {p:.4} ± {:.4}\n", se(p, n));
        }
        s += &format!(
            "mean episode length {:.2} steps\n",
            self.steps as f64 / n.max(1) as f64
        );
        s += "success by description:\n";
        for (name, r) in BY_DESCRIPTION.iter().zip(&self.counts) {
            let m: usize = r.iter().sum();
            let p = r[0] as f64 / m.max(1) as f64;
            s += &format!("  {name:<16} {p:.4} ± {:.4} ({m} episodes)\n", se(p, m));
        }
        s
    }
}

/// Plays `episodes` fresh episodes (the default paper wrappers, one env)
/// under `policy` and counts their outcomes. Deterministic in `seed`.
///
/// # Errors
/// `episodes` is 0.
pub fn baseline(policy: Policy, episodes: usize, seed: u64) -> Result<Baseline> {
    if episodes == 0 {
        bail!("--episodes 0: play at least one episode");
    }
    let cfg = PaperConfig::default();
    let (time_limit, one_pickup) = (cfg.time_limit, cfg.one_pickup);
    let mut env = PaperEnv::new(
        Shared::new(cfg),
        ChaCha8Rng::seed_from_u64(stream_seed(seed, "baseline", 0)),
    );
    let mut actions = ChaCha8Rng::seed_from_u64(stream_seed(seed, "baseline-policy", 0));
    let mut expert = Expert::new();
    let mut b = Baseline {
        policy,
        seed,
        counts: [[0; 3]; 3],
        steps: 0,
        time_limit,
        one_pickup,
    };
    for _ in 0..episodes {
        let desc = env.level().mission.desc;
        let row = match (desc.kind, desc.color) {
            (Some(_), None) => 0,
            (None, Some(_)) => 1,
            _ => 2,
        };
        let (outcome, len) = loop {
            let t = env.step(policy.act(&mut expert, &mut actions, env.level()));
            if let Some(o) = t.outcome {
                break (o, t.episode_step);
            }
        };
        let col = match outcome {
            Outcome::Success => 0,
            Outcome::WrongPickup => 1,
            Outcome::Timeout => 2,
        };
        b.counts[row][col] += 1;
        b.steps += u64::from(len);
        env.reset();
        expert.reset();
    }
    Ok(b)
}

/// Gap in pixels between the room and the agent's view.
pub const GAP: usize = 8;

/// One RGB picture (HWC, `(2 * view_px + 8) x view_px`): the full room
/// frame, a gap, the partial view.
pub fn picture(env: &PaperEnv, atlas: &TileAtlas) -> Vec<u8> {
    let s = atlas.view_px();
    let mut full = vec![0u8; atlas.view_bytes()];
    atlas.render_full_hwc(&env.level().world, true, &mut full);
    let mut view = vec![0u8; atlas.view_bytes()];
    atlas.render_view_hwc(env.symbolic(), &mut view);
    let w = 2 * s + GAP;
    let mut pic = vec![255u8; w * s * 3];
    for y in 0..s {
        pic[y * w * 3..(y * w + s) * 3].copy_from_slice(&full[y * s * 3..(y + 1) * s * 3]);
        let o = (y * w + s + GAP) * 3;
        pic[o..o + s * 3].copy_from_slice(&view[y * s * 3..(y + 1) * s * 3]);
    }
    pic
}

/// Write `frames` (HWC RGB, `w x h`) as a looping animated GIF, 0.4 s a
/// frame and 1.5 s on the last.
///
/// # Errors
/// The file cannot be created or written.
pub fn write_gif(out: &Path, frames: &[Vec<u8>], w: usize, h: usize) -> Result<()> {
    use image::codecs::gif::{GifEncoder, Repeat};
    use image::{Delay, Frame, RgbaImage};
    let file =
        std::fs::File::create(out).with_context(|| format!("cannot create {}", out.display()))?;
    let mut enc = GifEncoder::new_with_speed(file, 10);
    enc.set_repeat(Repeat::Infinite)?;
    for (i, f) in frames.iter().enumerate() {
        let rgba: Vec<u8> = f
            .chunks_exact(3)
            .flat_map(|p| [p[0], p[1], p[2], 255])
            .collect();
        let img = RgbaImage::from_raw(w as u32, h as u32, rgba).expect("frame size matches");
        // linger on the last frame so the outcome is visible
        let ms = if i + 1 == frames.len() { 1500 } else { 400 };
        enc.encode_frame(Frame::from_parts(
            img,
            0,
            0,
            Delay::from_numer_denom_ms(ms, 1),
        ))
        .with_context(|| format!("writing {}", out.display()))?;
    }
    Ok(())
}

fn write_png_grid(out: &Path, frames: &[Vec<u8>], w: usize, h: usize) -> Result<()> {
    let cols = frames.len().clamp(1, 4);
    let rows = frames.len().div_ceil(cols);
    let (gw, gh) = (cols * (w + GAP), rows * (h + GAP));
    let mut grid = vec![255u8; gw * gh * 3];
    for (i, f) in frames.iter().enumerate() {
        let (x0, y0) = ((i % cols) * (w + GAP), (i / cols) * (h + GAP));
        for y in 0..h {
            let o = ((y0 + y) * gw + x0) * 3;
            grid[o..o + w * 3].copy_from_slice(&f[y * w * 3..(y + 1) * w * 3]);
        }
    }
    image::save_buffer(
        out,
        &grid,
        gw as u32,
        gh as u32,
        image::ExtendedColorType::Rgb8,
    )
    .with_context(|| format!("writing {}", out.display()))
}

fn bench(envs: usize, steps: usize, threads: &[usize]) -> Result<()> {
    if envs == 0 || steps < envs {
        bail!("--envs must be > 0 and --steps >= --envs");
    }
    let cfg = PaperConfig::default();
    let limit = cfg
        .time_limit
        .map_or("no step limit".to_string(), |t| format!("{t}-step limit"));
    println!(
        "vectorised PickupDist: {envs} envs, RGB {0}x{0} views, {1}-frame stack, one pickup, {limit}",
        cfg.frame_side(),
        cfg.frame_stack,
    );
    let iters = steps / envs;
    // actions are drawn up front so the policy's cost is not measured
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let actions: Vec<usize> = (0..iters * envs)
        .map(|_| rng.random_range(0..Action::COUNT))
        .collect();
    for &t in threads {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(t)
            .build()
            .context("building the thread pool")?;
        pool.install(|| {
            let mut venv = VecEnv::new(cfg.clone(), envs, 0);
            let mut obs = vec![0f32; envs * venv.obs_len()];
            for with_obs in [false, true] {
                // the export moves 150 kB per env step: measure it on a quarter
                let n = if with_obs { (iters / 4).max(1) } else { iters };
                let (mut episodes, start) = (0usize, Instant::now());
                for a in actions.chunks_exact(envs).take(n) {
                    episodes += venv.step(a).done.iter().filter(|&&d| d).count();
                    if with_obs {
                        venv.write_obs(&mut obs);
                    }
                }
                let secs = start.elapsed().as_secs_f64();
                let what = if with_obs {
                    "step + f32 [N,12,56,56] export"
                } else {
                    "step (render + u8 frame stack)"
                };
                println!(
                    "threads {t}: {what:<32} {:>10.0} steps/s ({episodes} episodes)",
                    (n * envs) as f64 / secs
                );
            }
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn baseline_counts_every_episode_once_and_is_seeded() {
        let a = baseline(Policy::Random, 400, 3).expect("runs");
        assert_eq!(a.episodes(), 400);
        let r = a.ratios();
        assert!((r.iter().sum::<f64>() - 1.0).abs() < 1e-12, "{r:?}");
        // random play: at most 40 steps, and a pickup ends the episode
        assert!(a.steps <= 400 * 40 && a.steps >= 400, "{}", a.steps);
        assert!((0.03..0.35).contains(&r[0]), "random success {r:?}");
        assert_eq!(a, baseline(Policy::Random, 400, 3).expect("runs"));
        assert_ne!(
            a.counts,
            baseline(Policy::Random, 400, 4).expect("runs").counts
        );
        assert!(
            a.report().contains("400 episodes (seed 3)"),
            "{}",
            a.report()
        );
    }

    #[test]
    fn the_expert_sits_far_above_random_play() {
        let e = baseline(Policy::Expert, 200, 0).expect("runs");
        let r = baseline(Policy::Random, 200, 0).expect("runs");
        assert!(e.ratios()[0] > 0.9, "expert {:?}", e.ratios());
        assert!(e.ratios()[0] > r.ratios()[0] + 0.5);
    }

    #[test]
    fn baseline_refuses_zero_episodes() {
        let e = baseline(Policy::Random, 0, 0).expect_err("0 episodes");
        assert!(e.to_string().contains("--episodes 0"), "{e}");
    }
}
