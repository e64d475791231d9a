//! A process-wide on/off switch for a kernel path, read once from an
//! environment variable (`0` off, `1` on, unset on) unless set in code
//! first: the Winograd and direct convolution paths use one each, for A/B
//! measurements against im2col.

use std::sync::atomic::{AtomicU8, Ordering};

const UNSET: u8 = 0;
const OFF: u8 = 1;
const ON: u8 = 2;

/// The switch: unset until first read, then on or off.
pub(crate) struct Switch {
    var: &'static str,
    state: AtomicU8,
}

impl Switch {
    pub(crate) const fn new(var: &'static str) -> Self {
        Self {
            var,
            state: AtomicU8::new(UNSET),
        }
    }

    /// Whether the path is on: what [`Switch::set`] said, else the
    /// environment variable (any value but `0` and `1` warns and means on).
    pub(crate) fn on(&self) -> bool {
        match self.state.load(Ordering::Relaxed) {
            ON => true,
            OFF => false,
            _ => {
                let on = match std::env::var(self.var) {
                    Err(_) => true,
                    Ok(v) if v == "0" => false,
                    Ok(v) if v == "1" => true,
                    Ok(v) => {
                        eprintln!("{}={v:?} is neither 0 nor 1; using 1 (on)", self.var);
                        true
                    }
                };
                // A concurrent `set` wins over the environment.
                let read = if on { ON } else { OFF };
                match self
                    .state
                    .compare_exchange(UNSET, read, Ordering::Relaxed, Ordering::Relaxed)
                {
                    Ok(_) => on,
                    Err(set) => set == ON,
                }
            }
        }
    }

    /// Turn the path on or off for the rest of the process.
    pub(crate) fn set(&self, on: bool) {
        self.state
            .store(if on { ON } else { OFF }, Ordering::Relaxed);
    }
}

#[cfg(test)]
mod tests {
    use super::Switch;

    #[test]
    fn unset_variable_means_on_and_set_overrides_it() {
        static S: Switch = Switch::new("ETHER_TEST_SWITCH_THAT_IS_NEVER_SET");
        assert!(S.on());
        S.set(false);
        assert!(!S.on());
        S.set(true);
        assert!(S.on());
    }
}
