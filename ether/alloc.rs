//! Allocator setting for long runs and benches: keep freed memory.
//!
//! glibc serves blocks above its (dynamic, ≤ 32 MiB) mmap threshold with a
//! fresh `mmap` and unmaps them on free, so every large activation of every
//! update pays page faults on first touch — about 3.6 GB/s per core on the
//! project's machines against ~16 GB/s for streaming into warm pages. With
//! `M_MMAP_MAX = 0` and a huge `M_TRIM_THRESHOLD`, freed blocks stay in the
//! heap and are reused. This is the same setting as the PyTorch peer's
//! `--malloc-fix`. It changes no result, only where buffers live.
//!
//! Opt out with the kernel policy's `malloc=system` (`--kernels`,
//! `compute.kernels`; e.g. to compare).

/// Apply the setting of the process's kernel policy
/// (`tensor::KernelPolicy::current`) once, as early as possible (before the
/// big buffers), after the policy is set. A no-op outside glibc Linux or
/// under `malloc=system`.
pub fn keep_freed_memory() {
    if tensor::KernelPolicy::current().malloc == tensor::policy::Malloc::System {
        return;
    }
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        // mallopt(3) parameters from glibc's <malloc.h>.
        const M_TRIM_THRESHOLD: i32 = -1;
        const M_MMAP_MAX: i32 = -4;
        extern "C" {
            fn mallopt(param: i32, value: i32) -> i32;
        }
        // SAFETY: mallopt only changes glibc allocator tunables; it is safe to
        // call at any time from any thread and touches no Rust-owned memory.
        unsafe {
            mallopt(M_MMAP_MAX, 0);
            mallopt(M_TRIM_THRESHOLD, i32::MAX);
        }
    }
}

/// This process's resident memory in MiB (`VmRSS` of `/proc/self/status`),
/// or `None` where that file does not exist or cannot be read. Long runs
/// log it per block (`time/rss_mib`), so a leak shows up in the run folder.
pub fn resident_mib() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let kib: f64 = status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))?
        .trim()
        .strip_suffix("kB")?
        .trim()
        .parse()
        .ok()?;
    Some(kib / 1024.0)
}

#[cfg(test)]
mod tests {
    #[test]
    fn resident_memory_is_read_on_linux() {
        if !cfg!(target_os = "linux") {
            return;
        }
        let before = super::resident_mib().expect("VmRSS in /proc/self/status");
        // touch 64 MiB: the reading must grow by about that much
        let big = vec![1u8; 64 << 20];
        let after = super::resident_mib().expect("VmRSS");
        assert!(after - before > 48.0, "{before} -> {after} MiB");
        assert_eq!(big.iter().map(|&b| b as usize).sum::<usize>(), 64 << 20);
    }
}
