//! The `ether env ...` subcommands: `replay` checks a fixture directory,
//! `show` draws one episode as a GIF or a PNG grid, `bench` measures the
//! vectorised env's steps per second.
//!
//! `main.rs` holds the top-level command enum and routes `ether env` here;
//! to add an env subcommand, add a variant to [`EnvCmd`] and a function
//! called from [`run`].

use super::expert::Expert;
use super::fixtures::FixtureSet;
use super::render::TileAtlas;
use super::vec_env::{stream_seed, VecEnv};
use super::world::Action;
use super::wrappers::{PaperConfig, PaperEnv, Shared};
use anyhow::{bail, Context, Result};
use clap::{Subcommand, ValueEnum};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Who acts in `ether env show`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Policy {
    /// The privileged BFS expert.
    Expert,
    /// Uniformly random actions.
    Random,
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
        let a = match policy {
            Policy::Expert => expert.act(env.level()),
            Policy::Random => {
                Action::from_id(actions.random_range(0..Action::COUNT)).expect("id < 7")
            }
        };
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

/// Gap in pixels between the room and the agent's view.
const GAP: usize = 8;

/// One RGB picture (HWC): the full room frame, a gap, the partial view.
fn picture(env: &PaperEnv, atlas: &TileAtlas) -> Vec<u8> {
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

fn write_gif(out: &Path, frames: &[Vec<u8>], w: usize, h: usize) -> Result<()> {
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
