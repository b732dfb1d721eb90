//! Closed-loop evaluation of policies in their environments.
pub mod obstacle;
pub mod pusht;

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::config::RunConfig;
use crate::diffusion::NoiseSource;
use crate::policy::{Policy, RecedingHorizon};

/// Options of one evaluation (seeds `seed, seed+1, …`).
pub struct EvalOptions<'a> {
    pub episodes: usize,
    pub seed: u64,
    pub max_steps: usize,
    /// Denoising steps per chunk (0: the scheduler's own setting).
    pub num_inference_steps: usize,
    /// Rollout videos of the first episodes, where the task renders them.
    pub videos: usize,
    /// Where `eval.json` and the plots/videos go (nothing is written when `None`).
    pub out_dir: Option<&'a Path>,
    pub quiet: bool,
    pub title: String,
}

impl<'a> EvalOptions<'a> {
    /// `cfg.eval`'s protocol with `episodes` episodes, writing into `out_dir`.
    pub fn from_config(cfg: &RunConfig, episodes: usize, out_dir: Option<&'a Path>, quiet: bool) -> Self {
        let e = &cfg.eval;
        Self {
            episodes,
            seed: e.seed,
            max_steps: e.max_steps,
            num_inference_steps: e.num_inference_steps,
            videos: e.videos,
            out_dir,
            quiet,
            title: cfg.policy.kind.name().to_string(),
        }
    }
}

/// The task-independent numbers of an evaluation.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq)]
pub struct Score {
    /// Push-T: the mean over episodes of the maximum reward; obstacle: the success rate.
    pub mean_score: f64,
    pub success_rate: f64,
}

/// Evaluates `policy` on `cfg.task`'s environment with `opts`, returning its score.
/// The caller seeds libtorch's generator (and holds [`crate::torch_rng_lock`]).
pub fn evaluate_task(policy: &Policy, cfg: &RunConfig, opts: &EvalOptions, noise: &mut dyn NoiseSource) -> anyhow::Result<Score> {
    match cfg.task.name.as_str() {
        "obstacle" => {
            let r = obstacle::evaluate(policy, &cfg.task.obstacle, opts, noise)?;
            Ok(Score { mean_score: r.success_rate, success_rate: r.success_rate })
        }
        "pusht_lowdim" => {
            let r = pusht::evaluate(policy, opts, noise)?;
            Ok(Score { mean_score: r.mean_score, success_rate: r.success_rate })
        }
        other => anyhow::bail!("task `{other}` has no evaluation"),
    }
}

/// What every `eval.json` starts with: which policy was evaluated, how, and how long it took.
#[derive(Serialize, Deserialize, Clone, Debug)]
pub struct RunInfo {
    pub task: String,
    pub checkpoint: Option<String>,
    pub config_hash: Option<String>,
    pub policy_kind: String,
    pub num_inference_steps: usize,
    pub n_episodes: usize,
    pub wall_s: f64,
    /// Batched policy calls (re-plans) made.
    pub policy_calls: usize,
    /// Seconds spent inside those calls (the rest of `wall_s` is the environment).
    #[serde(default)]
    pub policy_s: f64,
}

impl RunInfo {
    /// The header of an evaluation of `policy` on `task` that used `runner`.
    pub fn new(task: &str, policy: &Policy, opts: &EvalOptions, runner: &RecedingHorizon, wall_s: f64) -> Self {
        Self {
            task: task.into(),
            checkpoint: None,
            config_hash: None,
            policy_kind: policy.kind().name().into(),
            num_inference_steps: opts.num_inference_steps,
            n_episodes: opts.episodes,
            wall_s,
            policy_calls: runner.plans,
            policy_s: runner.policy_s,
        }
    }

    /// Records the checkpoint and config a report belongs to.
    pub fn set_source(&mut self, checkpoint: &std::path::Path, cfg: &crate::config::RunConfig) {
        self.checkpoint = Some(checkpoint.display().to_string());
        self.config_hash = Some(cfg.hash());
    }
}
