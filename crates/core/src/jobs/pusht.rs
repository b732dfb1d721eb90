//! Train a policy on low-dimensional Push-T and evaluate its last (EMA) checkpoint with
//! diffusion_policy's protocol (50 seeds from 100000, 300 steps, mean of per-episode max reward).
use std::path::Path;

use anyhow::Context;

use crate::config::RunConfig;
use crate::diffusion::TorchNoise;
use crate::eval::obstacle::write_json;
use crate::eval::pusht::{evaluate, PushTReport};
use crate::policy::UnetPolicy;
use crate::train::{saved, train, TrainOptions};

/// Evaluates `policy`, loaded from `checkpoint`, into `out_dir` with `cfg.eval`'s protocol.
pub fn evaluate_checkpoint(policy: &UnetPolicy, checkpoint: &Path, out_dir: &Path, cfg: &RunConfig) -> anyhow::Result<PushTReport> {
    let e = &cfg.eval;
    let _rng = crate::torch_rng_lock();
    tch::manual_seed(e.seed as i64);
    let mut report = evaluate(policy, e.episodes, e.seed, e.max_steps, e.num_inference_steps, e.videos, Some(out_dir), &mut TorchNoise)?;
    report.checkpoint = Some(checkpoint.display().to_string());
    report.config_hash = Some(cfg.hash());
    write_json(&out_dir.join("eval.json"), &report)?;
    Ok(report)
}

/// Trains `cfg` into `run_dir`, then evaluates the final checkpoint into `run_dir/eval`.
pub fn train_and_evaluate(cfg: &RunConfig, run_dir: &Path, opts: &TrainOptions) -> anyhow::Result<PushTReport> {
    let data = crate::tasks::episodes_for(cfg)?;
    std::fs::create_dir_all(run_dir).with_context(|| format!("cannot create {}", run_dir.display()))?;
    std::fs::write(run_dir.join("config.toml"), cfg.to_toml()).with_context(|| format!("cannot write {}", run_dir.display()))?;
    let outcome = train(cfg, &data, run_dir, opts)?;
    let (policy, cfg, _) = saved::load_policy(&outcome.checkpoint, true)?;
    evaluate_checkpoint(&policy, &outcome.checkpoint, &run_dir.join("eval"), &cfg)
}
