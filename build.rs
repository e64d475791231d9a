//! Records the git commit the `ether` binary is built from (with `-dirty`
//! when tracked files differ from it), so a run folder names the code that
//! produced it wherever the binary is run from. Outside a git checkout (a
//! source tarball) the commit is "unknown".

use std::process::Command;

fn git(args: &[&str]) -> Option<String> {
    let out = Command::new("git").args(args).output().ok()?;
    out.status
        .success()
        .then(|| String::from_utf8_lossy(&out.stdout).trim().to_string())
}

fn main() {
    // Rerun when HEAD moves or the index changes (a commit, a checkout)...
    for path in ["HEAD", "index"] {
        if let Some(p) = git(&["rev-parse", "--git-path", path]) {
            println!("cargo:rerun-if-changed={p}");
        }
    }
    if let Some(r) = git(&["symbolic-ref", "-q", "HEAD"]) {
        if let Some(p) = git(&["rev-parse", "--git-path", &r]) {
            println!("cargo:rerun-if-changed={p}");
        }
    }
    // ... and when tracked sources change, so the dirty flag stays true.
    for dir in [
        "build.rs",
        "Cargo.toml",
        "ether",
        "tensor",
        "autodiff",
        "nn",
        "configs",
    ] {
        println!("cargo:rerun-if-changed={dir}");
    }
    let commit = match git(&["rev-parse", "HEAD"]) {
        Some(c) => {
            // `--no-optional-locks`: a plain `git status` refreshes and
            // rewrites the index, which is itself a rerun trigger above, so
            // the next cargo command would rebuild the crate for nothing.
            let dirty = git(&[
                "--no-optional-locks",
                "status",
                "--porcelain",
                "--untracked-files=no",
            ])
            .is_some_and(|s| !s.is_empty());
            if dirty {
                format!("{c}-dirty")
            } else {
                c
            }
        }
        None => "unknown".to_string(),
    };
    println!("cargo:rustc-env=ETHER_GIT_COMMIT={commit}");
}
