//! What a person watching `ether train` sees: a preamble before the run
//! (folder, budget, checkpoints, how to resume, how to see something in a
//! minute instead), then progress with an ETA over the whole run, RG rounds
//! and supervised calls included, and a closing line.
//!
//! On a terminal the progress is an indicatif bar whose clock keeps ticking
//! through long hindsight phases (their name is shown while they run); when
//! stderr is a file (a background run, a Slurm job) it is one line per block
//! and at least every `LINE_EVERY`, which a log keeps. The ETA is measured
//! from the first learning cycle on (warm-up has no learner updates, so a
//! rate taken from the start would promise too much), over everything the
//! loop does: acting, learning, supervised and RG training, evaluations.

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use std::io::IsTerminal;
use std::time::{Duration, Instant};

const LINE_EVERY: Duration = Duration::from_secs(10);

/// The progress display of one training process.
pub struct Progress {
    bar: Option<ProgressBar>,
    quiet: bool,
    budget: u64,
    start: Instant,
    start_obs: u64,
    /// Observations and time when the first learner update of this process
    /// had run (the ETA's origin).
    learning_since: Option<(u64, Instant)>,
    last_line: Instant,
    estimate_told: bool,
}

/// `secs` as hours and minutes for a person.
pub fn human(secs: f64) -> String {
    if !secs.is_finite() {
        return "unknown".into();
    }
    let m = (secs / 60.0).round() as u64;
    if m >= 60 {
        format!("{} h {:02} min", m / 60, m % 60)
    } else if secs >= 60.0 {
        format!("{m} min")
    } else {
        format!("{secs:.0} s")
    }
}

impl Progress {
    /// A display for a run at `obs` of `budget` observations (nothing at all
    /// with `quiet`).
    pub fn new(quiet: bool, budget: u64, obs: u64) -> Self {
        let bar = (!quiet && std::io::stderr().is_terminal()).then(|| {
            let b = ProgressBar::with_draw_target(Some(budget), ProgressDrawTarget::stderr());
            b.set_style(
                ProgressStyle::with_template(
                    "{spinner} [{elapsed_precise}] {bar:30} {pos}/{len} obs {msg}",
                )
                .expect("a valid template")
                .progress_chars("=> "),
            );
            b.set_position(obs);
            b.enable_steady_tick(Duration::from_millis(500));
            b
        });
        Self {
            bar,
            quiet,
            budget,
            start: Instant::now(),
            start_obs: obs,
            learning_since: None,
            last_line: Instant::now(),
            estimate_told: false,
        }
    }

    /// A line for the person (above the bar on a terminal).
    pub fn say(&self, line: &str) {
        if self.quiet {
            return;
        }
        match &self.bar {
            Some(b) => b.println(line),
            None => eprintln!("{line}"),
        }
    }

    /// Seconds left, from the rate since the first learning cycle.
    fn eta(&self, obs: u64) -> Option<f64> {
        let (o0, t0) = self.learning_since?;
        let secs = t0.elapsed().as_secs_f64();
        if obs <= o0 || secs < 1.0 {
            return None;
        }
        let rate = (obs - o0) as f64 / secs;
        Some(self.budget.saturating_sub(obs) as f64 / rate)
    }

    /// The loop's state after a step: `updates` learner updates so far, the
    /// last block's success ratio (NaN before the first), whether a block
    /// just finished.
    pub fn update(&mut self, obs: u64, updates: u64, success: f64, block_done: bool) {
        if self.quiet {
            return;
        }
        if updates > 0 && self.learning_since.is_none() {
            self.learning_since = Some((obs, Instant::now()));
        }
        let eta = self.eta(obs);
        if let (false, Some(e)) = (self.estimate_told, eta) {
            // Told once, after a few minutes of learning, so that the rate
            // holds learner cycles and not only acting.
            if self
                .learning_since
                .is_some_and(|(_, t)| t.elapsed().as_secs() >= 180)
            {
                self.estimate_told = true;
                let total = self.start.elapsed().as_secs_f64() + e;
                self.say(&format!(
                    "expected wall time on this machine: about {} in all, {} from now \
                     (measured since learning began; hindsight rounds make it move)",
                    human(total),
                    human(e)
                ));
            }
        }
        let success = if success.is_nan() {
            "-".to_string()
        } else {
            format!("{success:.3}")
        };
        let eta = eta.map_or_else(|| "after warm-up".to_string(), human);
        if let Some(b) = &self.bar {
            b.set_position(obs.min(self.budget));
            b.set_message(format!(
                "| updates {updates} | last block success {success} | ETA {eta}"
            ));
        } else if block_done || self.last_line.elapsed() >= LINE_EVERY {
            let secs = self.start.elapsed().as_secs_f64().max(1e-9);
            let sps = (obs - self.start_obs) as f64 / secs;
            eprintln!(
                "obs {obs}/{} | updates {updates} | success {success} (last block) | {sps:.0} obs/s | ETA {eta}",
                self.budget
            );
            self.last_line = Instant::now();
        }
    }

    /// A long phase begins (`Some(name)`) or ends (`None`): the bar shows
    /// its name while the clock keeps ticking; a log gets a line at the start.
    pub fn phase(&self, name: Option<&str>) {
        if self.quiet {
            return;
        }
        match (&self.bar, name) {
            (Some(b), Some(n)) => b.set_message(format!("| {n} …")),
            (None, Some(n)) => eprintln!("{n} …"),
            _ => {}
        }
    }

    /// Remove the bar (before the closing line).
    pub fn finish(&self) {
        if let Some(b) = &self.bar {
            b.finish_and_clear();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::human;

    #[test]
    fn durations_read_as_a_person_says_them() {
        assert_eq!(human(42.0), "42 s");
        assert_eq!(human(600.0), "10 min");
        assert_eq!(human(3.5 * 3600.0), "3 h 30 min");
        assert_eq!(human(f64::INFINITY), "unknown");
    }
}
