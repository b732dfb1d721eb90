//! `metrics.jsonl` (one JSON object per logged step) and `evals.jsonl` (one per in-loop
//! evaluation), appended as training goes.
//!
//! On resume the log is truncated to the checkpoint's step, so steps that ran after the last
//! checkpoint (and will run again) are not logged twice.
use std::io::{BufRead, Write};
use std::path::{Path, PathBuf};

use anyhow::Context;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

/// A record that belongs to a training step.
pub trait Stepped {
    fn step(&self) -> usize;
}

/// One logged step.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct Record {
    pub step: usize,
    pub train_loss: f64,
    pub val_loss: Option<f64>,
    pub lr: f64,
    pub grad_norm: Option<f64>,
    pub elapsed_s: f64,
}

impl Stepped for Record {
    fn step(&self) -> usize {
        self.step
    }
}

/// One in-loop closed-loop evaluation (on the EMA weights when the run uses EMA).
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct EvalRecord {
    pub step: usize,
    pub mean_score: f64,
    pub success_rate: f64,
    pub episodes: usize,
    /// Seconds the evaluation took.
    pub eval_s: f64,
    pub elapsed_s: f64,
}

impl Stepped for EvalRecord {
    fn step(&self) -> usize {
        self.step
    }
}

/// An open metrics file.
pub struct MetricsLog {
    path: PathBuf,
    file: std::fs::File,
}

impl MetricsLog {
    /// Opens `path` for appending, keeping only records with `step <= keep_up_to`.
    pub fn open<T: Serialize + DeserializeOwned + Stepped>(path: &Path, keep_up_to: usize) -> anyhow::Result<Self> {
        let kept: Vec<T> = if path.exists() && keep_up_to > 0 {
            read::<T>(path)?.into_iter().filter(|r| r.step() <= keep_up_to).collect()
        } else {
            Vec::new()
        };
        let mut file = std::fs::File::create(path).with_context(|| format!("cannot write {}", path.display()))?;
        for r in &kept {
            writeln!(file, "{}", serde_json::to_string(r)?)?;
        }
        Ok(Self { path: path.to_path_buf(), file })
    }

    pub fn write<T: Serialize>(&mut self, r: &T) -> anyhow::Result<()> {
        writeln!(self.file, "{}", serde_json::to_string(r)?).with_context(|| format!("cannot write {}", self.path.display()))?;
        self.file.flush()?;
        Ok(())
    }
}

/// Reads every record of a metrics file.
pub fn read<T: DeserializeOwned>(path: &Path) -> anyhow::Result<Vec<T>> {
    let f = std::fs::File::open(path).with_context(|| format!("cannot open {}", path.display()))?;
    let mut out = Vec::new();
    for (i, line) in std::io::BufReader::new(f).lines().enumerate() {
        let line = line?;
        if line.trim().is_empty() {
            continue;
        }
        out.push(serde_json::from_str(&line).with_context(|| format!("{}:{}: not a valid record", path.display(), i + 1))?);
    }
    Ok(out)
}
