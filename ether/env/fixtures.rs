//! The golden-fixture format of `shared/fixtures/babyai/` (its README gives
//! every field) and the replay that checks this port against it: layouts,
//! symbolic views, rewards (`==`), flags, poses, carried objects, grids,
//! RGB partial views, full-grid frames and the tile atlas.
//!
//! [`FixtureSet::load`] validates everything up front, so a malformed file
//! is reported with its path and line before any comparison runs.
//! [`FixtureSet::replay`] returns a [`ReplayReport`]; both `ether env
//! replay` and `tests/suite/env_replay.rs` use it. To check a new recorded
//! field, parse it in the `*Rec` structs, carry it into [`StepRecord`] and
//! compare it in `replay_episode`.

use super::level::{Layout, PickupDist};
use super::mission::Description;
use super::render::TileAtlas;
use super::view::{symbolic_full, VIEW_BYTES};
use super::world::{decode_cell, Action, Color, Kind, Obj, Pos};
use anyhow::{anyhow, bail, Context, Result};
use serde::Deserialize;
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

/// Differences reported per failing case before the rest are counted only.
const MAX_DIFFS: usize = 8;

#[derive(Deserialize)]
struct EpisodeRec {
    episode_id: String,
    strict: bool,
    max_steps: u32,
    layout: LayoutRec,
    reset: ResetRec,
    steps: Vec<StepRec>,
    summary: SummaryRec,
}

#[derive(Deserialize)]
struct LayoutRec {
    width: usize,
    height: usize,
    grid_hex: String,
    agent_pos: [i32; 2],
    agent_dir: u8,
    mission: String,
    matching_objects: Vec<[i32; 2]>,
    num_matching_incl_walls: usize,
}

#[derive(Deserialize)]
struct ResetRec {
    obs_hex: String,
    direction: u8,
    rgb: usize,
    symbolic_full: Vec<i64>,
    full_frame_rgb: Option<usize>,
}

#[derive(Deserialize)]
struct StepRec {
    t: u32,
    action: usize,
    obs_hex: String,
    direction: u8,
    reward: f64,
    terminated: bool,
    truncated: bool,
    agent_pos: [i32; 2],
    agent_dir: u8,
    carrying: Option<(String, String)>,
    grid_hex: Option<String>,
    rgb: Option<usize>,
}

#[derive(Deserialize)]
struct SummaryRec {
    num_steps: usize,
    success: bool,
}

#[derive(Deserialize)]
struct TileRec {
    tile_size: usize,
    obj: Option<[u8; 3]>,
    highlight: bool,
    agent_dir: Option<u8>,
    offset: usize,
    len: usize,
}

#[derive(Deserialize)]
struct MetaRec {
    rgb_bin: RgbMetaRec,
    full_frame_tile_size: Option<usize>,
}

#[derive(Deserialize)]
struct RgbMetaRec {
    bytes_per_image: usize,
    tile_size: usize,
}

/// One recorded episode, validated.
#[derive(Clone, Debug)]
pub struct Episode {
    pub id: String,
    /// Line in `episodes.jsonl` (1-based).
    pub line: usize,
    pub strict: bool,
    pub max_steps: u32,
    pub layout: Layout,
    pub matching_objects: Vec<[i32; 2]>,
    pub num_matching_incl_walls: usize,
    pub reset: ResetRecord,
    pub steps: Vec<StepRecord>,
    /// `summary.success`.
    pub success: bool,
    /// `summary.num_steps`.
    pub num_steps: usize,
}

/// The recorded reset observation.
#[derive(Clone, Debug)]
pub struct ResetRecord {
    pub obs: [u8; VIEW_BYTES],
    pub direction: u8,
    pub rgb: usize,
    pub symbolic_full: Vec<i64>,
    pub full_frame_rgb: Option<usize>,
}

/// The recorded state after one step.
#[derive(Clone, Debug)]
pub struct StepRecord {
    pub t: u32,
    pub action: Action,
    pub obs: [u8; VIEW_BYTES],
    pub direction: u8,
    pub reward: f64,
    pub terminated: bool,
    pub truncated: bool,
    pub agent_pos: Pos,
    pub agent_dir: u8,
    pub carrying: Option<Obj>,
    pub grid: Option<Vec<u8>>,
    pub rgb: Option<usize>,
}

/// One atlas entry.
#[derive(Clone, Debug)]
pub struct TileRecord {
    pub line: usize,
    pub tile_size: usize,
    pub obj: Option<Obj>,
    pub highlight: bool,
    pub agent_dir: Option<u8>,
    pub offset: usize,
    pub len: usize,
}

/// A loaded fixture directory.
#[derive(Clone, Debug)]
pub struct FixtureSet {
    pub dir: PathBuf,
    pub episodes: Vec<Episode>,
    pub tiles: Vec<TileRecord>,
    rgb: Vec<u8>,
    tiles_bin: Vec<u8>,
    /// Tile size of the partial RGB views in `rgb.bin`.
    pub rgb_tile_size: usize,
    /// Tile size of the full-grid frames in `rgb.bin`.
    pub full_frame_tile_size: usize,
    bytes_per_image: usize,
}

/// Outcome of a replay: one case per episode and per atlas tile.
#[derive(Clone, Debug, Default)]
pub struct ReplayReport {
    pub episodes_passed: usize,
    pub episodes_failed: usize,
    pub tiles_passed: usize,
    pub tiles_failed: usize,
    /// (case name, first differences) for every failing case.
    pub failures: Vec<(String, Vec<String>)>,
    /// Steps replayed and RGB images compared, for the summary line.
    pub steps: usize,
    pub images: usize,
}

impl ReplayReport {
    pub fn passed(&self) -> usize {
        self.episodes_passed + self.tiles_passed
    }
    pub fn failed(&self) -> usize {
        self.episodes_failed + self.tiles_failed
    }
}

fn hex(s: &str) -> Result<Vec<u8>> {
    if !s.len().is_multiple_of(2) {
        bail!("hex string has odd length {}", s.len());
    }
    (0..s.len() / 2)
        .map(|i| {
            u8::from_str_radix(&s[2 * i..2 * i + 2], 16)
                .map_err(|_| anyhow!("bad hex byte {:?} at char {}", &s[2 * i..2 * i + 2], 2 * i))
        })
        .collect()
}

fn view_hex(s: &str) -> Result<[u8; VIEW_BYTES]> {
    let v = hex(s)?;
    v.as_slice()
        .try_into()
        .map_err(|_| anyhow!("view has {} bytes, expected {VIEW_BYTES}", v.len()))
}

fn pos(p: [i32; 2]) -> Pos {
    Pos::new(p[0], p[1])
}

fn carried(c: &Option<(String, String)>) -> Result<Option<Obj>> {
    let Some((k, c)) = c else { return Ok(None) };
    let kind = Kind::from_name(k).ok_or_else(|| anyhow!("unknown carried kind {k:?}"))?;
    let color = Color::from_name(c).ok_or_else(|| anyhow!("unknown carried colour {c:?}"))?;
    Ok(Some(Obj::new(kind, color)))
}

fn read(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))
}

fn read_lines(path: &Path) -> Result<Vec<(usize, String)>> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))?;
    Ok(text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| (i + 1, l.to_string()))
        .collect())
}

impl LayoutRec {
    fn to_layout(&self) -> Result<Layout> {
        if (self.width, self.height) != (7, 7) {
            bail!(
                "layout is {}x{}, PickupDist is 7x7",
                self.width,
                self.height
            );
        }
        Ok(Layout {
            grid: hex(&self.grid_hex).context("layout.grid_hex")?,
            agent_pos: pos(self.agent_pos),
            agent_dir: self.agent_dir,
            mission: self.mission.clone(),
        })
    }
}

/// One JSON `layout` record of the fixtures' format (extra fields such as
/// `seed` or `objects` are ignored) as a [`Layout`] and the record's
/// `matching_objects`, for `ether eval --layouts`.
///
/// # Errors
/// Not JSON, a missing or mistyped field, a size other than 7 x 7 or bad
/// grid hex (the caller adds file and line).
pub fn layout_from_json(text: &str) -> Result<(Layout, Vec<[i32; 2]>)> {
    let rec: LayoutRec = serde_json::from_str(text).map_err(|e| anyhow!("{e}"))?;
    Ok((rec.to_layout()?, rec.matching_objects))
}

impl Episode {
    fn from_rec(r: EpisodeRec, line: usize) -> Result<Episode> {
        let layout = r.layout.to_layout()?;
        let rs = &r.reset;
        let reset = ResetRecord {
            obs: view_hex(&rs.obs_hex).context("reset.obs_hex")?,
            direction: rs.direction,
            rgb: rs.rgb,
            symbolic_full: rs.symbolic_full.clone(),
            full_frame_rgb: rs.full_frame_rgb,
        };
        let mut steps = Vec::with_capacity(r.steps.len());
        for (i, s) in r.steps.iter().enumerate() {
            let ctx = || format!("steps[{i}]");
            steps.push(StepRecord {
                t: s.t,
                action: Action::from_id(s.action)
                    .ok_or_else(|| anyhow!("action {} is not in 0..=6", s.action))
                    .with_context(ctx)?,
                obs: view_hex(&s.obs_hex).with_context(ctx)?,
                direction: s.direction,
                reward: s.reward,
                terminated: s.terminated,
                truncated: s.truncated,
                agent_pos: pos(s.agent_pos),
                agent_dir: s.agent_dir,
                carrying: carried(&s.carrying).with_context(ctx)?,
                grid: s
                    .grid_hex
                    .as_deref()
                    .map(hex)
                    .transpose()
                    .with_context(ctx)?,
                rgb: s.rgb,
            });
        }
        Ok(Episode {
            id: r.episode_id,
            line,
            strict: r.strict,
            max_steps: r.max_steps,
            layout,
            matching_objects: r.layout.matching_objects,
            num_matching_incl_walls: r.layout.num_matching_incl_walls,
            reset,
            steps,
            success: r.summary.success,
            num_steps: r.summary.num_steps,
        })
    }

    /// Every `rgb.bin` index the episode refers to.
    fn image_indices(&self) -> impl Iterator<Item = usize> + '_ {
        std::iter::once(self.reset.rgb)
            .chain(self.reset.full_frame_rgb)
            .chain(self.steps.iter().filter_map(|s| s.rgb))
    }
}

impl FixtureSet {
    /// Loads and validates `meta.json`, `episodes.jsonl`, `rgb.bin`,
    /// `tiles.jsonl` and `tiles.bin` from `dir`.
    ///
    /// # Errors
    /// A missing file, or a malformed record: the message names the file
    /// and the line (and the field where it can).
    pub fn load(dir: &Path) -> Result<FixtureSet> {
        let meta_path = dir.join("meta.json");
        let meta_text = std::fs::read_to_string(&meta_path)
            .with_context(|| format!("cannot read {}", meta_path.display()))?;
        let meta: MetaRec = serde_json::from_str(&meta_text)
            .map_err(|e| anyhow!("{}:{}: {e}", meta_path.display(), e.line()))?;
        let rgb = read(&dir.join("rgb.bin"))?;
        let ep_path = dir.join("episodes.jsonl");
        let mut episodes = Vec::new();
        for (line, text) in read_lines(&ep_path)? {
            let rec: EpisodeRec = serde_json::from_str(&text)
                .map_err(|e| anyhow!("{}:{line}: {e}", ep_path.display()))?;
            let ep = Episode::from_rec(rec, line)
                .map_err(|e| anyhow!("{}:{line}: {e:#}", ep_path.display()))?;
            let n = rgb.len() / meta.rgb_bin.bytes_per_image.max(1);
            if let Some(k) = ep.image_indices().find(|&k| k >= n) {
                bail!(
                    "{}:{line}: rgb index {k} but rgb.bin holds {n} images",
                    ep_path.display()
                );
            }
            episodes.push(ep);
        }
        let tiles_bin = read(&dir.join("tiles.bin"))?;
        let tiles_path = dir.join("tiles.jsonl");
        let mut tiles = Vec::new();
        for (line, text) in read_lines(&tiles_path)? {
            let err = |e: String| anyhow!("{}:{line}: {e}", tiles_path.display());
            let r: TileRec = serde_json::from_str(&text).map_err(|e| err(e.to_string()))?;
            let obj = match r.obj {
                Some(code) => decode_cell(code).map_err(|e| err(e.to_string()))?,
                None => None,
            };
            if r.tile_size == 0 || r.len != r.tile_size * r.tile_size * 3 {
                return Err(err(format!("len {} is not tile_size² x 3", r.len)));
            }
            if r.offset + r.len > tiles_bin.len() || r.agent_dir.is_some_and(|d| d > 3) {
                return Err(err("offset/len outside tiles.bin or agent_dir > 3".into()));
            }
            tiles.push(TileRecord {
                line,
                tile_size: r.tile_size,
                obj,
                highlight: r.highlight,
                agent_dir: r.agent_dir,
                offset: r.offset,
                len: r.len,
            });
        }
        let rgb_tile_size = meta.rgb_bin.tile_size;
        let side = 7 * rgb_tile_size;
        if meta.rgb_bin.bytes_per_image != side * side * 3 {
            bail!(
                "{}: bytes_per_image {} does not match tile_size {rgb_tile_size}",
                meta_path.display(),
                meta.rgb_bin.bytes_per_image
            );
        }
        Ok(FixtureSet {
            dir: dir.to_path_buf(),
            episodes,
            tiles,
            rgb,
            tiles_bin,
            rgb_tile_size,
            full_frame_tile_size: meta.full_frame_tile_size.unwrap_or(rgb_tile_size),
            bytes_per_image: meta.rgb_bin.bytes_per_image,
        })
    }

    fn image(&self, k: usize) -> &[u8] {
        &self.rgb[k * self.bytes_per_image..(k + 1) * self.bytes_per_image]
    }

    /// Replays every episode and checks every atlas tile.
    pub fn replay(&self) -> ReplayReport {
        let mut rep = ReplayReport::default();
        let view_atlas = TileAtlas::new(self.rgb_tile_size);
        let full_atlas = TileAtlas::new(self.full_frame_tile_size);
        for ep in &self.episodes {
            let mut d = Diffs::default();
            rep.images += self.replay_episode(ep, &view_atlas, &full_atlas, &mut d);
            rep.steps += ep.steps.len();
            if d.count == 0 {
                rep.episodes_passed += 1;
            } else {
                rep.episodes_failed += 1;
                rep.failures
                    .push((format!("{} (line {})", ep.id, ep.line), d.finish()));
            }
        }
        let mut atlases: BTreeMap<usize, TileAtlas> = BTreeMap::new();
        for tr in &self.tiles {
            let atlas = atlases
                .entry(tr.tile_size)
                .or_insert_with(|| TileAtlas::new(tr.tile_size));
            let ours = atlas.tile(tr.obj, tr.highlight, tr.agent_dir);
            let theirs = &self.tiles_bin[tr.offset..tr.offset + tr.len];
            if ours == theirs {
                rep.tiles_passed += 1;
            } else {
                rep.tiles_failed += 1;
                let mut d = Diffs::default();
                d.image("tile", ours, theirs);
                rep.failures.push((
                    format!(
                        "tile line {} (T={}, obj {:?}, highlight {}, agent {:?})",
                        tr.line, tr.tile_size, tr.obj, tr.highlight, tr.agent_dir
                    ),
                    d.finish(),
                ));
            }
        }
        rep
    }

    /// Replays one episode, recording differences; returns images compared.
    fn replay_episode(
        &self,
        ep: &Episode,
        view_atlas: &TileAtlas,
        full_atlas: &TileAtlas,
        d: &mut Diffs,
    ) -> usize {
        let mut env = match PickupDist::from_layout(&ep.layout, ep.strict) {
            Ok(e) => e,
            Err(e) => {
                d.push(format!("layout does not load: {e:#}"));
                return 0;
            }
        };
        env.max_steps = ep.max_steps;
        let mut images = 0;
        d.eq(
            "layout grid round trip",
            &env.world.encode_grid()[..],
            &ep.layout.grid[..],
        );
        d.eq(
            "num_matching_incl_walls",
            env.mission.num_matching,
            ep.num_matching_incl_walls,
        );
        let (desc, _) = Description::parse(&ep.layout.mission).expect("from_layout parsed it");
        d.eq(
            "matching_objects",
            desc.matching_positions(&env.world),
            ep.matching_objects.clone(),
        );
        d.eq(
            "reset.obs_hex",
            &env.view().encoded()[..],
            &ep.reset.obs[..],
        );
        d.eq("reset.direction", env.world.dir, ep.reset.direction);
        let sym = symbolic_full(&env.world, false);
        d.eq("reset.symbolic_full", &sym[..], &ep.reset.symbolic_full[..]);
        let mut img = vec![0u8; view_atlas.view_bytes()];
        view_atlas.render_view_hwc(&env.view().encoded(), &mut img);
        d.image("reset.rgb", &img, self.image(ep.reset.rgb));
        images += 1;
        if let Some(k) = ep.reset.full_frame_rgb {
            let mut full = vec![0u8; full_atlas.view_bytes()];
            full_atlas.render_full_hwc(&env.world, true, &mut full);
            d.image("reset.full_frame_rgb", &full, self.image(k));
            images += 1;
        }
        let mut grid = env.world.encode_grid();
        for (i, s) in ep.steps.iter().enumerate() {
            let r = env.step(s.action);
            let w = &env.world;
            let at = |f: &str| format!("steps[{i}] (t={}, action {:?}): {f}", s.t, s.action);
            d.eq(&at("t"), w.step_count, s.t);
            // exact f64 equality is the contract (spec §6.3)
            if r.reward != s.reward {
                d.push(at(&format!("reward {:?} != {:?}", r.reward, s.reward)));
            }
            d.eq(&at("terminated"), r.terminated, s.terminated);
            d.eq(&at("truncated"), r.truncated, s.truncated);
            d.eq(&at("agent_pos"), w.agent, s.agent_pos);
            d.eq(&at("agent_dir"), w.dir, s.agent_dir);
            d.eq(&at("direction"), w.dir, s.direction);
            d.eq(&at("carrying"), w.carrying, s.carrying);
            let enc = env.view().encoded();
            d.eq(&at("obs_hex"), &enc[..], &s.obs[..]);
            let now = env.world.encode_grid();
            match &s.grid {
                Some(g) => d.eq(&at("grid_hex"), &now[..], &g[..]),
                None if now != grid => d.push(at("grid changed but the record has no grid_hex")),
                None => {}
            }
            grid = now;
            if let Some(k) = s.rgb {
                view_atlas.render_view_hwc(&enc, &mut img);
                d.image(&at("rgb"), &img, self.image(k));
                images += 1;
            }
        }
        d.eq("summary.num_steps", ep.steps.len(), ep.num_steps);
        let last_reward = ep.steps.last().map_or(0.0, |s| s.reward);
        d.eq("summary.success", last_reward > 0.0, ep.success);
        images
    }
}

/// Collects the first differences of one case.
#[derive(Default)]
struct Diffs {
    first: Vec<String>,
    count: usize,
}

impl Diffs {
    fn push(&mut self, s: String) {
        self.count += 1;
        if self.first.len() < MAX_DIFFS {
            self.first.push(s);
        }
    }

    fn eq<T: PartialEq + std::fmt::Debug>(&mut self, what: &str, ours: T, theirs: T) {
        if ours != theirs {
            self.push(format!("{what}: ours {ours:?}, fixture {theirs:?}"));
        }
    }

    fn image(&mut self, what: &str, ours: &[u8], theirs: &[u8]) {
        if ours == theirs {
            return;
        }
        let n = ours.iter().zip(theirs).filter(|(a, b)| a != b).count();
        let mae: f64 = ours
            .iter()
            .zip(theirs)
            .map(|(&a, &b)| (a as f64 - b as f64).abs())
            .sum::<f64>()
            / ours.len().max(1) as f64;
        let first = ours
            .iter()
            .zip(theirs)
            .position(|(a, b)| a != b)
            .unwrap_or(0);
        self.push(format!(
            "{what}: {n} of {} bytes differ (mean abs error {mae:.4}), first at byte {first}: ours {}, fixture {}",
            ours.len(),
            ours.get(first).copied().unwrap_or(0),
            theirs.get(first).copied().unwrap_or(0)
        ));
    }

    fn finish(self) -> Vec<String> {
        let mut out = self.first;
        if self.count > out.len() {
            let mut s = String::new();
            let _ = write!(s, "... and {} more differences", self.count - out.len());
            out.push(s);
        }
        out
    }
}
