//! One logger, several sinks (SB3's design): `record(key, value)` collects
//! scalars, `dump(step)` writes them as one row to every sink.
//!
//! Sinks: `metrics.jsonl` (one JSON object per row, keys sorted, the file
//! the determinism tests compare), a TensorBoard event file, and an
//! in-memory history used for the end-of-run plot. Keys under `time/` (wall
//! clock, throughput) are not deterministic, so they go to `timing.jsonl`
//! and TensorBoard but never into `metrics.jsonl`.
//!
//! Metric names follow STYLE.md §6: `area/name`, lowercase.

pub mod plot;
pub mod tensorboard;

use std::collections::BTreeMap;
use std::fs::{File, OpenOptions};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

/// Prefix of keys that depend on the wall clock.
pub const TIME_PREFIX: &str = "time/";

/// Writes metric rows to a run folder.
pub struct Logger {
    pending: BTreeMap<String, f64>,
    metrics: BufWriter<File>,
    timing: BufWriter<File>,
    tb: Option<tensorboard::EventWriter>,
    history: Vec<(u64, BTreeMap<String, f64>)>,
    dir: PathBuf,
}

impl Logger {
    /// Open (append to) `metrics.jsonl` and `timing.jsonl` in `dir` and start a
    /// TensorBoard event file there.
    ///
    /// # Errors
    /// If a file cannot be created or written, with the path in the message.
    pub fn open(dir: &Path, tensorboard: bool) -> anyhow::Result<Self> {
        use anyhow::Context;
        let open = |name: &str| -> anyhow::Result<BufWriter<File>> {
            let p = dir.join(name);
            let f = OpenOptions::new()
                .create(true)
                .append(true)
                .open(&p)
                .with_context(|| format!("cannot open {} for writing", p.display()))?;
            Ok(BufWriter::new(f))
        };
        let tb = if tensorboard {
            Some(tensorboard::EventWriter::create(dir).with_context(|| {
                format!("cannot create a TensorBoard file in {}", dir.display())
            })?)
        } else {
            None
        };
        Ok(Self {
            pending: BTreeMap::new(),
            metrics: open("metrics.jsonl")?,
            timing: open("timing.jsonl")?,
            tb,
            history: Vec::new(),
            dir: dir.to_path_buf(),
        })
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// Set `key` to `value` for the next row.
    pub fn record(&mut self, key: &str, value: f64) {
        self.pending.insert(key.to_string(), value);
    }

    /// Write the pending values as one row at `step` (observations) and clear them.
    ///
    /// # Errors
    /// If a sink cannot be written.
    pub fn dump(&mut self, step: u64) -> anyhow::Result<()> {
        if self.pending.is_empty() {
            return Ok(());
        }
        let row = std::mem::take(&mut self.pending);
        let (timing, metrics): (BTreeMap<_, _>, BTreeMap<_, _>) = row
            .iter()
            .map(|(k, v)| (k.clone(), *v))
            .partition(|(k, _)| k.starts_with(TIME_PREFIX));
        if !metrics.is_empty() {
            writeln!(self.metrics, "{}", json_row(step, &metrics))?;
        }
        if !timing.is_empty() {
            writeln!(self.timing, "{}", json_row(step, &timing))?;
        }
        if let Some(tb) = &mut self.tb {
            let scalars: Vec<(&str, f32)> =
                row.iter().map(|(k, v)| (k.as_str(), *v as f32)).collect();
            tb.scalars(step as i64, &scalars)?;
        }
        self.history.push((step, metrics));
        Ok(())
    }

    /// Rows written so far by this logger (deterministic keys only).
    pub fn history(&self) -> &[(u64, BTreeMap<String, f64>)] {
        &self.history
    }

    /// Flush every sink to disk.
    pub fn flush(&mut self) -> anyhow::Result<()> {
        self.metrics.flush()?;
        self.timing.flush()?;
        if let Some(tb) = &mut self.tb {
            tb.flush()?;
        }
        Ok(())
    }
}

/// `{"step":S,"a/b":1.5,...}` with keys in sorted order and shortest
/// round-trip floats, so identical runs give identical bytes. Non-finite
/// values are written as `null`.
pub fn json_row(step: u64, values: &BTreeMap<String, f64>) -> String {
    let mut s = format!("{{\"step\":{step}");
    for (k, v) in values {
        let val = if v.is_finite() {
            serde_json::Number::from_f64(*v).map_or("null".to_string(), |n| n.to_string())
        } else {
            "null".to_string()
        };
        s.push_str(&format!(
            ",{}:{}",
            serde_json::Value::String(k.clone()),
            val
        ));
    }
    s.push('}');
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_split_time_keys_and_read_back() {
        let dir = std::env::temp_dir().join(format!("ether-log-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut log = Logger::open(&dir, true).unwrap();
        log.record("rollout/success_ratio", 0.25);
        log.record("time/sps", 1234.5);
        log.dump(256).unwrap();
        log.record("train/td_loss", f64::NAN);
        log.dump(512).unwrap();
        log.flush().unwrap();
        let metrics = std::fs::read_to_string(dir.join("metrics.jsonl")).unwrap();
        assert_eq!(
            metrics,
            "{\"step\":256,\"rollout/success_ratio\":0.25}\n{\"step\":512,\"train/td_loss\":null}\n"
        );
        let timing = std::fs::read_to_string(dir.join("timing.jsonl")).unwrap();
        assert_eq!(timing, "{\"step\":256,\"time/sps\":1234.5}\n");
        assert_eq!(log.history().len(), 2);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
