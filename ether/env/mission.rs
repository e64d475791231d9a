//! The instruction: an object description (kind and/or colour), its
//! matching set in a grid, the mission string and its parser (spec §5).
//!
//! The verifier lives in `level.rs`; this file only describes objects. To
//! support another instruction family, add a sibling type here rather than
//! growing [`Description`].

use super::world::{Color, Kind, Obj, World, SIZE};
use anyhow::{bail, Result};

/// How the target is described (spec §4.1 step 6).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum SelectBy {
    /// Kind only.
    Type,
    /// Colour only.
    Color,
    /// Kind and colour.
    Both,
}

impl SelectBy {
    pub const ALL: [SelectBy; 3] = [SelectBy::Type, SelectBy::Color, SelectBy::Both];

    pub fn name(self) -> &'static str {
        match self {
            SelectBy::Type => "type",
            SelectBy::Color => "color",
            SelectBy::Both => "both",
        }
    }
}

/// An object description D = (kind or any, colour or any).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Description {
    pub kind: Option<Kind>,
    pub color: Option<Color>,
}

impl Description {
    /// Describes `target` in the given mode.
    pub fn of(target: Obj, mode: SelectBy) -> Description {
        Description {
            kind: (mode != SelectBy::Color).then_some(target.kind),
            color: (mode != SelectBy::Type).then_some(target.color),
        }
    }

    /// Whether `obj` fits the description (walls included: a grey-only
    /// description matches walls).
    #[inline]
    pub fn matches(&self, obj: Obj) -> bool {
        self.kind.is_none_or(|k| k == obj.kind) && self.color.is_none_or(|c| c == obj.color)
    }

    /// |M(D)| including walls: decides the article (spec §5.1).
    pub fn count_matches(&self, world: &World) -> usize {
        world
            .cells()
            .iter()
            .flatten()
            .filter(|o| self.matches(**o))
            .count()
    }

    /// Positions of the pickable objects matching D, column by column
    /// (x outer, y inner) as upstream scans the grid.
    pub fn matching_positions(&self, world: &World) -> Vec<[i32; 2]> {
        let mut out = Vec::new();
        for x in 0..SIZE as i32 {
            for y in 0..SIZE as i32 {
                if let Some(o) = world.get(super::world::Pos::new(x, y)) {
                    if o.kind.pickable() && self.matches(o) {
                        out.push([x, y]);
                    }
                }
            }
        }
        out
    }

    /// The mission string for this description given |M(D)| (spec §5.2).
    pub fn mission(&self, num_matching: usize) -> String {
        let article = if num_matching == 1 { "the" } else { "a" };
        let noun = match (self.color, self.kind) {
            (Some(c), Some(k)) => format!("{} {}", c.name(), k.name()),
            (None, Some(k)) => k.name().to_string(),
            (Some(c), None) => format!("{} object", c.name()),
            (None, None) => "object".to_string(),
        };
        format!("pick up {article} {noun}")
    }

    /// Parses a mission string back into D and the article's claim
    /// (`true` for "the") (spec §5.3).
    ///
    /// # Errors
    /// Any string outside the grammar of §5.2.
    pub fn parse(mission: &str) -> Result<(Description, bool)> {
        let words: Vec<&str> = mission.split(' ').collect();
        if words.len() < 4 || words[0] != "pick" || words[1] != "up" {
            bail!("mission {mission:?} does not start with \"pick up <article> \"");
        }
        let unique = match words[2] {
            "the" => true,
            "a" => false,
            other => bail!("mission {mission:?}: article {other:?} is neither \"the\" nor \"a\""),
        };
        let (color, noun) = match &words[3..] {
            [noun] => (None, *noun),
            [c, noun] => match Color::from_name(c) {
                Some(c) => (Some(c), *noun),
                None => bail!("mission {mission:?}: unknown colour {c:?}"),
            },
            _ => bail!("mission {mission:?}: expected [colour] noun after the article"),
        };
        let kind = match noun {
            "object" => None,
            n => match Kind::from_name(n) {
                Some(k) if k.pickable() => Some(k),
                _ => bail!("mission {mission:?}: unknown noun {n:?}"),
            },
        };
        Ok((Description { kind, color }, unique))
    }
}

/// A mission: description, |M(D)| incl. walls (fixed at reset) and text.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Mission {
    pub desc: Description,
    /// |M(D)| including walls, computed on the reset grid.
    pub num_matching: usize,
    /// The mission string.
    pub text: String,
}

impl Mission {
    /// Computes M(D) on the world's current grid and builds the string.
    pub fn new(desc: Description, world: &World) -> Mission {
        let num_matching = desc.count_matches(world);
        Mission {
            desc,
            num_matching,
            text: desc.mission(num_matching),
        }
    }

    /// Every mission string this level can produce (35 of them, §5.2).
    pub fn all_strings() -> Vec<String> {
        let mut out = Vec::new();
        for k in Kind::PICKABLE {
            for c in Color::ALL {
                out.push(format!("pick up the {} {}", c.name(), k.name()));
            }
            out.push(format!("pick up the {}", k.name()));
            out.push(format!("pick up a {}", k.name()));
        }
        for c in Color::ALL {
            if c != Color::Grey {
                out.push(format!("pick up the {} object", c.name()));
            }
            out.push(format!("pick up a {} object", c.name()));
        }
        out.sort();
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn all_missions_parse_and_render_back() {
        let all = Mission::all_strings();
        assert_eq!(all.len(), 35);
        for m in &all {
            let (d, unique) = Description::parse(m).expect("grammar");
            assert_eq!(&d.mission(if unique { 1 } else { 2 }), m);
        }
    }

    #[test]
    fn grey_matches_walls() {
        let w = World::empty_room();
        let d = Description {
            kind: None,
            color: Some(Color::Grey),
        };
        assert_eq!(d.count_matches(&w), 24);
        assert!(d.matching_positions(&w).is_empty());
    }
}
