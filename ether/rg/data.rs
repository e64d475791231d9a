//! D_RG, the referential game's stimulus buffer (spec §3.4, §6): successor
//! observations with the goal of their episode and the symbolic view of the
//! same frame, FIFO over `capacity` slots, split by slot (first
//! `train_frac` of the slots train, the rest validate), and the distractor
//! sampler: K indices uniformly without replacement from the current split
//! (validation draws from validation ∪ train), never the target. Every
//! slot also records the episode it came from (pushes between two
//! [`Stimuli::end_episode`] calls share one id) for the object-centric game,
//! whose listener sees another frame of the target's episode
//! ([`Stimuli::same_episode`]).

use crate::env::tokenizer::GOAL_LEN;
use crate::env::view::VIEW_BYTES;
use rand::seq::index::sample;
use rand::Rng;

fn to_byte(v: f32) -> u8 {
    (v * 255.0).round().clamp(0.0, 255.0) as u8
}

/// Which split a game is drawn from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Split {
    Train,
    Validation,
}

/// Borrowed contents of [`Stimuli`]: bytes, goals, views, FIFO head.
pub type StimuliParts<'a> = (
    &'a [u8],
    &'a [[u32; GOAL_LEN]],
    &'a [[u8; VIEW_BYTES]],
    usize,
);

/// The stimulus buffer.
#[derive(Clone, Debug)]
pub struct Stimuli {
    /// f32 elements of one stimulus (`C·S·S`).
    pub obs_len: usize,
    pub capacity: usize,
    pub train_frac: f64,
    /// Stimuli as bytes (the env's values are exactly `v / 255`): 4× less memory.
    obs: Vec<u8>,
    goals: Vec<[u32; GOAL_LEN]>,
    views: Vec<[u8; VIEW_BYTES]>,
    /// Episode id of every slot.
    episodes: Vec<u64>,
    /// Id given to the next pushes.
    episode: u64,
    /// Next slot written once full (FIFO overwrite).
    head: usize,
}

impl Stimuli {
    pub fn new(obs_len: usize, capacity: usize, train_frac: f64) -> Self {
        Self {
            obs_len,
            capacity,
            train_frac,
            obs: Vec::new(),
            goals: Vec::new(),
            views: Vec::new(),
            episodes: Vec::new(),
            episode: 0,
            head: 0,
        }
    }

    /// Stored stimuli.
    pub fn len(&self) -> usize {
        self.goals.len()
    }

    pub fn is_empty(&self) -> bool {
        self.goals.is_empty()
    }

    /// Store one stimulus (overwriting the oldest slot when full).
    ///
    /// # Panics
    /// If `obs.len() != obs_len`.
    #[track_caller]
    pub fn push(&mut self, obs: &[f32], goal: [u32; GOAL_LEN], view: [u8; VIEW_BYTES]) {
        assert_eq!(obs.len(), self.obs_len, "Stimuli::push: observation length");
        if self.len() < self.capacity {
            self.obs.extend(obs.iter().map(|&v| to_byte(v)));
            self.goals.push(goal);
            self.views.push(view);
            self.episodes.push(self.episode);
        } else {
            let s = self.head;
            for (d, &v) in self.obs[s * self.obs_len..(s + 1) * self.obs_len]
                .iter_mut()
                .zip(obs)
            {
                *d = to_byte(v);
            }
            self.goals[s] = goal;
            self.views[s] = view;
            self.episodes[s] = self.episode;
            self.head = (s + 1) % self.capacity;
        }
    }

    /// [`Stimuli::push`] for a stimulus already in bytes (0–255).
    ///
    /// # Panics
    /// If `obs.len() != obs_len`.
    #[track_caller]
    pub fn push_bytes(&mut self, obs: &[u8], goal: [u32; GOAL_LEN], view: [u8; VIEW_BYTES]) {
        assert_eq!(
            obs.len(),
            self.obs_len,
            "Stimuli::push_bytes: observation length"
        );
        if self.len() < self.capacity {
            self.obs.extend_from_slice(obs);
            self.goals.push(goal);
            self.views.push(view);
            self.episodes.push(self.episode);
        } else {
            let s = self.head;
            self.obs[s * self.obs_len..(s + 1) * self.obs_len].copy_from_slice(obs);
            self.goals[s] = goal;
            self.views[s] = view;
            self.episodes[s] = self.episode;
            self.head = (s + 1) % self.capacity;
        }
    }

    /// Stored bytes, goals, views and the FIFO head (what a checkpoint saves).
    pub fn parts(&self) -> StimuliParts<'_> {
        (&self.obs, &self.goals, &self.views, self.head)
    }

    /// Restore what [`Stimuli::parts`] returned. Episode ids are not part of
    /// it: every restored slot gets its own (no object-centric pairs until
    /// [`Stimuli::restore_episodes`] or new pushes).
    ///
    /// # Panics
    /// If the lengths disagree or exceed the capacity (callers check file data first).
    #[track_caller]
    pub fn restore(
        &mut self,
        obs: Vec<u8>,
        goals: Vec<[u32; GOAL_LEN]>,
        views: Vec<[u8; VIEW_BYTES]>,
        head: usize,
    ) {
        assert!(
            goals.len() == views.len()
                && obs.len() == goals.len() * self.obs_len
                && goals.len() <= self.capacity,
            "Stimuli::restore: {} bytes, {} goals, {} views",
            obs.len(),
            goals.len(),
            views.len()
        );
        self.obs = obs;
        self.goals = goals;
        self.episodes = (0..self.goals.len() as u64).collect();
        self.episode = self.goals.len() as u64;
        self.views = views;
        self.head = head;
    }

    /// Episode ids of the slots and the id of the next pushes (what a
    /// checkpoint adds to [`Stimuli::parts`] to keep object-centric pairs).
    pub fn episode_ids(&self) -> (&[u64], u64) {
        (&self.episodes, self.episode)
    }

    /// Restore what [`Stimuli::episode_ids`] returned (after [`Stimuli::restore`]).
    ///
    /// # Panics
    /// If `ids` does not hold one id per stored slot.
    #[track_caller]
    pub fn restore_episodes(&mut self, ids: Vec<u64>, next: u64) {
        assert_eq!(
            ids.len(),
            self.len(),
            "Stimuli::restore_episodes: one id per slot"
        );
        self.episodes = ids;
        self.episode = next;
    }

    /// Close the current episode: later pushes get a new episode id.
    pub fn end_episode(&mut self) {
        self.episode += 1;
    }

    /// Episode id of slot `i`.
    pub fn episode(&self, i: usize) -> u64 {
        self.episodes[i]
    }

    /// Slots `[0, n_train)` are the training split.
    pub fn n_train(&self) -> usize {
        ((self.len() as f64 * self.train_frac).floor() as usize).clamp(1, self.len().max(1))
    }

    /// Slot range of a split's targets.
    pub fn targets(&self, split: Split) -> std::ops::Range<usize> {
        match split {
            Split::Train => 0..self.n_train(),
            Split::Validation => self.n_train()..self.len(),
        }
    }

    /// Slot range distractors of a split are drawn from.
    pub fn pool(&self, split: Split) -> std::ops::Range<usize> {
        match split {
            Split::Train => 0..self.n_train(),
            Split::Validation => 0..self.len(),
        }
    }

    /// Write stimulus `i` (values in [0, 1]) into `out`.
    pub fn write_obs(&self, i: usize, out: &mut [f32]) {
        for (o, &b) in out
            .iter_mut()
            .zip(&self.obs[i * self.obs_len..(i + 1) * self.obs_len])
        {
            *o = f32::from(b) / 255.0;
        }
    }

    pub fn goal(&self, i: usize) -> &[u32; GOAL_LEN] {
        &self.goals[i]
    }

    pub fn view(&self, i: usize) -> &[u8; VIEW_BYTES] {
        &self.views[i]
    }

    /// Distinct stimuli (byte for byte) in `split`'s pool, and the accuracy
    /// a listener could reach on `split` with `k` distractors if it told
    /// apart every two different stimuli and guessed among identical ones:
    /// the mean [`lookalike_ceiling`] over the split's targets, a target's
    /// look-alikes being the other pool slots that hold the same bytes
    /// (before augmentation, which draws the same distribution for both).
    /// A ceiling below the accuracy target: no model reaches it on these
    /// stimuli.
    ///
    /// [`lookalike_ceiling`]: crate::rg::metrics::lookalike_ceiling
    pub fn duplicates(&self, split: Split, k: usize) -> (usize, f64) {
        let frame = |i: usize| &self.obs[i * self.obs_len..(i + 1) * self.obs_len];
        let mut twins = std::collections::HashMap::new();
        for i in self.pool(split) {
            *twins.entry(frame(i)).or_insert(0usize) += 1;
        }
        let others = self.pool(split).len().saturating_sub(1);
        let targets = self.targets(split);
        if targets.is_empty() || others == 0 {
            return (twins.len(), 1.0);
        }
        let n = targets.len();
        let ceiling = targets
            .map(|t| {
                let c = twins[frame(t)];
                crate::rg::metrics::lookalike_ceiling(c - 1, others, k.min(others))
            })
            .sum::<f64>()
            / n as f64;
        (twins.len(), ceiling)
    }

    /// `k` distinct slots of `split`'s pool, none equal to `target`.
    ///
    /// # Panics
    /// If the pool holds fewer than `k + 1` slots or `target` is not in it.
    #[track_caller]
    pub fn distractors<R: Rng + ?Sized>(
        &self,
        split: Split,
        target: usize,
        k: usize,
        rng: &mut R,
    ) -> Vec<usize> {
        let pool = self.pool(split);
        assert!(
            pool.contains(&target) && pool.len() > k,
            "Stimuli::distractors: {k} distractors for target {target} from pool {pool:?}"
        );
        // draw from the pool without the target, then map indices past it up by one
        sample(rng, pool.len() - 1, k)
            .into_iter()
            .map(|j| {
                let s = pool.start + j;
                if s >= target {
                    s + 1
                } else {
                    s
                }
            })
            .collect()
    }

    /// `k` distinct slots of `split`'s pool, none of them in `excluded`
    /// (the object-centric game excludes the target and the listener's copy).
    ///
    /// # Panics
    /// If the pool holds fewer than `k` slots outside `excluded`.
    #[track_caller]
    pub fn distractors_excluding<R: Rng + ?Sized>(
        &self,
        split: Split,
        excluded: &[usize],
        k: usize,
        rng: &mut R,
    ) -> Vec<usize> {
        let pool: Vec<usize> = self.pool(split).filter(|i| !excluded.contains(i)).collect();
        assert!(
            pool.len() >= k,
            "Stimuli::distractors_excluding: {k} distractors from {} slots outside {excluded:?}",
            pool.len()
        );
        sample(rng, pool.len(), k)
            .into_iter()
            .map(|j| pool[j])
            .collect()
    }

    /// The listener's copy of `target` in the object-centric game: a slot of
    /// `split`'s pool from the same episode, uniformly among those other than
    /// `target`; `target` itself when its episode has no other frame there.
    /// Draws one index only when there is a choice.
    pub fn same_episode<R: Rng + ?Sized>(&self, split: Split, target: usize, rng: &mut R) -> usize {
        let ep = self.episodes[target];
        let others: Vec<usize> = self
            .pool(split)
            .filter(|&i| i != target && self.episodes[i] == ep)
            .collect();
        match others.len() {
            0 => target,
            1 => others[0],
            n => others[rng.random_range(0..n)],
        }
    }

    /// `k` distinct slots of `split`'s pool from episodes other than `target`'s
    /// (the object-centric descriptive replacement).
    ///
    /// # Panics
    /// If fewer than `k` such slots exist.
    #[track_caller]
    pub fn other_episodes<R: Rng + ?Sized>(
        &self,
        split: Split,
        target: usize,
        k: usize,
        rng: &mut R,
    ) -> Vec<usize> {
        let ep = self.episodes[target];
        let pool: Vec<usize> = self
            .pool(split)
            .filter(|&i| self.episodes[i] != ep)
            .collect();
        assert!(
            pool.len() >= k,
            "Stimuli::other_episodes: {k} slots outside episode {ep}, only {} there",
            pool.len()
        );
        sample(rng, pool.len(), k)
            .into_iter()
            .map(|j| pool[j])
            .collect()
    }
}
