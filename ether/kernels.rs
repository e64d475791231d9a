//! The kernel policy of a run ([`tensor::KernelPolicy`]): chosen by
//! `--kernels` or the config key `compute.kernels` (`auto` by default) and
//! `--precision` or `compute.precision` (`fp32` by default), set
//! once for the process before the first kernel runs, printed at start,
//! recorded in the run folder as `kernels.json`, and compared on `--resume`
//! (a resumed run continues bit for bit only on the same CPU and kernels).
//!
//! `ether train` and `ether rg` call [`start_run`] when they create a run
//! folder and [`resume_run`] when they continue one; other subcommands run
//! on the detected policy.

use crate::config::Config;
use anyhow::{anyhow, bail, Context, Result};
use std::path::Path;
use tensor::KernelPolicy;

/// The policy's file in a run folder.
pub const FILE: &str = "kernels.json";

/// What `--kernels` and `--precision` say (each `None` when not given).
#[derive(Clone, Copy, Debug, Default)]
pub struct Cli<'a> {
    pub kernels: Option<&'a str>,
    pub precision: Option<&'a str>,
}

/// The policy spec of `compute.kernels` and `compute.precision` together
/// (the precision as the grammar's `precision=` key).
///
/// # Errors
/// A precision given both in `compute.kernels` (as `precision=`) and, other
/// than `fp32`, in `compute.precision`.
pub fn spec(cfg: &Config) -> Result<String> {
    let (k, prec) = (cfg.compute.kernels.trim(), cfg.compute.precision.trim());
    let in_kernels = k.split(',').any(|t| t.trim().starts_with("precision"));
    if in_kernels {
        if prec != "fp32" {
            bail!(
                "compute.kernels {k:?} names a precision and compute.precision is {prec:?}:                  give it once (--precision / compute.precision)"
            );
        }
        return Ok(k.to_string());
    }
    Ok(if k.is_empty() || k == "auto" {
        format!("precision={prec}")
    } else {
        format!("{k},precision={prec}")
    })
}

/// Resolve the policy (`cli`, else `cfg.compute.kernels` and
/// `cfg.compute.precision`, which `cli` overwrites so the run's config.toml
/// records it), make it the process's, apply its allocator setting and
/// print it on stderr, with a warning when bf16 runs on the portable kernel.
///
/// # Errors
/// A spec that does not parse or asks for a kernel this CPU lacks, or a
/// process that already runs another policy (a second run in one process).
pub fn install(cli: Cli, cfg: &mut Config) -> Result<KernelPolicy> {
    if let Some(k) = cli.kernels {
        cfg.compute.kernels = k.to_string();
    }
    if let Some(p) = cli.precision {
        cfg.compute.precision = p.to_string();
    }
    let p = KernelPolicy::parse(&spec(cfg)?).map_err(|e| {
        anyhow!(
            "{e} (from --kernels / compute.kernels and --precision / compute.precision; \
             `auto` picks this CPU's fastest kernels, precision fp32 is the default)"
        )
    })?;
    if p.bf16_is_portable() {
        eprintln!(
            "warning: precision bf16 on a CPU without AVX512-BF16 ({}): the products run on \
             the portable bf16 kernel (same results, many times slower than fp32)",
            p.cpu.model
        );
    }
    KernelPolicy::try_set(p.clone()).map_err(|now| {
        anyhow!("kernels {p}: this process already runs {now}; one policy per process")
    })?;
    crate::alloc::keep_freed_memory();
    eprintln!("kernels: {p}");
    Ok(p)
}

/// [`install`] for a new run in the just created, empty `dir`, then write
/// `kernels.json` into it. A policy that does not install removes `dir`
/// again (only if still empty), so a typo leaves nothing behind.
///
/// # Errors
/// As [`install`], or `dir/kernels.json` cannot be written.
pub fn start_run(dir: &Path, cli: Cli, cfg: &mut Config) -> Result<()> {
    let p = install(cli, cfg).inspect_err(|_| {
        let _ = std::fs::remove_dir(dir);
    })?;
    write(dir, &p)
}

/// Write `p` as `dir/kernels.json`.
///
/// # Errors
/// The file cannot be written.
pub fn write(dir: &Path, p: &KernelPolicy) -> Result<()> {
    let path = dir.join(FILE);
    let text = serde_json::to_string_pretty(p).expect("a policy serialises");
    std::fs::write(&path, text + "\n").with_context(|| format!("cannot write {}", path.display()))
}

/// [`install`] for a resumed run, with a warning on stderr when the CPU or
/// the kernels differ from those `dir/kernels.json` recorded (or it is
/// missing or unreadable). Returns the warning.
///
/// # Errors
/// As [`install`].
pub fn resume_run(dir: &Path, cli: Cli, cfg: &mut Config) -> Result<Option<String>> {
    let p = install(cli, cfg)?;
    let w = resume_warning(dir, &p);
    if let Some(w) = &w {
        eprintln!("warning: {w}");
    }
    Ok(w)
}

/// Why a resume on `now` may not continue the run in `dir` bit for bit.
pub fn resume_warning(dir: &Path, now: &KernelPolicy) -> Option<String> {
    let path = dir.join(FILE);
    let recorded = match std::fs::read_to_string(&path) {
        Err(_) => {
            return Some(format!(
                "{} is missing (a run from before kernels were recorded): \
                 the resumed run is bit-identical only if it started on the same kernels ({now})",
                path.display()
            ))
        }
        Ok(text) => match serde_json::from_str::<KernelPolicy>(&text) {
            Ok(r) => r,
            Err(e) => {
                return Some(format!(
                    "{} is unreadable ({e}); running {now}",
                    path.display()
                ))
            }
        },
    };
    let d = recorded.differences(now);
    (!d.is_empty()).then(|| {
        format!(
            "the run started on other kernels than this resume runs ({}): \
             the continuation is not bit-identical to an uninterrupted run",
            d.join("; ")
        )
    })
}

/// The benches' and examples' kernel policy: `ETHER_KERNELS` (the
/// `--kernels` grammar of `tensor::KernelPolicy::parse`; unset = `auto`),
/// set before anything runs and printed, then the allocator setting it
/// names. Exits with status 2 on a bad value. Training and `ether rg` take
/// `--kernels` / `compute.kernels` through [`install`] instead.
pub fn set_from_env() {
    let spec = std::env::var("ETHER_KERNELS").unwrap_or_else(|_| "auto".into());
    let p = KernelPolicy::parse(&spec).unwrap_or_else(|e| {
        eprintln!("ETHER_KERNELS: {e}");
        std::process::exit(2)
    });
    KernelPolicy::set(p.clone());
    crate::alloc::keep_freed_memory();
    eprintln!("kernels: {p}");
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn precision_joins_the_kernels_spec_once() {
        let mut cfg = Config::default();
        assert_eq!(spec(&cfg).unwrap(), "precision=fp32");
        cfg.compute.precision = "bf16".into();
        assert_eq!(spec(&cfg).unwrap(), "precision=bf16");
        cfg.compute.kernels = "conv=im2col".into();
        assert_eq!(spec(&cfg).unwrap(), "conv=im2col,precision=bf16");
        let p = KernelPolicy::parse(&spec(&cfg).unwrap()).unwrap();
        assert!(p.kernels.precision.is_bf16());
        cfg.compute.kernels = "gemm=avx2,precision=bf16".into();
        let e = spec(&cfg).unwrap_err().to_string();
        assert!(e.contains("give it once"), "{e}");
        cfg.compute.precision = "fp32".into();
        assert_eq!(spec(&cfg).unwrap(), "gemm=avx2,precision=bf16");
        cfg.compute.kernels = "auto".into();
        cfg.compute.precision = "half".into();
        let e = KernelPolicy::parse(&spec(&cfg).unwrap()).unwrap_err().0;
        assert!(e.contains("precision=half"), "{e}");
    }

    #[test]
    fn resume_warns_on_another_cpu_or_policy_and_not_on_the_same() {
        let dir = std::env::temp_dir().join(format!("ether-kernels-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let now = KernelPolicy::detect();
        let w = resume_warning(&dir, &now).expect("no kernels.json");
        assert!(w.contains("missing"), "{w}");
        let write = |p: &KernelPolicy| {
            std::fs::write(dir.join(FILE), serde_json::to_string(p).unwrap()).unwrap()
        };
        write(&now);
        assert_eq!(resume_warning(&dir, &now), None);
        let mut other_cpu = now.clone();
        other_cpu.cpu.model = "another CPU".into();
        write(&other_cpu);
        let w = resume_warning(&dir, &now).expect("CPU differs");
        assert!(
            w.contains("another CPU") && w.contains("not bit-identical"),
            "{w}"
        );
        let faer = KernelPolicy::parse("gemm=faer").unwrap();
        write(&faer);
        let w = resume_warning(&dir, &now).expect("kernels differ");
        assert!(w.contains("gemm=faer"), "{w}");
        std::fs::write(dir.join(FILE), "{").unwrap();
        assert!(resume_warning(&dir, &now).unwrap().contains("unreadable"));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
