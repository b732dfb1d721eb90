//! Whole jobs that the CLI runs: train-then-evaluate, and the quickstart comparison.
pub mod pusht;
pub mod quickstart;

use std::path::Path;

use anyhow::Context;

use crate::config::RunConfig;
use crate::train::{train, TrainOptions, TrainOutcome};

/// Loads `cfg.task`'s data, writes `run_dir/config.toml` and trains into `run_dir`.
pub fn prepare_and_train(cfg: &RunConfig, run_dir: &Path, opts: &TrainOptions) -> anyhow::Result<TrainOutcome> {
    let data = crate::tasks::episodes_for(cfg)?;
    std::fs::create_dir_all(run_dir).with_context(|| format!("cannot create {}", run_dir.display()))?;
    std::fs::write(run_dir.join("config.toml"), cfg.to_toml()).with_context(|| format!("cannot write {}", run_dir.display()))?;
    train(cfg, &data, run_dir, opts)
}
