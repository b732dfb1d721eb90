//! The main job: train a diffusion policy and a BC-MSE baseline on the obstacle task from the
//! same demonstrations, evaluate both over the same seeded episodes, and print a table.
//!
//! The diffusion policy should succeed in most episodes and pass on both sides; BC-MSE
//! averages the two modes of the demonstrations and drives into the obstacle.
use std::path::{Path, PathBuf};

use anyhow::Context;
use serde::{Deserialize, Serialize};

use super::TaskReport;
use crate::config::{PolicyKind, RunConfig};
use crate::atomic::write_json;
use crate::eval::obstacle::EvalReport;
use crate::train::TrainOptions;

/// One row of the comparison.
#[derive(Serialize, Deserialize, Clone, Debug)]
pub struct Row {
    pub policy: String,
    pub params: i64,
    pub train_steps: usize,
    pub train_wall_s: f64,
    pub final_loss: f64,
    pub checkpoint: PathBuf,
    pub eval: EvalReport,
}

/// Trains `cfg` on its task's demonstrations into `run_dir`, then evaluates its checkpoint
/// (EMA weights when the run used EMA) into `run_dir/eval`.
pub fn train_and_evaluate(cfg: &RunConfig, run_dir: &Path, opts: &TrainOptions) -> anyhow::Result<Row> {
    let (outcome, report) = super::train_and_evaluate(cfg, run_dir, opts)?;
    let TaskReport::Obstacle(eval) = report else {
        anyhow::bail!("the quickstart comparison runs on the obstacle task, not `{}`", cfg.task.name);
    };
    Ok(Row {
        policy: cfg.policy.kind.method_name().into(),
        params: outcome.num_params,
        train_steps: outcome.step,
        train_wall_s: outcome.wall_s,
        final_loss: outcome.final_loss,
        checkpoint: outcome.checkpoint,
        eval,
    })
}

/// Trains and evaluates the diffusion policy and BC-MSE from `base` (only `policy.kind`
/// differs), writing `out_dir/{diffusion,bc_mse}/…` and `out_dir/summary.{json,md}`.
pub fn run(base: &RunConfig, out_dir: &Path, opts: &TrainOptions) -> anyhow::Result<Vec<Row>> {
    let mut rows = Vec::new();
    for (kind, dir) in [(PolicyKind::Diffusion, "diffusion"), (PolicyKind::BcMse, "bc_mse")] {
        let mut cfg = base.clone();
        cfg.policy.kind = kind;
        if !opts.quiet {
            eprintln!("== {} ==", kind.method_name());
        }
        rows.push(train_and_evaluate(&cfg, &out_dir.join(dir), opts)?);
    }
    write_json(&out_dir.join("summary.json"), &rows)?;
    std::fs::write(out_dir.join("summary.md"), table(&rows)).with_context(|| format!("cannot write {}", out_dir.display()))?;
    Ok(rows)
}

/// The comparison as a Markdown table.
pub fn table(rows: &[Row]) -> String {
    let mut s = String::from(
        "| policy | params | train steps | train time | success | collided | left | right |\n|---|---:|---:|---:|---:|---:|---:|---:|\n",
    );
    for r in rows {
        s += &format!(
            "| {} | {:.2}M | {} | {:.0} s | {:.0}% | {:.0}% | {:.0}% | {:.0}% |\n",
            r.policy,
            r.params as f64 / 1e6,
            r.train_steps,
            r.train_wall_s,
            100.0 * r.eval.success_rate,
            100.0 * r.eval.collision_rate,
            100.0 * r.eval.left_share,
            100.0 * r.eval.right_share
        );
    }
    s
}
