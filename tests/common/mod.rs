//! Helpers shared by the CLI integration tests (`mod common;` in a test file).

use std::ffi::OsStr;
use std::ops::Deref;
use std::path::{Path, PathBuf};

/// A fresh path `<tmp>/<prefix>-<pid>/<name>` (emptied first) that is deleted
/// again when dropped: the smoke runs write checkpoints with replay buffers
/// (hundreds of MB per test file), which must not pile up in /tmp over runs.
/// Derefs to `Path`, so it goes wherever a path does.
pub struct TmpDir(PathBuf);

impl TmpDir {
    pub fn new(prefix: &str, name: &str) -> Self {
        let base = std::env::temp_dir().join(format!("{prefix}-{}", std::process::id()));
        std::fs::create_dir_all(&base).expect("temp dir");
        let p = base.join(name);
        let _ = std::fs::remove_dir_all(&p);
        TmpDir(p)
    }
}

impl Drop for TmpDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
        // The per-process parent goes too once its last child is gone.
        if let Some(base) = self.0.parent() {
            let _ = std::fs::remove_dir(base);
        }
    }
}

impl Deref for TmpDir {
    type Target = Path;
    fn deref(&self) -> &Path {
        &self.0
    }
}

impl AsRef<Path> for TmpDir {
    fn as_ref(&self) -> &Path {
        &self.0
    }
}

impl AsRef<OsStr> for TmpDir {
    fn as_ref(&self) -> &OsStr {
        self.0.as_os_str()
    }
}
