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
//! Opt out with `ETHER_MALLOC_DEFAULT=1` (e.g. to compare).

/// Apply the setting once, as early as possible (before the big buffers).
/// A no-op outside glibc Linux or when `ETHER_MALLOC_DEFAULT` is set.
pub fn keep_freed_memory() {
    if std::env::var_os("ETHER_MALLOC_DEFAULT").is_some() {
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
