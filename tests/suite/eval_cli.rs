//! `ether eval` (issue 28 part 2): the greedy loop plays the shared
//! minigrid layouts (random and expert policies through it land where
//! `ether env baseline` puts them), an untrained agent's greedy policy
//! scores near the random floor on them and plays every layout once in
//! order, GIFs decode with one frame per state, and bad input is refused
//! naming the file and line.

use crate::common::{ether, smoke_train, stderr, TmpDir};
use ether::env::cli::{baseline, Policy as BaselinePolicy};
use ether::env::expert::Expert;
use ether::env::wrappers::{PaperConfig, PaperEnv};
use ether::eval::greedy::{play, Policy, Source};
use ether::eval::{load_layouts, EvalFile};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::path::{Path, PathBuf};

fn layouts_file() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared/eval/layouts-60000.jsonl")
}

fn tmp(name: &str) -> TmpDir {
    TmpDir::new("ether-eval-cli", name)
}

struct Random(ChaCha8Rng);

impl Policy for Random {
    fn act(&mut self, envs: &[PaperEnv]) -> Vec<usize> {
        envs.iter().map(|_| self.0.random_range(0..7)).collect()
    }
    fn episode_start(&mut self, _: usize) {}
}

struct Experts(Vec<Expert>);

impl Policy for Experts {
    fn act(&mut self, envs: &[PaperEnv]) -> Vec<usize> {
        envs.iter()
            .zip(&mut self.0)
            .map(|(e, x)| x.act(e.level()).id())
            .collect()
    }
    fn episode_start(&mut self, i: usize) {
        self.0[i].reset();
    }
}

/// The layouts are played as recorded: the expert solves nearly all, and
/// random play's success ratio is within 3 standard errors of `ether env
/// baseline`'s on generated levels.
#[test]
fn random_and_expert_play_the_layouts_as_the_baselines_say() {
    let cfg = ether::config::Config::default();
    let levels = load_layouts(&layouts_file(), &cfg).expect("the shared layouts load");
    assert_eq!(levels.len(), 256);
    let pcfg = PaperConfig::default();
    let src = Source::Layouts(&levels);
    let ex = play(&pcfg, 8, &src, &mut Experts(vec![Expert::new(); 8]), 0);
    let c = ex.counts();
    assert_eq!(c.iter().sum::<usize>(), 256);
    assert!(c[0] >= 240, "expert on the layouts: {c:?}");
    let idx: Vec<usize> = ex.episodes.iter().map(|e| e.index).collect();
    assert_eq!(idx, (0..256).collect::<Vec<_>>(), "every layout once");
    // Random: 4 passes over the 256 layouts against 4000 generated episodes.
    let mut wins = 0;
    for s in 0..4 {
        let r = play(&pcfg, 8, &src, &mut Random(ChaCha8Rng::seed_from_u64(s)), 0);
        wins += r.counts()[0];
    }
    let ours = wins as f64 / 1024.0;
    let base = baseline(BaselinePolicy::Random, 4000, 0)
        .expect("runs")
        .ratios()[0];
    let se = (base * (1.0 - base) / 1024.0).sqrt();
    assert!(
        (ours - base).abs() < 3.0 * se,
        "random on layouts {ours:.4} vs baseline {base:.4} ± {se:.4}"
    );
}

fn read_eval(p: &Path) -> EvalFile {
    serde_json::from_str(&std::fs::read_to_string(p).expect("eval file")).expect("eval json")
}

/// A smoke run (480 observations: untrained) evaluated greedily on the 256
/// layouts: every layout once with its own mission, 95 % Wilson intervals,
/// and a success ratio near random play's (not above it by more than 3
/// standard errors: an untrained greedy policy is no better than chance).
#[test]
fn untrained_agent_scores_near_random_on_the_shared_layouts() {
    let run = tmp("untrained");
    let o = smoke_train("r2d2", &run, &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = ether()
        .args(["eval", "--run"])
        .arg(&*run)
        .arg("--layouts")
        .arg(layouts_file())
        .output()
        .expect("runs");
    assert!(o.status.success(), "{}", stderr(&o));
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(
        out.contains("95% Wilson") && out.contains("mean episode length"),
        "{out}"
    );
    let f = read_eval(&run.join("eval-layouts-60000.json"));
    assert_eq!((f.episodes, f.checkpoint_observations), (256, 480));
    let total = f.success.count + f.wrong_pickup.count + f.timeout.count;
    assert_eq!(total, 256);
    let text = std::fs::read_to_string(layouts_file()).unwrap();
    for (row, line) in f.per_episode.iter().zip(text.lines()) {
        let v: serde_json::Value = serde_json::from_str(line).unwrap();
        assert_eq!(
            row.mission,
            v["mission"].as_str().unwrap(),
            "layout {}",
            row.index
        );
        assert!((1..=40).contains(&row.length));
    }
    let (lo, hi) = ether::eval::wilson(f.success.count, 256, ether::eval::Z95);
    assert_eq!(f.success.wilson95, [lo, hi]);
    let random = baseline(BaselinePolicy::Random, 4000, 0).unwrap().ratios()[0];
    let se = (random * (1.0 - random) / 256.0).sqrt();
    assert!(
        f.success.ratio < random + 3.0 * se,
        "untrained greedy {:.3} vs random {random:.3}",
        f.success.ratio
    );
}

/// `--gif N` writes N animated GIFs whose frame counts are the episode
/// lengths plus the initial state; the name defaults to `seed<S>-n<N>`.
#[test]
fn gifs_decode_with_one_frame_per_state() {
    use image::AnimationDecoder;
    let run = tmp("gif");
    let o = smoke_train("r2d2", &run, &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = ether()
        .args([
            "eval",
            "--episodes",
            "3",
            "--seed",
            "5",
            "--gif",
            "2",
            "--run",
        ])
        .arg(&*run)
        .output()
        .expect("runs");
    assert!(o.status.success(), "{}", stderr(&o));
    let f = read_eval(&run.join("eval-seed5-n3.json"));
    assert_eq!((f.episodes, f.eval_seed), (3, Some(5)));
    let dir = run.join("eval-seed5-n3-gif");
    let mut gifs: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    gifs.sort();
    assert_eq!(gifs.len(), 2, "{gifs:?}");
    for (g, row) in gifs.iter().zip(&f.per_episode) {
        let name = g.file_name().unwrap().to_string_lossy().into_owned();
        assert_eq!(
            name,
            format!("episode-{:03}-{}.gif", row.index, row.outcome)
        );
        let dec = image::codecs::gif::GifDecoder::new(std::io::BufReader::new(
            std::fs::File::open(g).unwrap(),
        ))
        .expect("a GIF");
        let frames = dec.into_frames().collect_frames().expect("frames decode");
        assert_eq!(frames.len(), row.length as usize + 1, "{name}");
    }
}

/// Missing run, run without checkpoint, malformed layout line, a layout
/// whose matching objects contradict its mission: each refused, naming
/// the folder or file and line (and a short valid file plays).
#[test]
fn bad_input_is_refused_naming_the_file_and_line() {
    let eval = |run: &Path, extra: &[&str]| {
        let o = ether()
            .args(["eval", "--run"])
            .arg(run)
            .args(extra)
            .output()
            .expect("runs");
        assert!(!o.status.success());
        stderr(&o)
    };
    let missing = tmp("missing");
    let e = eval(&missing, &[]);
    assert!(
        e.contains("no such run folder") && e.contains("missing"),
        "{e}"
    );

    let run = tmp("bad-input");
    let o = smoke_train("r2d2", &run, &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    let text = std::fs::read_to_string(layouts_file()).unwrap();
    let lines: Vec<&str> = text.lines().take(3).collect();
    // Fewer layouts than actors (3 < 4) play fine, one episode each.
    let few = run.join("few.jsonl");
    std::fs::write(&few, lines.join("\n")).unwrap();
    let o = ether()
        .args(["eval", "--run"])
        .arg(&*run)
        .arg("--layouts")
        .arg(&few)
        .output()
        .expect("runs");
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(read_eval(&run.join("eval-few.json")).episodes, 3);
    let bad = run.join("bad.jsonl");
    std::fs::write(&bad, format!("{}\n{{\"width\": 7,\n", lines[0])).unwrap();
    let e = eval(&run, &["--layouts", bad.to_str().unwrap()]);
    assert!(e.contains("bad.jsonl:2"), "{e}");
    // Line 3 claims a mission its grid's objects do not match.
    let v: serde_json::Value = serde_json::from_str(lines[2]).unwrap();
    let wrong = if v["mission"] == "pick up a ball" {
        "pick up a key"
    } else {
        "pick up a ball"
    };
    let mut w = v.clone();
    w["mission"] = serde_json::Value::String(wrong.into());
    std::fs::write(&bad, format!("{}\n{}\n{}\n", lines[0], lines[1], w)).unwrap();
    let e = eval(&run, &["--layouts", bad.to_str().unwrap()]);
    assert!(e.contains("bad.jsonl:3"), "{e}");
    assert!(!run.join("eval-bad.json").exists());

    std::fs::remove_dir_all(run.join("checkpoint")).unwrap();
    let e = eval(&run, &[]);
    assert!(
        e.contains("no checkpoint") && e.contains("online.safetensors"),
        "{e}"
    );
}
