//! The world of one PickupDist room: constants (kinds, colours, directions,
//! actions), objects, the 7 x 7 grid, the agent's pose and hands, and the
//! action dynamics (spec §1–3 and §6.1 step 3).
//!
//! Nothing here knows about missions or rewards (see `level.rs`) or about
//! observations (`view.rs`, `render.rs`). To add an object kind, add a
//! [`Kind`] variant with its index, its properties in the `impl Kind` block
//! and its picture in `render.rs`.

use anyhow::{bail, Result};

/// Side of the square grid in cells, border walls included (spec §1.6).
pub const SIZE: usize = 7;
/// Number of cells in the grid.
pub const CELLS: usize = SIZE * SIZE;

/// Object kinds that occur in PickupDist, with their `OBJECT_TO_IDX` index
/// (spec §1.1). Cells without an object are `None` in the grid; the indices
/// 0 (unseen) and 1 (empty) only appear in encodings.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[repr(u8)]
pub enum Kind {
    Wall = 2,
    Key = 5,
    Ball = 6,
    Box = 7,
}

/// Encoding index of a hidden cell in a partial view.
pub const IDX_UNSEEN: u8 = 0;
/// Encoding index of an empty cell.
pub const IDX_EMPTY: u8 = 1;
/// Index the symbolic (fully observed) view uses for the agent's cell.
pub const IDX_AGENT: u8 = 10;

impl Kind {
    /// The three kinds a distractor can have, in the spec's order.
    pub const PICKABLE: [Kind; 3] = [Kind::Key, Kind::Ball, Kind::Box];

    /// `OBJECT_TO_IDX` index.
    pub fn idx(self) -> u8 {
        self as u8
    }

    /// Kind from its index; `None` for indices that are not objects of this
    /// level (unseen, empty, floor, door, goal, lava, agent).
    pub fn from_idx(idx: u8) -> Option<Kind> {
        match idx {
            2 => Some(Kind::Wall),
            5 => Some(Kind::Key),
            6 => Some(Kind::Ball),
            7 => Some(Kind::Box),
            _ => None,
        }
    }

    /// Lower-case name as used in missions and fixtures.
    pub fn name(self) -> &'static str {
        match self {
            Kind::Wall => "wall",
            Kind::Key => "key",
            Kind::Ball => "ball",
            Kind::Box => "box",
        }
    }

    /// Kind from its name.
    pub fn from_name(name: &str) -> Option<Kind> {
        match name {
            "wall" => Some(Kind::Wall),
            "key" => Some(Kind::Key),
            "ball" => Some(Kind::Ball),
            "box" => Some(Kind::Box),
            _ => None,
        }
    }

    /// Whether the agent can pick it up.
    pub fn pickable(self) -> bool {
        self != Kind::Wall
    }

    /// Whether sight passes through it (spec §7.3).
    pub fn see_through(self) -> bool {
        self != Kind::Wall
    }
}

/// The six colours with their `COLOR_TO_IDX` index (spec §1.2).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[repr(u8)]
pub enum Color {
    Red = 0,
    Green = 1,
    Blue = 2,
    Purple = 3,
    Yellow = 4,
    Grey = 5,
}

impl Color {
    /// All colours in index order.
    pub const ALL: [Color; 6] = [
        Color::Red,
        Color::Green,
        Color::Blue,
        Color::Purple,
        Color::Yellow,
        Color::Grey,
    ];

    /// `COLOR_TO_IDX` index.
    pub fn idx(self) -> u8 {
        self as u8
    }

    /// Colour from its index.
    pub fn from_idx(idx: u8) -> Option<Color> {
        Color::ALL.get(idx as usize).copied()
    }

    /// Lower-case name.
    pub fn name(self) -> &'static str {
        match self {
            Color::Red => "red",
            Color::Green => "green",
            Color::Blue => "blue",
            Color::Purple => "purple",
            Color::Yellow => "yellow",
            Color::Grey => "grey",
        }
    }

    /// Colour from its name.
    pub fn from_name(name: &str) -> Option<Color> {
        Color::ALL.into_iter().find(|c| c.name() == name)
    }

    /// Render colour.
    pub fn rgb(self) -> [u8; 3] {
        match self {
            Color::Red => [255, 0, 0],
            Color::Green => [0, 255, 0],
            Color::Blue => [0, 0, 255],
            Color::Purple => [112, 39, 195],
            Color::Yellow => [255, 255, 0],
            Color::Grey => [100, 100, 100],
        }
    }
}

/// An object: kind and colour. Doors (the only objects with a state) do not
/// occur in this level, so every object encodes state 0.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Obj {
    pub kind: Kind,
    pub color: Color,
}

impl Obj {
    /// A grey wall.
    pub const WALL: Obj = Obj {
        kind: Kind::Wall,
        color: Color::Grey,
    };

    pub fn new(kind: Kind, color: Color) -> Obj {
        Obj { kind, color }
    }

    /// Cell code `(kind, colour, state)` (spec §3).
    pub fn code(self) -> [u8; 3] {
        [self.kind.idx(), self.color.idx(), 0]
    }
}

/// Cell code of an optional object: `(1, 0, 0)` for an empty cell.
pub fn cell_code(cell: Option<Obj>) -> [u8; 3] {
    match cell {
        Some(o) => o.code(),
        None => [IDX_EMPTY, 0, 0],
    }
}

/// Decodes a full-grid cell code (no hidden cells allowed).
///
/// # Errors
/// Unknown kind or colour, a non-zero state, or a code of a kind this level
/// does not have (doors, floor, goal, lava, agent, unseen).
pub fn decode_cell(code: [u8; 3]) -> Result<Option<Obj>> {
    if code == [IDX_EMPTY, 0, 0] {
        return Ok(None);
    }
    let Some(kind) = Kind::from_idx(code[0]) else {
        bail!(
            "cell code {code:?}: kind {} is not used by PickupDist",
            code[0]
        );
    };
    let Some(color) = Color::from_idx(code[1]) else {
        bail!("cell code {code:?}: colour {} out of range 0..=5", code[1]);
    };
    if code[2] != 0 {
        bail!("cell code {code:?}: state must be 0 for a {}", kind.name());
    }
    Ok(Some(Obj { kind, color }))
}

/// The seven actions (spec §1.5).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum Action {
    Left = 0,
    Right = 1,
    Forward = 2,
    Pickup = 3,
    Drop = 4,
    Toggle = 5,
    Done = 6,
}

impl Action {
    /// Number of actions.
    pub const COUNT: usize = 7;
    /// All actions in id order.
    pub const ALL: [Action; 7] = [
        Action::Left,
        Action::Right,
        Action::Forward,
        Action::Pickup,
        Action::Drop,
        Action::Toggle,
        Action::Done,
    ];

    /// Action from its id; `None` when `id >= 7`.
    pub fn from_id(id: usize) -> Option<Action> {
        Action::ALL.get(id).copied()
    }

    pub fn id(self) -> usize {
        self as usize
    }
}

/// A cell position; signed so that view geometry can leave the grid.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default)]
pub struct Pos {
    pub x: i32,
    pub y: i32,
}

impl Pos {
    pub const fn new(x: i32, y: i32) -> Pos {
        Pos { x, y }
    }

    /// Whether the position lies inside the 7 x 7 grid.
    pub fn in_grid(self) -> bool {
        (0..SIZE as i32).contains(&self.x) && (0..SIZE as i32).contains(&self.y)
    }

    /// Whether the position lies in the room interior (1..=5 on both axes).
    pub fn interior(self) -> bool {
        (1..SIZE as i32 - 1).contains(&self.x) && (1..SIZE as i32 - 1).contains(&self.y)
    }

    /// The neighbouring cell in direction `dir`.
    pub fn step(self, dir: u8) -> Pos {
        let [dx, dy] = dir_vec(dir);
        Pos::new(self.x + dx, self.y + dy)
    }
}

/// Forward vector of a direction: 0 east, 1 south, 2 west, 3 north (§1.4).
pub fn dir_vec(dir: u8) -> [i32; 2] {
    match dir & 3 {
        0 => [1, 0],
        1 => [0, 1],
        2 => [-1, 0],
        _ => [0, -1],
    }
}

/// The world: grid cells, agent pose, carried object and step counter.
///
/// The agent is not stored in the grid; its own cell is always empty.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct World {
    /// Row-major cells, index `y * SIZE + x`.
    cells: [Option<Obj>; CELLS],
    /// Agent cell (always in the interior).
    pub agent: Pos,
    /// Agent direction 0..=3.
    pub dir: u8,
    /// What the agent holds.
    pub carrying: Option<Obj>,
    /// Steps taken since reset.
    pub step_count: u32,
}

impl World {
    /// An empty room: walls on the border ring, nothing inside, agent at
    /// the centre facing east.
    pub fn empty_room() -> World {
        let mut cells = [None; CELLS];
        for i in 0..SIZE {
            for (x, y) in [(i, 0), (i, SIZE - 1), (0, i), (SIZE - 1, i)] {
                cells[y * SIZE + x] = Some(Obj::WALL);
            }
        }
        World {
            cells,
            agent: Pos::new(3, 3),
            dir: 0,
            carrying: None,
            step_count: 0,
        }
    }

    /// Content of a cell; cells outside the grid read as grey walls (§7.2).
    #[inline]
    pub fn get(&self, p: Pos) -> Option<Obj> {
        if p.in_grid() {
            self.cells[p.y as usize * SIZE + p.x as usize]
        } else {
            Some(Obj::WALL)
        }
    }

    /// Sets a cell.
    ///
    /// # Panics
    /// If `p` is outside the grid.
    #[track_caller]
    pub fn set(&mut self, p: Pos, cell: Option<Obj>) {
        assert!(p.in_grid(), "World::set: {p:?} outside the 7x7 grid");
        self.cells[p.y as usize * SIZE + p.x as usize] = cell;
    }

    /// The cell in front of the agent.
    pub fn front(&self) -> Pos {
        self.agent.step(self.dir)
    }

    /// Encodes the full grid in the fixtures' byte order: cell (x, y) at
    /// byte offset `(x * 7 + y) * 3` (spec §3, §12).
    pub fn encode_grid(&self) -> [u8; CELLS * 3] {
        let mut out = [0u8; CELLS * 3];
        for x in 0..SIZE {
            for y in 0..SIZE {
                let o = (x * SIZE + y) * 3;
                out[o..o + 3].copy_from_slice(&cell_code(self.cells[y * SIZE + x]));
            }
        }
        out
    }

    /// Builds the grid part of a world from its x-major encoding.
    ///
    /// # Errors
    /// Wrong length or an invalid cell code (the message names the cell).
    pub fn decode_grid(bytes: &[u8]) -> Result<[Option<Obj>; CELLS]> {
        if bytes.len() != CELLS * 3 {
            bail!("grid has {} bytes, expected {}", bytes.len(), CELLS * 3);
        }
        let mut cells = [None; CELLS];
        for x in 0..SIZE {
            for y in 0..SIZE {
                let o = (x * SIZE + y) * 3;
                let code = [bytes[o], bytes[o + 1], bytes[o + 2]];
                cells[y * SIZE + x] = decode_cell(code)
                    .map_err(|e| anyhow::anyhow!("grid cell (x={x}, y={y}): {e}"))?;
            }
        }
        Ok(cells)
    }

    /// Replaces all cells.
    pub fn set_cells(&mut self, cells: [Option<Obj>; CELLS]) {
        self.cells = cells;
    }

    /// All cells, row-major (`y * 7 + x`).
    pub fn cells(&self) -> &[Option<Obj>; CELLS] {
        &self.cells
    }

    /// Applies one action's effect on the world (spec §6.1 step 3). The
    /// step counter, reward and instruction check are the level's business.
    pub fn apply(&mut self, action: Action) {
        let f = self.front();
        let c = self.get(f);
        match action {
            Action::Left => self.dir = (self.dir + 3) & 3,
            Action::Right => self.dir = (self.dir + 1) & 3,
            Action::Forward => {
                if c.is_none() {
                    self.agent = f;
                }
            }
            Action::Pickup => {
                if let Some(o) = c {
                    if o.kind.pickable() && self.carrying.is_none() {
                        self.carrying = Some(o);
                        self.set(f, None);
                    }
                }
            }
            Action::Drop => {
                if c.is_none() && self.carrying.is_some() {
                    let held = self.carrying.take();
                    self.set(f, held);
                }
            }
            Action::Toggle => {
                // A box holds nothing in this level, so toggling deletes it.
                if matches!(c, Some(o) if o.kind == Kind::Box) {
                    self.set(f, None);
                }
            }
            Action::Done => {}
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grid_encoding_round_trips() {
        let mut w = World::empty_room();
        w.set(Pos::new(2, 1), Some(Obj::new(Kind::Key, Color::Blue)));
        let enc = w.encode_grid();
        // cell (2, 1) is at byte (2 * 7 + 1) * 3
        assert_eq!(&enc[45..48], &[5, 2, 0]);
        let cells = World::decode_grid(&enc).expect("valid encoding");
        assert_eq!(&cells, w.cells());
    }

    #[test]
    fn pickup_drop_toggle() {
        let mut w = World::empty_room();
        w.set(Pos::new(4, 3), Some(Obj::new(Kind::Box, Color::Red)));
        w.apply(Action::Forward); // blocked by the box
        assert_eq!(w.agent, Pos::new(3, 3));
        w.apply(Action::Pickup);
        assert_eq!(w.carrying, Some(Obj::new(Kind::Box, Color::Red)));
        w.apply(Action::Drop);
        assert_eq!(w.carrying, None);
        w.apply(Action::Toggle);
        assert_eq!(w.get(Pos::new(4, 3)), None);
        w.apply(Action::Left);
        assert_eq!(w.dir, 3);
    }
}
