//! Train a policy on low-dimensional Push-T and evaluate its last (EMA) checkpoint with
//! diffusion_policy's protocol (50 seeds from 100000, 300 steps, mean of per-episode max reward).
use std::path::Path;

use crate::config::RunConfig;
use crate::diffusion::TorchNoise;
use crate::eval::obstacle::write_json;
use crate::eval::pusht::{evaluate, PushTReport};
use crate::policy::UnetPolicy;
use crate::train::{saved, TrainOptions};

/// Evaluates `policy`, loaded from `checkpoint`, into `out_dir` with `cfg.eval`'s protocol.
pub fn evaluate_checkpoint(policy: &UnetPolicy, checkpoint: &Path, out_dir: &Path, cfg: &RunConfig) -> anyhow::Result<PushTReport> {
    let e = &cfg.eval;
    let _rng = crate::torch_rng_lock();
    tch::manual_seed(e.seed as i64);
    let mut report = evaluate(policy, e.episodes, e.seed, e.max_steps, e.num_inference_steps, e.videos, Some(out_dir), &mut TorchNoise)?;
    report.run.set_source(checkpoint, cfg);
    write_json(&out_dir.join("eval.json"), &report)?;
    Ok(report)
}

/// Trains `cfg` into `run_dir`, then evaluates the final checkpoint into `run_dir/eval`.
pub fn train_and_evaluate(cfg: &RunConfig, run_dir: &Path, opts: &TrainOptions) -> anyhow::Result<PushTReport> {
    let outcome = super::prepare_and_train(cfg, run_dir, opts)?;
    let (policy, cfg, _) = saved::load_policy(&outcome.checkpoint, true)?;
    evaluate_checkpoint(&policy, &outcome.checkpoint, &run_dir.join("eval"), &cfg)
}
