//! Whole jobs that the CLI runs: train, evaluate a checkpoint on its task, train-then-evaluate,
//! the quickstart comparison and the Push-T comparison table.
pub mod comparison;
pub mod quickstart;

use std::path::Path;

use anyhow::Context;

use crate::config::RunConfig;
use crate::diffusion::TorchNoise;
use crate::eval::obstacle::{write_json, EvalReport};
use crate::eval::pusht::PushTReport;
use crate::eval::{EvalOptions, Score};
use crate::policy::Policy;
use crate::train::{saved, train, TrainOptions, TrainOutcome};

/// Loads `cfg.task`'s data, writes `run_dir/config.toml` and trains into `run_dir`.
pub fn prepare_and_train(cfg: &RunConfig, run_dir: &Path, opts: &TrainOptions) -> anyhow::Result<TrainOutcome> {
    let data = crate::tasks::episodes_for(cfg)?;
    std::fs::create_dir_all(run_dir).with_context(|| format!("cannot create {}", run_dir.display()))?;
    std::fs::write(run_dir.join("config.toml"), cfg.to_toml()).with_context(|| format!("cannot write {}", run_dir.display()))?;
    train(cfg, &data, run_dir, opts)
}

/// The `eval.json` of one evaluation, by task.
#[derive(Clone, Debug)]
pub enum TaskReport {
    Obstacle(EvalReport),
    PushT(PushTReport),
}

impl TaskReport {
    pub fn score(&self) -> Score {
        match self {
            TaskReport::Obstacle(r) => Score { mean_score: r.success_rate, success_rate: r.success_rate },
            TaskReport::PushT(r) => Score { mean_score: r.mean_score, success_rate: r.success_rate },
        }
    }

    pub fn run(&self) -> &crate::eval::RunInfo {
        match self {
            TaskReport::Obstacle(r) => &r.run,
            TaskReport::PushT(r) => &r.run,
        }
    }

    /// One line for the terminal.
    pub fn summary(&self) -> String {
        let run = self.run();
        let per_call = 1e3 * run.policy_s / run.policy_calls.max(1) as f64;
        let tail = format!("({} episodes, {:.1} s, {} policy calls of {per_call:.1} ms)", run.n_episodes, run.wall_s, run.policy_calls);
        match self {
            TaskReport::Obstacle(r) => format!(
                "success {:.1}%  collided {:.1}%  left {:.1}%  right {:.1}%  {tail}",
                100.0 * r.success_rate,
                100.0 * r.collision_rate,
                100.0 * r.left_share,
                100.0 * r.right_share
            ),
            TaskReport::PushT(r) => format!("mean score {:.3}  success {:.1}%  {tail}", r.mean_score, 100.0 * r.success_rate),
        }
    }
}

/// Evaluates `policy`, loaded from `checkpoint`, on its task with `cfg.eval`'s protocol,
/// writing `eval.json` (with the checkpoint and config hash) and plots/videos into `out_dir`.
pub fn evaluate_checkpoint(policy: &Policy, checkpoint: &Path, out_dir: &Path, cfg: &RunConfig, quiet: bool) -> anyhow::Result<TaskReport> {
    let _rng = crate::torch_rng_lock();
    tch::manual_seed(cfg.eval.seed as i64);
    let mut opts = EvalOptions::from_config(cfg, cfg.eval.episodes, Some(out_dir), quiet);
    opts.title = quickstart::policy_name(cfg.policy.kind).into();
    let report = match cfg.task.name.as_str() {
        "obstacle" => {
            let mut r = crate::eval::obstacle::evaluate(policy, &cfg.task.obstacle, &opts, &mut TorchNoise)?;
            r.run.set_source(checkpoint, cfg);
            write_json(&out_dir.join("eval.json"), &r)?;
            TaskReport::Obstacle(r)
        }
        "pusht_lowdim" => {
            let mut r = crate::eval::pusht::evaluate(policy, &opts, &mut TorchNoise)?;
            r.run.set_source(checkpoint, cfg);
            write_json(&out_dir.join("eval.json"), &r)?;
            TaskReport::PushT(r)
        }
        other => anyhow::bail!("task `{other}` has no evaluation"),
    };
    Ok(report)
}

/// Trains `cfg` into `run_dir`, then evaluates the final checkpoint (EMA weights when the run
/// used EMA) into `run_dir/eval`.
pub fn train_and_evaluate(cfg: &RunConfig, run_dir: &Path, opts: &TrainOptions) -> anyhow::Result<(TrainOutcome, TaskReport)> {
    let outcome = prepare_and_train(cfg, run_dir, opts)?;
    let (policy, cfg, _) = saved::load_policy(&outcome.checkpoint, true)?;
    let report = evaluate_checkpoint(&policy, &outcome.checkpoint, &run_dir.join("eval"), &cfg, opts.quiet)?;
    Ok((outcome, report))
}
