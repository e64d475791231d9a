//! Random level generation for one reset (spec §4.1), driven by an RNG the
//! caller passes in (the port matches upstream's distribution, not numpy's
//! stream, §4.4). `tests/suite/env_generator.rs` checks the histograms against
//! `generation_stats.json`.
//!
//! To change the level (more objects, another room size), change the
//! constants here and re-check the statistics test.

use super::level::PickupDist;
use super::mission::{Description, SelectBy};
use super::world::{Color, Kind, Obj, Pos, World, SIZE};
use rand::Rng;

/// Distractors per episode.
pub const NUM_OBJECTS: usize = 5;

/// Colours in the order upstream draws them from (sorted names, §1.2).
const COLORS_SORTED: [Color; 6] = [
    Color::Blue,
    Color::Green,
    Color::Grey,
    Color::Purple,
    Color::Red,
    Color::Yellow,
];

/// Generates a fresh PickupDist episode (lenient, or Debug with `strict`).
pub fn generate<R: Rng + ?Sized>(rng: &mut R, strict: bool) -> PickupDist {
    let mut world = World::empty_room();
    // Objects avoid the provisional agent cell and its 4 neighbours (§4.1.3).
    let centre = Pos::new(3, 3);
    let mut placed = [Obj::WALL; NUM_OBJECTS];
    let mut n = 0;
    while n < NUM_OBJECTS {
        let color = COLORS_SORTED[rng.random_range(0..6)];
        let kind = Kind::PICKABLE[rng.random_range(0..3)];
        let obj = Obj::new(kind, color);
        if placed[..n].contains(&obj) {
            continue;
        }
        loop {
            let p = Pos::new(
                rng.random_range(0..SIZE as i32),
                rng.random_range(0..SIZE as i32),
            );
            let dist = (p.x - centre.x).abs() + (p.y - centre.y).abs();
            if world.get(p).is_none() && dist >= 2 {
                world.set(p, Some(obj));
                break;
            }
        }
        placed[n] = obj;
        n += 1;
    }
    // The agent never starts facing an object (§4.1.4).
    loop {
        let p = Pos::new(
            rng.random_range(1..SIZE as i32 - 1),
            rng.random_range(1..SIZE as i32 - 1),
        );
        if world.get(p).is_some() {
            continue;
        }
        let dir = rng.random_range(0..4u8);
        if world.get(p.step(dir)).is_none_or(|o| o.kind == Kind::Wall) {
            world.agent = p;
            world.dir = dir;
            break;
        }
    }
    let target = placed[rng.random_range(0..NUM_OBJECTS)];
    let mode = SelectBy::ALL[rng.random_range(0..3)];
    PickupDist::new(world, Description::of(target, mode), strict)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn layouts_are_valid_and_seeded() {
        let mut a = ChaCha8Rng::seed_from_u64(7);
        let mut b = ChaCha8Rng::seed_from_u64(7);
        for _ in 0..200 {
            let (ea, eb) = (generate(&mut a, false), generate(&mut b, false));
            assert_eq!(ea.world, eb.world);
            let objs: Vec<Obj> = ea
                .world
                .cells()
                .iter()
                .flatten()
                .filter(|o| o.kind != Kind::Wall)
                .copied()
                .collect();
            assert_eq!(objs.len(), NUM_OBJECTS);
            let front = ea.world.get(ea.world.front());
            assert!(front.is_none_or(|o| o.kind == Kind::Wall));
            assert!(!ea.mission.desc.matching_positions(&ea.world).is_empty());
            // round trip through the layout loader
            let back =
                PickupDist::from_layout(&ea.layout(), false).expect("generated layout loads");
            assert_eq!(back.world, ea.world);
        }
    }
}
