//! Write the stimuli `ether rg --stimuli expert|random` would train on to a
//! raw file, for a reference run outside ether (`tools/torch_rg_reference.py`).
//!
//! ```sh
//! cargo run --release --example rg_dump_stimuli -- expert 1000 10 runs/stimuli.u8
//! ```
//! Arguments: policy, episodes, seed, output file. The file holds the
//! D_RG slots in order as bytes (`value · 255`), `[N, 12, 56, 56]` for the
//! paper's wrapper; the first `train_frac · N` slots are the training split.
//! A line on stdout gives N, the split and the shape.

use anyhow::{anyhow, bail, Context, Result};
use clap::ValueEnum;
use ether::config::Config;
use ether::env::cli::Policy;
use ether::rg::cli::{collect_stimuli, paper_config};

fn main() -> Result<()> {
    let a: Vec<String> = std::env::args().skip(1).collect();
    if a.len() != 4 {
        bail!("usage: rg_dump_stimuli expert|random EPISODES SEED OUT_FILE");
    }
    let policy = Policy::from_str(&a[0], false)
        .map_err(|_| anyhow!("policy {:?}: expected expert or random", a[0]))?;
    let episodes: usize = a[1]
        .parse()
        .with_context(|| format!("episodes {:?}", a[1]))?;
    let seed: u64 = a[2].parse().with_context(|| format!("seed {:?}", a[2]))?;
    let cfg = Config {
        seed,
        ..Config::default()
    };
    let data = collect_stimuli(policy, episodes, &cfg);
    let pc = paper_config(&cfg);
    let (bytes, _, _, _) = data.parts();
    std::fs::write(&a[3], bytes).with_context(|| format!("cannot write {}", a[3]))?;
    println!(
        "{}: {} stimuli ({} train), each [{}, {s}, {s}] bytes",
        a[3],
        data.len(),
        data.n_train(),
        3 * pc.frame_stack,
        s = pc.obs_size
    );
    Ok(())
}
