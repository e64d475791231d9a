//! SIGINT and SIGTERM as a request to stop cleanly.
//!
//! [`install`] sets a handler that counts the signals: the first asks the
//! training loop to stop at the end of its current step (it writes a
//! checkpoint and exits 0, see `r2d2::train`); a second one exits the process
//! at once (status 130), for a user who does not want to wait for the step.
//! The handler only touches an atomic and calls `_exit`, both
//! async-signal-safe. Linux (and any POSIX libc) only, like the rest of the
//! project; the declarations below are the C library's.

use std::sync::atomic::{AtomicUsize, Ordering};

static SIGNALS: AtomicUsize = AtomicUsize::new(0);
/// The last signal number received (0 = none).
static LAST: AtomicUsize = AtomicUsize::new(0);

const SIGINT: i32 = 2;
const SIGTERM: i32 = 15;

extern "C" {
    fn signal(signum: i32, handler: usize) -> usize;
    fn _exit(status: i32) -> !;
}

extern "C" fn on_signal(sig: i32) {
    LAST.store(sig as usize, Ordering::SeqCst);
    if SIGNALS.fetch_add(1, Ordering::SeqCst) >= 1 {
        // SAFETY: `_exit` is async-signal-safe and never returns.
        unsafe { _exit(130) }
    }
}

/// Route SIGINT and SIGTERM to the counting handler (idempotent).
pub fn install() {
    let h = on_signal as extern "C" fn(i32) as usize;
    // SAFETY: the handler is a plain `extern "C" fn(i32)` that only does
    // async-signal-safe work; glibc's `signal` keeps it installed (BSD
    // semantics) and restarts interrupted system calls.
    unsafe {
        signal(SIGINT, h);
        signal(SIGTERM, h);
    }
}

/// Whether a stop was requested, and by which signal ("SIGINT"/"SIGTERM").
pub fn stop_requested() -> Option<&'static str> {
    if SIGNALS.load(Ordering::SeqCst) == 0 {
        return None;
    }
    Some(match LAST.load(Ordering::SeqCst) as i32 {
        SIGINT => "SIGINT",
        SIGTERM => "SIGTERM",
        _ => "a signal",
    })
}
