//! Plumbing shared by the run folders of `ether train` and `ether rg`: RNG
//! positions that a checkpoint can save, and the checkpoint folder swap that
//! keeps one complete checkpoint on disk at every moment.

use anyhow::{bail, Context, Result};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::path::{Path, PathBuf};

/// ChaCha8 (seed, stream, word position): enough to continue the stream.
pub type RngState = ([u8; 32], u64, u128);

/// Where `r` is in its stream.
pub fn rng_state(r: &ChaCha8Rng) -> RngState {
    (r.get_seed(), r.get_stream(), r.get_word_pos())
}

/// The RNG at the position `s` (inverse of [`rng_state`]).
pub fn rng_from(s: &RngState) -> ChaCha8Rng {
    let mut r = ChaCha8Rng::from_seed(s.0);
    r.set_stream(s.1);
    r.set_word_pos(s.2);
    r
}

/// Write a checkpoint into `dir/checkpoint`: `write` fills a fresh
/// `dir/checkpoint.new`, which then replaces the old checkpoint by two
/// renames (`checkpoint` → `checkpoint.old`, `checkpoint.new` →
/// `checkpoint`), so at every moment `checkpoint` or `checkpoint.old` holds a
/// complete one. `write` should put the file that says the checkpoint is
/// complete (a `state.json`) last.
///
/// # Errors
/// Whatever `write` returns, or a failed create, remove or rename (the
/// message names the path).
pub fn swap_in_checkpoint(dir: &Path, write: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
    let ck = dir.join("checkpoint.new");
    if ck.exists() {
        std::fs::remove_dir_all(&ck).with_context(|| format!("cannot clear {}", ck.display()))?;
    }
    std::fs::create_dir_all(&ck).with_context(|| format!("cannot create {}", ck.display()))?;
    write(&ck)?;
    let (cur, old) = (dir.join("checkpoint"), dir.join("checkpoint.old"));
    let remove = |p: &Path| {
        std::fs::remove_dir_all(p).with_context(|| format!("cannot remove {}", p.display()))
    };
    if old.exists() {
        remove(&old)?;
    }
    if cur.exists() {
        std::fs::rename(&cur, &old)
            .with_context(|| format!("cannot rename {} to {}", cur.display(), old.display()))?;
    }
    std::fs::rename(&ck, &cur)
        .with_context(|| format!("cannot rename {} to {}", ck.display(), cur.display()))?;
    if old.exists() {
        remove(&old)?;
    }
    Ok(())
}

/// The folder of the last complete checkpoint (`checkpoint`, or
/// `checkpoint.old` if a kill interrupted the swap of [`swap_in_checkpoint`]).
pub fn checkpoint_dir(dir: &Path) -> PathBuf {
    let cur = dir.join("checkpoint");
    let old = dir.join("checkpoint.old");
    if !cur.exists() && old.exists() {
        old
    } else {
        cur
    }
}

/// Write `text` to `path` through a temporary file and a rename, so a kill
/// leaves either the old file or the new one.
///
/// # Errors
/// A failed write or rename, naming the path.
pub fn write_atomic(path: &Path, text: &[u8]) -> Result<()> {
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, text).with_context(|| format!("cannot write {}", tmp.display()))?;
    std::fs::rename(&tmp, path)
        .with_context(|| format!("cannot rename {} to {}", tmp.display(), path.display()))
}

/// On resume: cut `path` (a run's `metrics.jsonl`) back to the `len` bytes
/// it had at the checkpoint, dropping what a killed run wrote after it.
///
/// # Errors
/// The file cannot be opened or shortened (the message names it).
pub fn cut_back(path: &Path, len: u64) -> Result<()> {
    std::fs::OpenOptions::new()
        .write(true)
        .open(path)
        .and_then(|f| f.set_len(len))
        .with_context(|| {
            format!(
                "--resume: cannot cut {} back to its checkpoint",
                path.display()
            )
        })
}

/// The lock file inside a run folder (see [`lock_folder`]).
pub const LOCK_FILE: &str = ".lock";

/// An exclusive lock on a run folder, held while one process writes it
/// (`ether train`, `ether rg`); released when dropped or when the process
/// dies, however it dies (an advisory `flock` on `dir/.lock`, which also
/// works across the nodes of a cluster on NFSv4 and Lustre).
#[derive(Debug)]
pub struct FolderLock {
    _file: Option<std::fs::File>,
}

/// Take the run folder `dir` for this process, so that a second `ether
/// train --resume`, a sweep or a requeued Slurm task cannot write into the
/// same folder at the same time. The lock file says who holds it.
///
/// # Errors
/// Another live process holds the folder (the message says which, and what
/// to do), or the lock file cannot be created. A file system without locks
/// only warns: the run goes on unguarded.
pub fn lock_folder(dir: &Path) -> Result<FolderLock> {
    use std::io::{Seek, Write};
    let path = dir.join(LOCK_FILE);
    let mut f = std::fs::OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .open(&path)
        .with_context(|| {
            format!(
                "cannot create the run folder's lock file {}",
                path.display()
            )
        })?;
    match f.try_lock() {
        Ok(()) => {}
        Err(std::fs::TryLockError::WouldBlock) => {
            let who = std::fs::read_to_string(&path).unwrap_or_default();
            let who = who.trim();
            bail!(
                "run folder {} is in use by another ether process ({}); wait for it to end, or \
                 stop it (SIGTERM or Ctrl-C writes a checkpoint) and then resume",
                dir.display(),
                if who.is_empty() {
                    "it has not said which yet"
                } else {
                    who
                }
            );
        }
        Err(std::fs::TryLockError::Error(e)) => {
            eprintln!(
                "warning: cannot lock {} ({e}); nothing stops a second process from writing the \
                 same run folder",
                path.display()
            );
            return Ok(FolderLock { _file: None });
        }
    }
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname").unwrap_or_default();
    let since = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0);
    let who = format!(
        "pid {} on {} since unix time {since}\n",
        std::process::id(),
        host.trim()
    );
    f.set_len(0)
        .and_then(|()| f.rewind())
        .and_then(|()| f.write_all(who.as_bytes()))
        .with_context(|| format!("cannot write {}", path.display()))?;
    Ok(FolderLock { _file: Some(f) })
}

/// Who holds `dir`'s lock, if a live process does (the lock file's text).
pub fn lock_holder(dir: &Path) -> Option<String> {
    let path = dir.join(LOCK_FILE);
    let f = std::fs::File::open(&path).ok()?;
    match f.try_lock_shared() {
        Ok(()) => None,
        Err(std::fs::TryLockError::WouldBlock) => Some(
            std::fs::read_to_string(&path)
                .unwrap_or_default()
                .trim()
                .to_string(),
        ),
        Err(std::fs::TryLockError::Error(_)) => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::Rng;

    #[test]
    fn rng_state_round_trips_mid_stream() {
        let mut a = ChaCha8Rng::seed_from_u64(3);
        a.set_stream(7);
        for _ in 0..13 {
            a.random::<u32>();
        }
        let mut b = rng_from(&rng_state(&a));
        let xa: Vec<u64> = (0..5).map(|_| a.random()).collect();
        let xb: Vec<u64> = (0..5).map(|_| b.random()).collect();
        assert_eq!(xa, xb);
    }

    #[test]
    fn swap_keeps_the_newest_complete_checkpoint() {
        let dir = std::env::temp_dir().join(format!("ether-run-folder-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        for i in 0..3 {
            swap_in_checkpoint(&dir, |ck| {
                write_atomic(&ck.join("state.json"), i.to_string().as_bytes())
            })
            .unwrap();
            let got = std::fs::read_to_string(checkpoint_dir(&dir).join("state.json")).unwrap();
            assert_eq!(got, i.to_string());
        }
        assert!(!dir.join("checkpoint.old").exists() && !dir.join("checkpoint.new").exists());
        // a kill between the two renames leaves only checkpoint.old
        std::fs::rename(dir.join("checkpoint"), dir.join("checkpoint.old")).unwrap();
        assert_eq!(checkpoint_dir(&dir), dir.join("checkpoint.old"));
        // a failing writer leaves the complete checkpoint in place
        let err = swap_in_checkpoint(&dir, |_| anyhow::bail!("disk full")).unwrap_err();
        assert!(err.to_string().contains("disk full"));
        assert_eq!(
            std::fs::read_to_string(checkpoint_dir(&dir).join("state.json")).unwrap(),
            "2"
        );
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn a_locked_folder_refuses_a_second_writer_until_released() {
        let dir = std::env::temp_dir().join(format!("ether-run-lock-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        assert_eq!(lock_holder(&dir), None);
        let held = lock_folder(&dir).unwrap();
        let who = lock_holder(&dir).expect("held");
        assert!(
            who.contains(&format!("pid {}", std::process::id())),
            "{who}"
        );
        let err = lock_folder(&dir).unwrap_err().to_string();
        assert!(
            err.contains("in use by another ether process") && err.contains(&who),
            "{err}"
        );
        drop(held);
        assert_eq!(lock_holder(&dir), None);
        let again = lock_folder(&dir).unwrap();
        drop(again);
        std::fs::remove_dir_all(&dir).ok();
    }
}
