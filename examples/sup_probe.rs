//! Replay a hindsight run's supervised calls from its checkpoint, with and
//! without the keep-best guard, and print what the instruction generator
//! says: a diagnostic for "the generator never relearns the instructions"
//! (docs/experiments/campaign-2026-12-24.md).
//!
//! ```sh
//! cargo run --release --example sup_probe -- RUN_DIR CALLS
//! ```
//! RUN_DIR holds `config.toml` and `checkpoint/` (a copy: nothing is
//! written). For keep-best on and off, from the same checkpoint, it runs
//! CALLS supervised calls and prints after each the restores, the loss, and
//! the teacher-forced token accuracy on both sides of D_sup in eval mode
//! (running BatchNorm statistics) and in training mode (the batch's), then
//! the decoded goals of the first validation pairs beside their
//! instructions.

use anyhow::{bail, Context, Result};
use ether::env::tokenizer::Tokenizer;
use ether::eval::{load_run, paper_config};
use ether::her::dsup::SupItem;
use ether::her::Hindsight;
use nn::Mode;
use std::path::PathBuf;

fn main() -> Result<()> {
    let a: Vec<String> = std::env::args().skip(1).collect();
    if a.len() != 2 {
        bail!("usage: sup_probe RUN_DIR CALLS");
    }
    let run = PathBuf::from(&a[0]);
    let calls: usize = a[1].parse().with_context(|| format!("calls {:?}", a[1]))?;
    let loaded = load_run(&run)?;
    let tok = Tokenizer::new(loaded.cfg.env.truncate_last_goal_word);
    for keep in [true, false] {
        let mut cfg = loaded.cfg.clone();
        cfg.her.keep_best = keep;
        let in_channels = 3 * paper_config(&cfg).frame_stack;
        let Some(mut her) = Hindsight::new(&cfg, &loaded.params, in_channels, cfg.env.num_actors)
        else {
            bail!("{}: not a hindsight run", run.display());
        };
        her.load(&run.join("checkpoint"), &loaded.params)?;
        println!(
            "== keep_best = {keep}: D_sup train {} val {}, val token accuracy {:.3}",
            her.dsup.train_len(),
            her.dsup.val().len(),
            her.val_accuracy()
        );
        for c in 0..calls {
            let (u0, r0) = (her.state.sup_updates, her.state.sup_restores);
            her.train_supervised();
            let train: Vec<SupItem> = (0..her.dsup.train_len())
                .map(|i| her.dsup.train_item(i).clone())
                .collect();
            let val = her.dsup.val();
            println!(
                "call {c}: updates {} restores {} loss {:.3} | token accuracy eval mode: \
                 train {:.3} val {:.3}; batch-statistics mode: train {:.3} val {:.3}",
                her.state.sup_updates - u0,
                her.state.sup_restores - r0,
                her.state.sup_loss,
                her.token_accuracy(&train, Mode::Eval),
                her.token_accuracy(val, Mode::Eval),
                her.token_accuracy(&train, Mode::Train),
                her.token_accuracy(val, Mode::Train),
            );
        }
        let val = her.dsup.val();
        let obs: Vec<&[u8]> = val.iter().take(8).map(|it| it.obs.as_slice()).collect();
        for (g, it) in her.decode(&obs).iter().zip(val) {
            println!(
                "  said {:<40} truth {}",
                tok.decode(g),
                tok.decode(&it.goal)
            );
        }
    }
    Ok(())
}
