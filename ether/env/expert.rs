//! A privileged expert that always solves lenient PickupDist (spec §10.2):
//! breadth-first search over poses (x, y, dir) with left/right/forward to a
//! pose facing a matching object; if every target is walled in by other
//! objects, pick up one blocker, drop it where a target stays reachable,
//! then fetch the target. One blocker always suffices in this level.
//!
//! [`plan`] is a pure function of the state; [`Expert`] replays a plan and
//! replans when it runs out. To add a behaviour (e.g. exploration without
//! privileged state), write a new policy beside this one.

use super::level::PickupDist;
use super::mission::Description;
use super::world::{Action, Obj, Pos, World, SIZE};
use std::collections::VecDeque;

/// A pose: cell and direction.
type Pose = (Pos, u8);

fn pose_index((p, d): Pose) -> usize {
    (p.y as usize * SIZE + p.x as usize) * 4 + d as usize
}

fn front((p, d): Pose) -> Pos {
    p.step(d)
}

/// Shortest action sequence (left/right/forward, forward only into empty
/// cells) from `start` to the first dequeued pose satisfying `goal`,
/// together with that pose.
fn bfs(w: &World, start: Pose, goal: impl Fn(Pose) -> bool) -> Option<(Vec<Action>, Pose)> {
    let mut parent: [Option<(usize, Action)>; SIZE * SIZE * 4] = [None; SIZE * SIZE * 4];
    let mut seen = [false; SIZE * SIZE * 4];
    let mut poses = [(Pos::default(), 0u8); SIZE * SIZE * 4];
    let mut queue = VecDeque::with_capacity(SIZE * SIZE * 4);
    let s = pose_index(start);
    seen[s] = true;
    poses[s] = start;
    queue.push_back(start);
    while let Some(pose) = queue.pop_front() {
        let i = pose_index(pose);
        if goal(pose) {
            let mut path = Vec::new();
            let mut j = i;
            while let Some((pj, a)) = parent[j] {
                path.push(a);
                j = pj;
            }
            path.reverse();
            return Some((path, pose));
        }
        let (p, d) = pose;
        let next = [
            (Action::Left, (p, (d + 3) & 3)),
            (Action::Right, (p, (d + 1) & 3)),
            (Action::Forward, (p.step(d), d)),
        ];
        for (a, n) in next {
            if a == Action::Forward && w.get(n.0).is_some() {
                continue;
            }
            let k = pose_index(n);
            if !seen[k] {
                seen[k] = true;
                poses[k] = n;
                parent[k] = Some((i, a));
                queue.push_back(n);
            }
        }
    }
    None
}

/// Whether the pose faces a pickable object matching `d`.
fn faces_target(w: &World, d: &Description, pose: Pose) -> bool {
    w.get(front(pose))
        .is_some_and(|o| o.kind.pickable() && d.matches(o))
}

/// Path to face a target, then `pickup`.
fn fetch(w: &World, d: &Description, start: Pose) -> Option<Vec<Action>> {
    let (mut path, _) = bfs(w, start, |p| faces_target(w, d, p))?;
    path.push(Action::Pickup);
    Some(path)
}

/// With `held` in hand (already removed from `w`): walk to a pose whose
/// front cell is empty and where, once `held` is dropped there, a target
/// can still be faced; drop, fetch. Shortest such plan.
fn drop_then_fetch(w: &World, d: &Description, start: Pose, held: Obj) -> Option<Vec<Action>> {
    let mut best: Option<Vec<Action>> = None;
    // Enumerate reachable poses in BFS order by asking for each in turn;
    // at most 100 interior poses, so the quadratic cost is small.
    for y in 1..SIZE as i32 - 1 {
        for x in 1..SIZE as i32 - 1 {
            for dir in 0..4u8 {
                let q = (Pos::new(x, y), dir);
                let f = front(q);
                if w.get(q.0).is_some() || w.get(f).is_some() {
                    continue;
                }
                let Some((to_q, _)) = bfs(w, start, |p| p == q) else {
                    continue;
                };
                if best.as_ref().is_some_and(|b| to_q.len() + 2 >= b.len()) {
                    continue;
                }
                let mut w2 = w.clone();
                w2.set(f, Some(held));
                let Some(rest) = fetch(&w2, d, q) else {
                    continue;
                };
                let mut plan = to_q;
                plan.push(Action::Drop);
                plan.extend(rest);
                if best.as_ref().is_none_or(|b| plan.len() < b.len()) {
                    best = Some(plan);
                }
            }
        }
    }
    best
}

/// The expert's full plan from the current state: the actions that end
/// with a successful pickup. `None` when no plan exists (strict mode with
/// a walled-in target, or the target was destroyed by `toggle`).
pub fn plan(env: &PickupDist) -> Option<Vec<Action>> {
    let w = &env.world;
    let d = &env.mission.desc;
    let start = (w.agent, w.dir);
    if let Some(held) = w.carrying {
        // Lenient mode after a wrong pickup: put it down somewhere harmless.
        return (!env.strict)
            .then(|| drop_then_fetch(w, d, start, held))
            .flatten();
    }
    if let Some(p) = fetch(w, d, start) {
        return Some(p);
    }
    if env.strict {
        return None; // moving a blocker is a (failing) wrong pickup there
    }
    let mut best: Option<Vec<Action>> = None;
    for x in 0..SIZE as i32 {
        for y in 0..SIZE as i32 {
            let b = Pos::new(x, y);
            let Some(obj) = w.get(b).filter(|o| o.kind.pickable() && !d.matches(*o)) else {
                continue;
            };
            let Some((mut p, pose_b)) = bfs(w, start, |q| front(q) == b) else {
                continue;
            };
            let mut w2 = w.clone();
            w2.set(b, None);
            let Some(rest) = drop_then_fetch(&w2, d, pose_b, obj) else {
                continue;
            };
            p.push(Action::Pickup);
            p.extend(rest);
            if best.as_ref().is_none_or(|bp| p.len() < bp.len()) {
                best = Some(p);
            }
        }
    }
    best
}

/// A policy that follows [`plan`], replanning whenever its plan runs out.
#[derive(Clone, Debug, Default)]
pub struct Expert {
    queue: VecDeque<Action>,
}

impl Expert {
    pub fn new() -> Expert {
        Expert::default()
    }

    /// Forgets the current plan (call at every reset).
    pub fn reset(&mut self) {
        self.queue.clear();
    }

    /// The next action; `Done` (a no-op) when no plan exists.
    pub fn act(&mut self, env: &PickupDist) -> Action {
        if self.queue.is_empty() {
            self.queue.extend(plan(env).unwrap_or_default());
        }
        self.queue.pop_front().unwrap_or(Action::Done)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::world::{Color, Kind};

    #[test]
    fn moves_a_blocker() {
        // target red ball in the corner (1, 1), walled in by two boxes
        let mut w = World::empty_room();
        w.set(Pos::new(1, 1), Some(Obj::new(Kind::Ball, Color::Red)));
        w.set(Pos::new(2, 1), Some(Obj::new(Kind::Box, Color::Blue)));
        w.set(Pos::new(1, 2), Some(Obj::new(Kind::Box, Color::Green)));
        let d = Description::of(Obj::new(Kind::Ball, Color::Red), crate::env::SelectBy::Both);
        let mut env = PickupDist::new(w, d, false);
        let p = plan(&env).expect("one blocker suffices");
        let mut last = None;
        for a in p {
            last = Some(env.step(a));
        }
        let r = last.expect("non-empty plan");
        assert!(r.terminated && r.reward > 0.0);
    }
}
