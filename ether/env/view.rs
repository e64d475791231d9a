//! Observations that are not pixels: the egocentric 7 x 7 partial view with
//! occlusion and its `(kind, colour, state)` encoding (spec §7), and the
//! fully observed `SymbolicObsWrapper` array (spec §9).
//!
//! View cells are indexed `vx * 7 + vy` (vx left→right as the agent sees
//! it, vy far→near; the agent sits at (3, 6)), the byte order the fixtures
//! use. Pixels are drawn from the encoding in `render.rs`.

use super::world::{cell_code, dir_vec, Obj, Pos, World, IDX_AGENT, IDX_UNSEEN, SIZE};

/// Side of the view in cells.
pub const VIEW: usize = 7;
/// Bytes of an encoded view (7 x 7 x 3).
pub const VIEW_BYTES: usize = VIEW * VIEW * 3;
/// Agent cell in view coordinates.
pub const AGENT_VX: usize = 3;
pub const AGENT_VY: usize = 6;

/// The partial view after occlusion clearing and carried-object insertion.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct View {
    /// Content per view cell (`vx * 7 + vy`); hidden cells are `None`.
    pub cells: [Option<Obj>; VIEW * VIEW],
    /// Visibility per view cell.
    pub visible: [bool; VIEW * VIEW],
    /// World position per view cell (may lie outside the grid).
    pub world_pos: [Pos; VIEW * VIEW],
}

impl View {
    /// Extracts the view of `world` (spec §7.2–7.4).
    pub fn of(world: &World) -> View {
        let [fx, fy] = dir_vec(world.dir);
        let (rx, ry) = (-fy, fx);
        let mut cells = [None; VIEW * VIEW];
        let mut world_pos = [Pos::default(); VIEW * VIEW];
        for vx in 0..VIEW {
            for vy in 0..VIEW {
                let (a, b) = ((VIEW - 1 - vy) as i32, vx as i32 - AGENT_VX as i32);
                let p = Pos::new(
                    world.agent.x + fx * a + rx * b,
                    world.agent.y + fy * a + ry * b,
                );
                world_pos[vx * VIEW + vy] = p;
                cells[vx * VIEW + vy] = world.get(p);
            }
        }
        let visible = visibility(&cells);
        for i in 0..VIEW * VIEW {
            if !visible[i] {
                cells[i] = None;
            }
        }
        cells[AGENT_VX * VIEW + AGENT_VY] = world.carrying;
        View {
            cells,
            visible,
            world_pos,
        }
    }

    /// The 7 x 7 x 3 encoding (`(vx * 7 + vy) * 3 + c`), hidden = (0, 0, 0).
    pub fn encode(&self, out: &mut [u8; VIEW_BYTES]) {
        for i in 0..VIEW * VIEW {
            let code = if self.visible[i] {
                cell_code(self.cells[i])
            } else {
                [IDX_UNSEEN, 0, 0]
            };
            out[i * 3..i * 3 + 3].copy_from_slice(&code);
        }
    }

    /// Convenience: the encoding as a new array.
    pub fn encoded(&self) -> [u8; VIEW_BYTES] {
        let mut out = [0; VIEW_BYTES];
        self.encode(&mut out);
        out
    }

    /// World cells visible in this view, as a row-major (`y * 7 + x`) mask
    /// (spec §8.3: what the full-grid frame highlights).
    pub fn visible_world_mask(&self) -> [bool; SIZE * SIZE] {
        let mut mask = [false; SIZE * SIZE];
        for i in 0..VIEW * VIEW {
            let p = self.world_pos[i];
            if self.visible[i] && p.in_grid() {
                mask[p.y as usize * SIZE + p.x as usize] = true;
            }
        }
        mask
    }
}

/// Occlusion on the raw view grid (spec §7.3): sight spreads from the
/// agent's cell through see-through cells, row by row towards the far end.
fn visibility(g: &[Option<Obj>; VIEW * VIEW]) -> [bool; VIEW * VIEW] {
    let idx = |vx: usize, vy: usize| vx * VIEW + vy;
    let clear = |c: Option<Obj>| c.is_none_or(|o| o.kind.see_through());
    let mut vis = [false; VIEW * VIEW];
    vis[idx(AGENT_VX, AGENT_VY)] = true;
    for vy in (0..VIEW).rev() {
        for vx in 0..VIEW - 1 {
            if vis[idx(vx, vy)] && clear(g[idx(vx, vy)]) {
                vis[idx(vx + 1, vy)] = true;
                if vy > 0 {
                    vis[idx(vx + 1, vy - 1)] = true;
                    vis[idx(vx, vy - 1)] = true;
                }
            }
        }
        for vx in (1..VIEW).rev() {
            if vis[idx(vx, vy)] && clear(g[idx(vx, vy)]) {
                vis[idx(vx - 1, vy)] = true;
                if vy > 0 {
                    vis[idx(vx - 1, vy - 1)] = true;
                    vis[idx(vx, vy - 1)] = true;
                }
            }
        }
    }
    vis
}

/// The `SymbolicObsWrapper` image, flattened `[x][y][c]` (spec §9):
/// c0 = x, c1 = y, c2 = kind index, −1 for empty, 10 at the agent.
///
/// `transposed_2_1_1` reproduces minigrid 2.1.1, where channel 2 of entry
/// `[a][b]` holds world cell (x = b, y = a) (only the agent marker is placed
/// at the true `[x][y]`).
pub fn symbolic_full(world: &World, transposed_2_1_1: bool) -> [i64; SIZE * SIZE * 3] {
    let mut out = [0i64; SIZE * SIZE * 3];
    for x in 0..SIZE {
        for y in 0..SIZE {
            let (cx, cy) = if transposed_2_1_1 { (y, x) } else { (x, y) };
            let kind = world
                .get(Pos::new(cx as i32, cy as i32))
                .map_or(-1, |o| o.kind.idx() as i64);
            let o = (x * SIZE + y) * 3;
            out[o] = x as i64;
            out[o + 1] = y as i64;
            out[o + 2] = kind;
        }
    }
    let a = (world.agent.x as usize * SIZE + world.agent.y as usize) * 3;
    out[a + 2] = IDX_AGENT as i64;
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::world::{Color, Kind};

    #[test]
    fn wall_blocks_sight_but_is_visible() {
        let mut w = World::empty_room();
        w.agent = Pos::new(1, 3);
        w.dir = 2; // facing the west wall, which is the front cell
        let v = View::of(&w);
        assert!(v.visible[AGENT_VX * VIEW + 5]);
        assert_eq!(v.cells[AGENT_VX * VIEW + 5], Some(Obj::WALL));
        // beyond the wall: outside the grid and hidden
        assert!(!v.visible[AGENT_VX * VIEW + 4]);
    }

    #[test]
    fn symbolic_full_and_its_2_1_1_transposed_form() {
        let mut w = World::empty_room();
        w.set(Pos::new(1, 2), Some(Obj::new(Kind::Box, Color::Red)));
        w.agent = Pos::new(4, 1);
        let at = |a: &[i64], x: usize, y: usize| a[(x * SIZE + y) * 3 + 2];
        let s = symbolic_full(&w, false);
        assert_eq!(
            (at(&s, 1, 2), at(&s, 2, 1), at(&s, 4, 1), at(&s, 3, 3)),
            (7, -1, 10, -1)
        );
        assert_eq!((s[(SIZE + 2) * 3], s[(SIZE + 2) * 3 + 1]), (1, 2));
        let t = symbolic_full(&w, true);
        // kinds transposed, agent marker at its true [x][y]
        assert_eq!((at(&t, 2, 1), at(&t, 1, 2), at(&t, 4, 1)), (7, -1, 10));
    }

    #[test]
    fn carried_object_sits_in_the_agent_cell() {
        let mut w = World::empty_room();
        w.carrying = Some(Obj::new(Kind::Ball, Color::Blue));
        let enc = View::of(&w).encoded();
        let o = (AGENT_VX * VIEW + AGENT_VY) * 3;
        assert_eq!(&enc[o..o + 3], &[6, 2, 0]);
    }
}
