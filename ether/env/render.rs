//! Pixels: one tile rendered exactly as minigrid does (supersampled shapes,
//! highlight, box-filter downsample, spec §8.2), a [`TileAtlas`] holding
//! every tile this level can show at one tile size, and image assembly by
//! copying tiles: the partial RGB view (§8.1) in HWC or planar CHW layout
//! and the full-grid frame (§8.3).
//!
//! A tile is a pure function of (object, highlight, agent direction), so
//! the atlas renders each once and the hot path only copies bytes. To draw
//! a new object kind, add its shapes in `draw_object` and a slot range in
//! `slot`.

use super::view::{View, AGENT_VX, AGENT_VY, VIEW, VIEW_BYTES};
use super::world::{Color, Kind, Obj, World, IDX_EMPTY, IDX_UNSEEN, SIZE};

/// Default tile size of the partial RGB view (→ 56 x 56 x 3).
pub const TILE: usize = 8;
/// Supersampling factor.
const SUPER: usize = 3;

/// Number of object slots: empty, then wall/key/ball/box x 6 colours.
const SLOTS: usize = 1 + 4 * 6;
/// Agent variants per tile: none, then directions 0..=3.
const AGENTS: usize = 5;
/// Tiles in an atlas.
pub const NUM_TILES: usize = SLOTS * 2 * AGENTS;

/// Slot of an object (0 = empty).
fn slot(obj: Option<Obj>) -> usize {
    match obj {
        None => 0,
        Some(o) => {
            let k = match o.kind {
                Kind::Wall => 0,
                Kind::Key => 1,
                Kind::Ball => 2,
                Kind::Box => 3,
            };
            1 + k * 6 + o.color.idx() as usize
        }
    }
}

/// Tile index of (object, highlight, agent direction).
#[inline]
pub fn tile_index(obj: Option<Obj>, highlight: bool, agent_dir: Option<u8>) -> usize {
    let agent = agent_dir.map_or(0, |d| 1 + (d & 3) as usize);
    (slot(obj) * 2 + highlight as usize) * AGENTS + agent
}

/// Tile index of a view cell code: hidden cells are empty and not
/// highlighted; everything visible is highlighted (§8.1).
#[inline]
fn code_tile(code: &[u8], agent: bool) -> usize {
    let (s, hl) = match code[0] {
        IDX_UNSEEN => (0, false),
        IDX_EMPTY => (0, true),
        k => {
            let ks = match k {
                2 => 0,
                5 => 1,
                6 => 2,
                7 => 3,
                _ => unreachable!("view encodings only hold level kinds, got {k}"),
            };
            (1 + ks * 6 + (code[1] as usize).min(5), true)
        }
    };
    // the agent in the partial view always points up (direction 3)
    (s * 2 + hl as usize) * AGENTS + if agent { 4 } else { 0 }
}

/// A supersampled canvas of `n x n` RGB pixels.
struct Canvas {
    n: usize,
    px: Vec<u8>,
}

impl Canvas {
    /// Sets every pixel whose centre satisfies `inside(u, w)` to `rgb`.
    fn fill(&mut self, rgb: [u8; 3], inside: impl Fn(f64, f64) -> bool) {
        let n = self.n as f64;
        for py in 0..self.n {
            let w = (py as f64 + 0.5) / n;
            for px in 0..self.n {
                let u = (px as f64 + 0.5) / n;
                if inside(u, w) {
                    let o = (py * self.n + px) * 3;
                    self.px[o..o + 3].copy_from_slice(&rgb);
                }
            }
        }
    }

    fn rect(&mut self, rgb: [u8; 3], u0: f64, u1: f64, w0: f64, w1: f64) {
        self.fill(rgb, |u, w| u0 <= u && u <= u1 && w0 <= w && w <= w1);
    }

    fn disc(&mut self, rgb: [u8; 3], cu: f64, cw: f64, r: f64) {
        self.fill(rgb, |u, w| {
            (u - cu) * (u - cu) + (w - cw) * (w - cw) <= r * r
        });
    }
}

const BLACK: [u8; 3] = [0, 0, 0];

/// Draws an object's shapes on the canvas (§8.2 step 2).
fn draw_object(c: &mut Canvas, o: Obj) {
    let rgb = o.color.rgb();
    match o.kind {
        Kind::Wall => c.rect(rgb, 0.0, 1.0, 0.0, 1.0),
        Kind::Ball => c.disc(rgb, 0.5, 0.5, 0.31),
        Kind::Box => {
            c.rect(rgb, 0.12, 0.88, 0.12, 0.88);
            c.rect(BLACK, 0.18, 0.82, 0.18, 0.82);
            c.rect(rgb, 0.16, 0.84, 0.47, 0.53);
        }
        Kind::Key => {
            c.rect(rgb, 0.50, 0.63, 0.31, 0.88);
            c.rect(rgb, 0.38, 0.50, 0.59, 0.66);
            c.rect(rgb, 0.38, 0.50, 0.81, 0.88);
            c.disc(rgb, 0.56, 0.28, 0.190);
            c.disc(BLACK, 0.56, 0.28, 0.064);
        }
    }
}

/// The agent triangle pointing in `dir`, tested by inverse rotation and
/// barycentric coordinates (§8.2 step 3).
fn draw_agent(c: &mut Canvas, dir: u8) {
    let theta = (0.5 * std::f64::consts::PI) * dir as f64;
    let (cos, sin) = ((-theta).cos(), (-theta).sin());
    let a = (0.12, 0.19);
    let b = (0.87, 0.50);
    let cc = (0.12, 0.81);
    let v0 = (cc.0 - a.0, cc.1 - a.1);
    let v1 = (b.0 - a.0, b.1 - a.1);
    let d00 = v0.0 * v0.0 + v0.1 * v0.1;
    let d01 = v0.0 * v1.0 + v0.1 * v1.1;
    let d11 = v1.0 * v1.0 + v1.1 * v1.1;
    let k = 1.0 / (d00 * d11 - d01 * d01);
    c.fill(Color::Red.rgb(), |u, w| {
        let up = 0.5 + (u - 0.5) * cos - (w - 0.5) * sin;
        let wp = 0.5 + (w - 0.5) * cos + (u - 0.5) * sin;
        let v2 = (up - a.0, wp - a.1);
        let d02 = v0.0 * v2.0 + v0.1 * v2.1;
        let d12 = v1.0 * v2.0 + v1.1 * v2.1;
        let s = (d11 * d02 - d01 * d12) * k;
        let t = (d00 * d12 - d01 * d02) * k;
        s >= 0.0 && t >= 0.0 && s + t < 1.0
    });
}

/// Renders one tile of `t x t` pixels, HWC RGB, exactly as minigrid's
/// `render_tile` (§8.2).
pub fn render_tile(obj: Option<Obj>, highlight: bool, agent_dir: Option<u8>, t: usize) -> Vec<u8> {
    let n = t * SUPER;
    let mut c = Canvas {
        n,
        px: vec![0; n * n * 3],
    };
    let grey = [100, 100, 100];
    c.rect(grey, 0.0, 0.031, 0.0, 1.0);
    c.rect(grey, 0.0, 1.0, 0.0, 0.031);
    if let Some(o) = obj {
        draw_object(&mut c, o);
    }
    if let Some(d) = agent_dir {
        draw_agent(&mut c, d);
    }
    if highlight {
        for v in c.px.iter_mut() {
            *v = (*v as f64 + 0.3 * (255 - *v) as f64) as u8;
        }
    }
    let mut out = vec![0u8; t * t * 3];
    for oy in 0..t {
        for ox in 0..t {
            for ch in 0..3 {
                let q = |k: usize, j: usize| c.px[((oy * SUPER + k) * n + ox * SUPER + j) * 3 + ch];
                let m = |k: usize| (q(k, 0) as u32 + q(k, 1) as u32 + q(k, 2) as u32) as f64 / 3.0;
                // upstream's order of means, then truncation (not rounding)
                out[(oy * t + ox) * 3 + ch] = (((m(0) + m(1)) + m(2)) / 3.0) as u8;
            }
        }
    }
    out
}

/// Every tile of the level at one tile size, in HWC and planar CHW layout.
#[derive(Clone, Debug)]
pub struct TileAtlas {
    t: usize,
    /// `NUM_TILES` tiles of `t * t * 3` bytes, HWC.
    hwc: Vec<u8>,
    /// The same tiles as 3 planes of `t * t` bytes each.
    chw: Vec<u8>,
}

impl TileAtlas {
    /// Renders all tiles at tile size `t`.
    ///
    /// # Panics
    /// If `t == 0`.
    #[track_caller]
    pub fn new(t: usize) -> TileAtlas {
        assert!(t > 0, "TileAtlas::new: tile size must be positive");
        let tb = t * t * 3;
        let mut hwc = vec![0u8; NUM_TILES * tb];
        let mut chw = vec![0u8; NUM_TILES * tb];
        let mut objs: Vec<Option<Obj>> = vec![None];
        for k in [Kind::Wall, Kind::Key, Kind::Ball, Kind::Box] {
            objs.extend(Color::ALL.map(|c| Some(Obj::new(k, c))));
        }
        for obj in objs {
            for hl in [false, true] {
                for agent in [None, Some(0), Some(1), Some(2), Some(3)] {
                    let i = tile_index(obj, hl, agent);
                    let tile = render_tile(obj, hl, agent, t);
                    hwc[i * tb..(i + 1) * tb].copy_from_slice(&tile);
                    for p in 0..t * t {
                        for ch in 0..3 {
                            chw[i * tb + ch * t * t + p] = tile[p * 3 + ch];
                        }
                    }
                }
            }
        }
        TileAtlas { t, hwc, chw }
    }

    /// Tile size in pixels.
    pub fn tile_size(&self) -> usize {
        self.t
    }

    /// Side of a rendered 7 x 7 view in pixels.
    pub fn view_px(&self) -> usize {
        VIEW * self.t
    }

    /// Bytes of one rendered view (`7t x 7t x 3`).
    pub fn view_bytes(&self) -> usize {
        self.view_px() * self.view_px() * 3
    }

    /// One tile, HWC `t x t x 3`.
    pub fn tile(&self, obj: Option<Obj>, highlight: bool, agent_dir: Option<u8>) -> &[u8] {
        let tb = self.t * self.t * 3;
        let i = tile_index(obj, highlight, agent_dir);
        &self.hwc[i * tb..(i + 1) * tb]
    }

    /// Renders the partial RGB view from its encoding as HWC
    /// `[7t, 7t, 3]` (row = pixel y), the `RGBImgPartialObsWrapper` image.
    ///
    /// # Panics
    /// If `out.len() != self.view_bytes()`, or a visible cell's kind is not
    /// one of this level's (empty, wall, key, ball, box).
    #[track_caller]
    pub fn render_view_hwc(&self, enc: &[u8; VIEW_BYTES], out: &mut [u8]) {
        assert_eq!(
            out.len(),
            self.view_bytes(),
            "render_view_hwc: output length"
        );
        let t = self.t;
        let (tb, row) = (t * t * 3, VIEW * t * 3);
        for vx in 0..VIEW {
            for vy in 0..VIEW {
                let c = vx * VIEW + vy;
                let id = code_tile(&enc[c * 3..c * 3 + 3], vx == AGENT_VX && vy == AGENT_VY);
                let tile = &self.hwc[id * tb..(id + 1) * tb];
                for r in 0..t {
                    let o = (vy * t + r) * row + vx * t * 3;
                    out[o..o + t * 3].copy_from_slice(&tile[r * t * 3..(r + 1) * t * 3]);
                }
            }
        }
    }

    /// Renders the partial RGB view as planar CHW `[3, 7t, 7t]` — the layout
    /// the network's frame stack wants, so no transpose happens later.
    ///
    /// # Panics
    /// As [`render_view_hwc`](Self::render_view_hwc).
    #[track_caller]
    pub fn render_view_chw(&self, enc: &[u8; VIEW_BYTES], out: &mut [u8]) {
        assert_eq!(
            out.len(),
            self.view_bytes(),
            "render_view_chw: output length"
        );
        // The default tile size gets a copy loop with a constant row length,
        // so each tile row is one 8-byte move instead of a memcpy call.
        if self.t == TILE {
            self.blit_chw::<TILE>(enc, out);
        } else {
            self.blit_chw_dyn(enc, out);
        }
    }

    fn blit_chw<const T: usize>(&self, enc: &[u8; VIEW_BYTES], out: &mut [u8]) {
        let (tb, side) = (T * T * 3, VIEW * T);
        for vx in 0..VIEW {
            for vy in 0..VIEW {
                let c = vx * VIEW + vy;
                let id = code_tile(&enc[c * 3..c * 3 + 3], vx == AGENT_VX && vy == AGENT_VY);
                let tile = &self.chw[id * tb..(id + 1) * tb];
                for ch in 0..3 {
                    for r in 0..T {
                        let o = ch * side * side + (vy * T + r) * side + vx * T;
                        let src: &[u8; T] =
                            tile[(ch * T + r) * T..][..T].try_into().expect("T bytes");
                        let dst: &mut [u8; T] = (&mut out[o..o + T]).try_into().expect("T bytes");
                        *dst = *src;
                    }
                }
            }
        }
    }

    fn blit_chw_dyn(&self, enc: &[u8; VIEW_BYTES], out: &mut [u8]) {
        let t = self.t;
        let (tb, side) = (t * t * 3, VIEW * t);
        for vx in 0..VIEW {
            for vy in 0..VIEW {
                let c = vx * VIEW + vy;
                let id = code_tile(&enc[c * 3..c * 3 + 3], vx == AGENT_VX && vy == AGENT_VY);
                let tile = &self.chw[id * tb..(id + 1) * tb];
                for ch in 0..3 {
                    let plane = &tile[ch * t * t..(ch + 1) * t * t];
                    for r in 0..t {
                        let o = ch * side * side + (vy * t + r) * side + vx * t;
                        out[o..o + t].copy_from_slice(&plane[r * t..(r + 1) * t]);
                    }
                }
            }
        }
    }

    /// Renders the full 7 x 7 world, HWC `[7t, 7t, 3]` (§8.3): no occlusion
    /// clearing, the agent's triangle in its true direction, the carried
    /// object not drawn, and (if `highlight`) the cells visible in the
    /// current view highlighted.
    ///
    /// # Panics
    /// If `out.len() != self.view_bytes()`.
    #[track_caller]
    pub fn render_full_hwc(&self, world: &World, highlight: bool, out: &mut [u8]) {
        assert_eq!(
            out.len(),
            self.view_bytes(),
            "render_full_hwc: output length"
        );
        let mask = if highlight {
            View::of(world).visible_world_mask()
        } else {
            [false; SIZE * SIZE]
        };
        let t = self.t;
        let (tb, row) = (t * t * 3, SIZE * t * 3);
        for (i, cell) in world.cells().iter().enumerate() {
            let (x, y) = (i % SIZE, i / SIZE);
            let agent =
                (x as i32 == world.agent.x && y as i32 == world.agent.y).then_some(world.dir);
            let id = tile_index(*cell, mask[i], agent);
            let tile = &self.hwc[id * tb..(id + 1) * tb];
            for r in 0..t {
                let o = (y * t + r) * row + x * t * 3;
                out[o..o + t * 3].copy_from_slice(&tile[r * t * 3..(r + 1) * t * 3]);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reference_values_at_tile_8() {
        // spec §8.2: empty 55 / 33 / 0, highlighted 114 / 99 / 76, wall 100 / 146
        let e = render_tile(None, false, None, 8);
        assert_eq!((e[0], e[3], e[8 * 3], e[9 * 3]), (55, 33, 33, 0));
        let h = render_tile(None, true, None, 8);
        assert_eq!((h[0], h[3], h[9 * 3]), (114, 99, 76));
        let w = render_tile(Some(Obj::WALL), false, None, 8);
        assert!(w.iter().all(|&v| v == 100));
        let wh = render_tile(Some(Obj::WALL), true, None, 8);
        assert!(wh.iter().all(|&v| v == 146));
    }

    #[test]
    fn chw_and_hwc_views_agree() {
        for t in [5, TILE] {
            chw_and_hwc_agree_at(t);
        }
    }

    fn chw_and_hwc_agree_at(t: usize) {
        let atlas = TileAtlas::new(t);
        let mut w = World::empty_room();
        w.set(
            super::super::world::Pos::new(3, 1),
            Some(Obj::new(Kind::Key, Color::Purple)),
        );
        w.dir = 3;
        let enc = View::of(&w).encoded();
        let (mut hwc, mut chw) = (vec![0; atlas.view_bytes()], vec![0; atlas.view_bytes()]);
        atlas.render_view_hwc(&enc, &mut hwc);
        atlas.render_view_chw(&enc, &mut chw);
        let s = atlas.view_px();
        for p in 0..s * s {
            for ch in 0..3 {
                assert_eq!(hwc[p * 3 + ch], chw[ch * s * s + p]);
            }
        }
    }
}
