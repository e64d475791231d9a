//! The level generator agrees with upstream minigrid's distribution: every
//! histogram of `generation_stats.json` (20 000 upstream resets) is
//! compared with ours over 40 000 seeded resets by a two-sample chi-square
//! test at p > 0.001; bins that upstream never hits must stay empty.

use ether::env::generate::generate;
use ether::env::{Kind, Pos, SelectBy};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde_json::Value;
use std::collections::BTreeMap;
use std::path::PathBuf;

const RESETS: usize = 40_000;

type Hist = BTreeMap<String, f64>;

fn stats() -> Value {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../shared/fixtures/babyai/generation_stats.json");
    let text = std::fs::read_to_string(&p)
        .unwrap_or_else(|e| panic!("missing fixture {}: {e}", p.display()));
    serde_json::from_str(&text).expect("generation_stats.json parses")
}

fn hist_of(v: &Value) -> Hist {
    v.as_object()
        .expect("histogram object")
        .iter()
        .map(|(k, c)| (k.clone(), c.as_f64().expect("count")))
        .collect()
}

fn grid_hist(v: &Value) -> Hist {
    let mut h = Hist::new();
    for (y, row) in v.as_array().expect("rows").iter().enumerate() {
        for (x, c) in row.as_array().expect("row").iter().enumerate() {
            h.insert(format!("({x},{y})"), c.as_f64().expect("count"));
        }
    }
    h
}

/// Upper 0.1% point of chi-square with `df` degrees of freedom
/// (Wilson–Hilferty; slightly conservative for df = 1).
fn chi2_crit(df: f64) -> f64 {
    let z = 3.0902;
    let a = 2.0 / (9.0 * df);
    df * (1.0 - a + z * a.sqrt()).powi(3)
}

/// Two-sample chi-square homogeneity test of our counts against upstream's.
fn check(name: &str, ours: &Hist, theirs: &Hist, failures: &mut Vec<String>) {
    let (na, nb): (f64, f64) = (ours.values().sum(), theirs.values().sum());
    let (ka, kb) = ((nb / na).sqrt(), (na / nb).sqrt());
    let mut chi2 = 0.0;
    let mut bins = 0usize;
    let keys: std::collections::BTreeSet<&String> = ours.keys().chain(theirs.keys()).collect();
    for k in keys {
        let (a, b) = (
            ours.get(k).copied().unwrap_or(0.0),
            theirs.get(k).copied().unwrap_or(0.0),
        );
        if b == 0.0 && a > 0.0 {
            failures.push(format!(
                "{name}: bin {k} has {a} of ours but upstream never produced it"
            ));
        }
        if a + b > 0.0 {
            chi2 += (ka * a - kb * b).powi(2) / (a + b);
            bins += 1;
        }
    }
    let df = (bins.max(2) - 1) as f64;
    let crit = chi2_crit(df);
    eprintln!("GENSTAT {name:<34} chi2 {chi2:8.2}  df {df:3}  crit(p=0.001) {crit:7.2}");
    if chi2 > crit {
        failures.push(format!("{name}: chi2 {chi2:.2} > {crit:.2} (df {df})"));
    }
}

#[test]
fn generator_matches_upstream_histograms() {
    let st = stats();
    let mut rng = ChaCha8Rng::seed_from_u64(2023);
    let mut h: BTreeMap<&str, Hist> = BTreeMap::new();
    let mut add = |name: &'static str, key: String| {
        *h.entry(name).or_default().entry(key).or_insert(0.0) += 1.0
    };
    for _ in 0..RESETS {
        let env = generate(&mut rng, false);
        let w = &env.world;
        let d = env.mission.desc;
        let mode = match (d.kind, d.color) {
            (Some(_), Some(_)) => SelectBy::Both,
            (Some(_), None) => SelectBy::Type,
            _ => SelectBy::Color,
        };
        add("select_by", mode.name().to_string());
        add("missions", env.mission.text.clone());
        add("agent_dir_counts", w.dir.to_string());
        add("agent_cell", format!("({},{})", w.agent.x, w.agent.y));
        let front = match w.get(w.front()) {
            None => "empty",
            Some(o) if o.kind == Kind::Wall => "wall",
            Some(_) => "object",
        };
        add("front_cell_at_reset", front.to_string());
        let adjacent = (0..4)
            .filter(|&dir| {
                w.get(w.agent.step(dir))
                    .is_some_and(|o| o.kind != Kind::Wall)
            })
            .count();
        add("objects_adjacent_to_agent_at_reset", adjacent.to_string());
        if let Some(k) = d.kind {
            add("described_type_counts", k.name().to_string());
        }
        if let Some(c) = d.color {
            add("described_color_counts", c.name().to_string());
        }
        for x in 0..7 {
            for y in 0..7 {
                if let Some(o) = w.get(Pos::new(x, y)).filter(|o| o.kind != Kind::Wall) {
                    add("object_cell", format!("({x},{y})"));
                    add(
                        "object_pair_counts",
                        format!("{} {}", o.color.name(), o.kind.name()),
                    );
                }
            }
        }
        let n = d.matching_positions(w).len().to_string();
        match mode {
            SelectBy::Type => add("matching_type", n),
            SelectBy::Color => add("matching_color", n),
            SelectBy::Both => add("matching_both", n),
        }
    }
    let mut failures = Vec::new();
    for name in [
        "select_by",
        "missions",
        "front_cell_at_reset",
        "objects_adjacent_to_agent_at_reset",
        "described_type_counts",
        "described_color_counts",
        "object_pair_counts",
    ] {
        check(name, &h[name], &hist_of(&st[name]), &mut failures);
    }
    let dirs: Hist = st["agent_dir_counts"]
        .as_array()
        .expect("dir counts")
        .iter()
        .enumerate()
        .map(|(i, c)| (i.to_string(), c.as_f64().expect("count")))
        .collect();
    check(
        "agent_dir_counts",
        &h["agent_dir_counts"],
        &dirs,
        &mut failures,
    );
    check(
        "object_cell_counts",
        &h["object_cell"],
        &grid_hist(&st["object_cell_counts_rows_y"]),
        &mut failures,
    );
    check(
        "agent_cell_counts",
        &h["agent_cell"],
        &grid_hist(&st["agent_cell_counts_rows_y"]),
        &mut failures,
    );
    for mode in ["type", "color", "both"] {
        let key: &str = match mode {
            "type" => "matching_type",
            "color" => "matching_color",
            _ => "matching_both",
        };
        let name = format!("num_matching_objects[{mode}]");
        check(
            &name,
            &h[key],
            &hist_of(&st["num_matching_objects_by_select_by"][mode]),
            &mut failures,
        );
    }
    assert_eq!(h["missions"].len(), 35, "all 35 mission strings occur");
    assert!(
        failures.is_empty(),
        "generator disagrees with upstream:\n{}",
        failures.join("\n")
    );
}
