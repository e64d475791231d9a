//! Rewards stored for learning (spec §3.2): every stored transition's env
//! reward is rewritten into a *feedback*. Used for original episodes and for
//! relabelled copies alike, so every agent in a comparison shares one scheme.

use crate::config::FeedbackConfig;

/// Feedback for each step of an episode (or relabelled copy) given which
/// steps count as successes; `t` is the 0-based index inside the copy.
///
/// success step: `success · (1 − t / max_steps)` with length shaping, else
/// `success`; every other step: `failure`.
pub fn feedbacks(success_steps: &[bool], cfg: &FeedbackConfig, max_steps: u32) -> Vec<f32> {
    success_steps
        .iter()
        .enumerate()
        .map(|(t, &ok)| {
            if !ok {
                cfg.failure
            } else if cfg.length_shaping {
                cfg.success * (1.0 - t as f32 / max_steps as f32)
            } else {
                cfg.success
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shaping_scales_the_success_step_only() {
        let cfg = FeedbackConfig::default();
        let f = feedbacks(&[false, false, false, false, true], &cfg, 40);
        assert_eq!(f, vec![-1.0, -1.0, -1.0, -1.0, 1.0 - 4.0 / 40.0]);
        let flat = FeedbackConfig {
            length_shaping: false,
            ..cfg
        };
        assert_eq!(feedbacks(&[true], &flat, 40), vec![1.0]);
    }
}
