//! Binary snapshot of the actor-side state a checkpoint needs for an exact
//! resume: the replay buffer (sequences + priorities), each actor's sequence
//! deque and running-episode buffer, and the actors' recurrent states.
//!
//! Format: little-endian, a magic tag, then counts followed by records; every
//! read checks lengths, so a truncated or corrupt file is an error naming
//! the file, never a panic. The envs are not in here: they are rebuilt by
//! re-stepping them with the logged actions (`actions.bin`).
//! To add a field: write it in [`write_snapshot`], read it in the same
//! position in [`read_snapshot`], and bump [`MAGIC`].

use super::replay::{Replay, Sequence, SequenceDeque, Transition, GOAL_LEN};
use anyhow::{bail, Context, Result};
use std::collections::VecDeque;
use std::path::Path;

/// File tag and version.
pub const MAGIC: &[u8; 8] = b"R2D2SNP1";

/// What [`read_snapshot`] returns.
pub struct Snapshot {
    pub replay_slots: Vec<Option<Sequence>>,
    pub priorities: Vec<f64>,
    pub replay_next: usize,
    pub max_priority: f64,
    pub deques: Vec<(VecDeque<Transition>, usize, bool)>,
    pub episodes: Vec<Vec<Transition>>,
    pub h: Vec<f32>,
    pub c: Vec<f32>,
}

pub(crate) fn put_u64(o: &mut Vec<u8>, v: u64) {
    o.extend_from_slice(&v.to_le_bytes());
}

pub(crate) fn put_f32s(o: &mut Vec<u8>, v: &[f32]) {
    put_u64(o, v.len() as u64);
    for x in v {
        o.extend_from_slice(&x.to_le_bytes());
    }
}

pub(crate) fn put_transition(o: &mut Vec<u8>, t: &Transition) {
    put_u64(o, t.obs.len() as u64);
    o.extend_from_slice(&t.obs);
    o.extend_from_slice(&t.goal);
    o.push(t.prev_action);
    o.extend_from_slice(&t.prev_reward.to_le_bytes());
    o.push(t.action);
    o.extend_from_slice(&t.reward.to_le_bytes());
    o.push(t.done as u8);
    put_f32s(o, &t.state_h);
    put_f32s(o, &t.state_c);
}

pub(crate) fn put_transitions<'a>(
    o: &mut Vec<u8>,
    ts: impl ExactSizeIterator<Item = &'a Transition>,
) {
    put_u64(o, ts.len() as u64);
    for t in ts {
        put_transition(o, t);
    }
}

/// Write the snapshot to `path` atomically (temporary file + rename).
///
/// # Errors
/// If the file cannot be written.
pub fn write_snapshot(
    path: &Path,
    replay: &Replay,
    deques: &[SequenceDeque],
    episodes: &[Vec<Transition>],
    h: &[f32],
    c: &[f32],
) -> Result<()> {
    let mut o = Vec::new();
    o.extend_from_slice(MAGIC);
    let (slots, next, max_p) = replay.parts();
    put_u64(&mut o, slots.len() as u64);
    for (i, s) in slots.iter().enumerate() {
        o.extend_from_slice(&replay.priority(i).to_le_bytes());
        match s {
            None => o.push(0),
            Some(seq) => {
                o.push(1);
                put_transitions(&mut o, seq.steps.iter());
            }
        }
    }
    put_u64(&mut o, next as u64);
    o.extend_from_slice(&max_p.to_le_bytes());
    put_u64(&mut o, deques.len() as u64);
    for d in deques {
        let (buf, since, once) = d.parts();
        put_transitions(&mut o, buf.iter());
        put_u64(&mut o, since as u64);
        o.push(once as u8);
    }
    put_u64(&mut o, episodes.len() as u64);
    for e in episodes {
        put_transitions(&mut o, e.iter());
    }
    put_f32s(&mut o, h);
    put_f32s(&mut o, c);
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, &o).with_context(|| format!("cannot write {}", tmp.display()))?;
    std::fs::rename(&tmp, path).with_context(|| format!("cannot write {}", path.display()))?;
    Ok(())
}

/// A bounds-checked reader over the snapshot bytes (also used by the
/// reader of the hindsight agents' old `her.bin`, `her/persist.rs`).
pub(crate) struct Reader<'a> {
    b: &'a [u8],
    at: usize,
}

impl<'a> Reader<'a> {
    pub(crate) fn new(b: &'a [u8]) -> Self {
        Self { b, at: 0 }
    }
    /// An error unless every byte was read.
    pub(crate) fn finish(&self) -> Result<()> {
        if self.at != self.b.len() {
            bail!("{} trailing bytes", self.b.len() - self.at);
        }
        Ok(())
    }
}

impl Reader<'_> {
    pub(crate) fn take(&mut self, n: usize) -> Result<&[u8]> {
        if self.b.len() - self.at < n {
            bail!("truncated at byte {}", self.at);
        }
        let s = &self.b[self.at..self.at + n];
        self.at += n;
        Ok(s)
    }
    pub(crate) fn u8(&mut self) -> Result<u8> {
        Ok(self.take(1)?[0])
    }
    pub(crate) fn u64(&mut self) -> Result<u64> {
        Ok(u64::from_le_bytes(
            self.take(8)?.try_into().expect("8 bytes"),
        ))
    }
    pub(crate) fn f32(&mut self) -> Result<f32> {
        Ok(f32::from_le_bytes(
            self.take(4)?.try_into().expect("4 bytes"),
        ))
    }
    pub(crate) fn f64(&mut self) -> Result<f64> {
        Ok(f64::from_le_bytes(
            self.take(8)?.try_into().expect("8 bytes"),
        ))
    }
    /// A count that must fit in the remaining bytes at `min_size` each.
    pub(crate) fn count(&mut self, min_size: usize) -> Result<usize> {
        let n = self.u64()? as usize;
        if n.saturating_mul(min_size.max(1)) > self.b.len() - self.at {
            bail!("count {n} at byte {} exceeds the file", self.at - 8);
        }
        Ok(n)
    }
    pub(crate) fn f32s(&mut self) -> Result<Vec<f32>> {
        let n = self.count(4)?;
        (0..n).map(|_| self.f32()).collect()
    }
    pub(crate) fn transition(&mut self) -> Result<Transition> {
        let n = self.count(1)?;
        let obs = self.take(n)?.to_vec();
        let mut goal = [0u8; GOAL_LEN];
        goal.copy_from_slice(self.take(GOAL_LEN)?);
        Ok(Transition {
            obs,
            goal,
            prev_action: self.u8()?,
            prev_reward: self.f32()?,
            action: self.u8()?,
            reward: self.f32()?,
            done: self.u8()? != 0,
            state_h: self.f32s()?,
            state_c: self.f32s()?,
        })
    }
    pub(crate) fn transitions(&mut self) -> Result<Vec<Transition>> {
        let n = self.count(1)?;
        (0..n).map(|_| self.transition()).collect()
    }
}

/// Read a snapshot written by [`write_snapshot`].
///
/// # Errors
/// An unreadable, truncated or corrupt file, named in the message.
pub fn read_snapshot(path: &Path) -> Result<Snapshot> {
    let b = std::fs::read(path).with_context(|| format!("cannot read {}", path.display()))?;
    let parse = || -> Result<Snapshot> {
        let mut r = Reader { b: &b, at: 0 };
        if r.take(8)? != MAGIC {
            bail!("not an R2D2 snapshot (bad magic)");
        }
        let n = r.count(9)?;
        let mut slots = Vec::with_capacity(n);
        let mut priorities = Vec::with_capacity(n);
        for _ in 0..n {
            priorities.push(r.f64()?);
            slots.push(match r.u8()? {
                0 => None,
                1 => Some(Sequence {
                    steps: r.transitions()?,
                }),
                t => bail!("bad slot tag {t}"),
            });
        }
        let replay_next = r.u64()? as usize;
        let max_priority = r.f64()?;
        let nd = r.count(9)?;
        let mut deques = Vec::with_capacity(nd);
        for _ in 0..nd {
            let buf: VecDeque<Transition> = r.transitions()?.into();
            deques.push((buf, r.u64()? as usize, r.u8()? != 0));
        }
        let ne = r.count(8)?;
        let episodes = (0..ne).map(|_| r.transitions()).collect::<Result<_>>()?;
        let h = r.f32s()?;
        let c = r.f32s()?;
        if r.at != b.len() {
            bail!("{} trailing bytes", b.len() - r.at);
        }
        Ok(Snapshot {
            replay_slots: slots,
            priorities,
            replay_next,
            max_priority,
            deques,
            episodes,
            h,
            c,
        })
    };
    parse().with_context(|| format!("{} is corrupt", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::IsWeights;

    fn tr(i: usize) -> Transition {
        Transition {
            obs: vec![i as u8; 5],
            goal: [i as u8; GOAL_LEN],
            prev_action: (i % 7) as u8,
            prev_reward: i as f32 * 0.5,
            action: ((i + 1) % 7) as u8,
            reward: -1.0,
            done: i.is_multiple_of(3),
            state_h: vec![i as f32; 2],
            state_c: vec![-(i as f32); 2],
        }
    }

    #[test]
    fn round_trip_and_corruption() {
        let mut replay = Replay::new(3, 0.6, IsWeights::Original);
        let mut d = SequenceDeque::new(4, 2);
        for i in 0..9 {
            if let Some(s) = d.push(tr(i)) {
                replay.push(s);
            }
        }
        replay.update_priorities(&[0, 1], &[0.25, 3.0]);
        let dir = std::env::temp_dir().join(format!("ether-snapshot-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("snapshot.bin");
        let eps = vec![vec![tr(20), tr(21)], vec![]];
        write_snapshot(
            &p,
            &replay,
            std::slice::from_ref(&d),
            &eps,
            &[1.0, 2.0],
            &[3.0, 4.0],
        )
        .unwrap();
        let s = read_snapshot(&p).unwrap();
        let mut back = Replay::new(3, 0.6, IsWeights::Original);
        back.restore(s.replay_slots, &s.priorities, s.replay_next, s.max_priority);
        // Everything comes back: every slot with every field of every step
        // (the derived Debug prints each field, floats to the last bit),
        // the write position, the running max, every priority.
        let all = |x: &dyn std::fmt::Debug| format!("{x:?}");
        assert_eq!(all(&back.parts()), all(&replay.parts()), "replay slots");
        assert!(replay.parts().0.iter().all(Option::is_some));
        for i in 0..3 {
            assert_eq!(
                back.priority(i).to_bits(),
                replay.priority(i).to_bits(),
                "slot {i}"
            );
        }
        assert_eq!(
            back.sample(&[0.3, 0.9]).slots,
            replay.sample(&[0.3, 0.9]).slots
        );
        let (buf, since, once) = &s.deques[0];
        assert_eq!(buf.len(), 4);
        assert_eq!(all(&(buf, *since, *once)), all(&d.parts()), "deque");
        assert_eq!(all(&s.episodes), all(&eps), "unfinished episodes");
        assert_eq!((s.h, s.c), (vec![1.0, 2.0], vec![3.0, 4.0]));

        let bytes = std::fs::read(&p).unwrap();
        std::fs::write(&p, &bytes[..bytes.len() - 3]).unwrap();
        let e = format!("{:#}", read_snapshot(&p).err().expect("truncated file"));
        assert!(
            e.contains("is corrupt") && e.contains("exceeds the file"),
            "{e}"
        );
        std::fs::write(&p, b"garbage!garbage").unwrap();
        let e = format!("{:#}", read_snapshot(&p).err().expect("bad magic"));
        assert!(e.contains("bad magic"), "{e}");
        std::fs::remove_dir_all(&dir).ok();
    }
}
