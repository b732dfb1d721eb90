//! `metrics.jsonl`: one JSON object per logged step, appended as training goes.
//!
//! On resume the log is truncated to the checkpoint's step, so steps that ran after the last
//! checkpoint (and will run again) are not logged twice.
use std::io::{BufRead, Write};
use std::path::{Path, PathBuf};

use anyhow::Context;
use serde::{Deserialize, Serialize};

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

/// An open metrics file.
pub struct MetricsLog {
    path: PathBuf,
    file: std::fs::File,
}

impl MetricsLog {
    /// Opens `path` for appending, keeping only records with `step <= keep_up_to`.
    pub fn open(path: &Path, keep_up_to: usize) -> anyhow::Result<Self> {
        let kept: Vec<Record> = if path.exists() && keep_up_to > 0 {
            read(path)?.into_iter().filter(|r| r.step <= keep_up_to).collect()
        } else {
            Vec::new()
        };
        let mut file = std::fs::File::create(path).with_context(|| format!("cannot write {}", path.display()))?;
        for r in &kept {
            writeln!(file, "{}", serde_json::to_string(r)?)?;
        }
        Ok(Self { path: path.to_path_buf(), file })
    }

    pub fn write(&mut self, r: &Record) -> anyhow::Result<()> {
        writeln!(self.file, "{}", serde_json::to_string(r)?).with_context(|| format!("cannot write {}", self.path.display()))?;
        self.file.flush()?;
        Ok(())
    }
}

/// Reads every record of a metrics file.
pub fn read(path: &Path) -> anyhow::Result<Vec<Record>> {
    let f = std::fs::File::open(path).with_context(|| format!("cannot open {}", path.display()))?;
    let mut out = Vec::new();
    for (i, line) in std::io::BufReader::new(f).lines().enumerate() {
        let line = line?;
        if line.trim().is_empty() {
            continue;
        }
        out.push(serde_json::from_str(&line).with_context(|| format!("{}:{}: not a metrics record", path.display(), i + 1))?);
    }
    Ok(out)
}
