//! Whole jobs that the CLI runs: train, evaluate a checkpoint on its task, train-then-evaluate,
//! the quickstart comparison, the Push-T comparison table and the execution strategies' grid
//! under inference delay (`diffpolicy bench execution`, [`execution_grid`]).
pub mod comparison;
pub mod execution_grid;
pub mod paper_protocol;
pub mod quickstart;

use std::path::Path;

use anyhow::Context;

use crate::config::RunConfig;
use crate::diffusion::TorchNoise;
pub use crate::eval::TaskReport;
use crate::eval::{evaluate_task, EvalOptions};
use crate::policy::Policy;
use crate::train::{saved, train, TrainOptions, TrainOutcome};

/// A checkpoint of keypoint-Push-T `preset`, trained for 3 steps on two episodes of the shared
/// expert data (batch 8, one thread), in `dir`: a real checkpoint in seconds, for tests that need
/// one (export, serving). `overrides` come after these settings, so they may change them too.
pub fn tiny_checkpoint(dir: &Path, preset: &str, overrides: &[&str]) -> anyhow::Result<std::path::PathBuf> {
    let zarr = crate::fixtures::shared_data_dir().join("pusht_expert_v0.zarr");
    let mut o: Vec<String> = vec![
        format!("task.dataset=\"{}\"", zarr.display()),
        "train.steps=3".into(),
        "train.batch_size=8".into(),
        "train.max_train_episodes=2".into(),
        "train.lr_warmup_steps=1".into(),
        "train.eval_every=0".into(),
        "train.threads=1".into(),
    ];
    o.extend(overrides.iter().map(|s| s.to_string()));
    let cfg = RunConfig::preset(preset)?.with_overrides(&o)?;
    Ok(prepare_and_train(&cfg, dir, &TrainOptions { quiet: true, ..Default::default() })?.checkpoint)
}

/// Loads `cfg.task`'s data, writes `run_dir/config.toml` and trains into `run_dir`.
pub fn prepare_and_train(cfg: &RunConfig, run_dir: &Path, opts: &TrainOptions) -> anyhow::Result<TrainOutcome> {
    // A resume that will be refused must not overwrite the run's config.toml first.
    let latest = saved::latest_path(run_dir);
    if opts.resume && latest.exists() {
        saved::check_resumable(&latest, cfg)?;
    }
    let data = crate::tasks::episodes_for(cfg)?;
    std::fs::create_dir_all(run_dir).with_context(|| format!("cannot create {}", run_dir.display()))?;
    // In a data-parallel run rank 0 writes the run's files, holding the folder's lock (a second
    // trainer on the same --out is refused before it touches config.toml).
    let main = opts.distributed.as_ref().is_none_or(|e| e.rank == 0);
    let _lock = if main { Some(crate::train::run_lock::RunLock::acquire(run_dir)?) } else { None };
    if main {
        crate::atomic::write_atomic(&run_dir.join("config.toml"), cfg.to_toml()?.as_bytes())?;
    }
    train(cfg, &data, run_dir, opts)
}

/// Evaluates `policy`, loaded from `checkpoint`, on its task with `cfg.eval`'s protocol,
/// writing `eval.json` (with the checkpoint and config hash) and plots/videos into `out_dir`.
pub fn evaluate_checkpoint(policy: &Policy, checkpoint: &Path, out_dir: &Path, cfg: &RunConfig, quiet: bool) -> anyhow::Result<TaskReport> {
    let _rng = crate::torch_rng_lock();
    tch::manual_seed(cfg.eval.seed as i64);
    let mut opts = EvalOptions::from_config(cfg, cfg.eval.episodes, Some(out_dir), quiet);
    opts.title = cfg.policy.method_name().into();
    opts.source = Some((checkpoint, cfg));
    evaluate_task(policy, cfg, &opts, &mut TorchNoise)
}

/// Trains `cfg` into `run_dir`, then evaluates the final checkpoint (EMA weights when the run
/// used EMA) into `run_dir/eval`.
pub fn train_and_evaluate(cfg: &RunConfig, run_dir: &Path, opts: &TrainOptions) -> anyhow::Result<(TrainOutcome, TaskReport)> {
    let outcome = prepare_and_train(cfg, run_dir, opts)?;
    anyhow::ensure!(opts.distributed.as_ref().is_none_or(|e| e.rank == 0), "train_and_evaluate: only rank 0 evaluates (call prepare_and_train on the other ranks)");
    let (policy, cfg, _) = saved::load_policy(&outcome.checkpoint, true)?;
    let report = evaluate_checkpoint(&policy, &outcome.checkpoint, &run_dir.join("eval"), &cfg, opts.quiet)?;
    Ok((outcome, report))
}
