//! Closed-loop evaluation of policies in their environments.
pub mod eef_paths;
pub mod obstacle;
pub mod point_cloud_plot;
pub mod pusht;
pub mod robomimic;

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::config::{RunConfig, TaskName};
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
    /// The checkpoint and run config evaluated, recorded in `eval.json` (path and config hash).
    pub source: Option<(&'a Path, &'a RunConfig)>,
    /// Point-cloud Push-T: how observations are rendered (the task's point clouds, with the
    /// evaluation camera when `eval.camera` moves it).
    pub point_cloud: Option<diffpolicy_pusht::point_cloud::PointCloudConfig>,
    /// Image Push-T: the camera's yaw at evaluation, degrees (`eval.image_yaw_deg`).
    pub image_yaw_deg: f64,
    /// The chunk strategy and the simulated inference delay (`eval.execution`, `eval.delay_steps`).
    pub execution: crate::policy::Execution,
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
            source: None,
            point_cloud: (cfg.task.name == TaskName::PushtPointCloud).then(|| {
                let mut pc = cfg.task.point_cloud.clone().unwrap_or_default();
                if let Some(cam) = &e.camera {
                    pc.camera = cam.clone();
                }
                pc
            }),
            image_yaw_deg: e.image_yaw_deg,
            // Checked when the config was validated.
            execution: e.execution().unwrap_or_default(),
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

/// The `eval.json` of one evaluation, by task.
#[derive(Clone, Debug)]
pub enum TaskReport {
    Obstacle(obstacle::EvalReport),
    PushT(pusht::PushTReport),
    Robomimic(robomimic::RobomimicReport),
}

impl TaskReport {
    pub fn score(&self) -> Score {
        match self {
            TaskReport::Obstacle(r) => Score { mean_score: r.success_rate, success_rate: r.success_rate },
            TaskReport::PushT(r) => Score { mean_score: r.mean_score, success_rate: r.success_rate },
            TaskReport::Robomimic(r) => Score { mean_score: r.mean_score, success_rate: r.success_rate },
        }
    }

    /// Per-episode scores and successes, in seed order (obstacle: the score is the success).
    pub fn episode_outcomes(&self) -> (Vec<f64>, Vec<bool>) {
        match self {
            TaskReport::Obstacle(r) => r.episodes.iter().map(|e| (f64::from(u8::from(e.success)), e.success)).unzip(),
            TaskReport::PushT(r) => r.episodes.iter().map(|e| (e.max_reward, e.success)).unzip(),
            TaskReport::Robomimic(r) => r.episodes.iter().map(|e| (e.max_reward, e.success)).unzip(),
        }
    }

    /// Environment steps per second over the whole evaluation (policy time included).
    pub fn env_steps_per_s(&self) -> f64 {
        let steps: usize = match self {
            TaskReport::Obstacle(r) => r.episodes.iter().map(|e| e.steps).sum(),
            TaskReport::PushT(r) => r.episodes.iter().map(|e| e.steps).sum(),
            TaskReport::Robomimic(r) => return r.env_steps_per_s,
        };
        steps as f64 / self.run().wall_s.max(1e-9)
    }

    pub fn run(&self) -> &RunInfo {
        match self {
            TaskReport::Obstacle(r) => &r.run,
            TaskReport::PushT(r) => &r.run,
            TaskReport::Robomimic(r) => &r.run,
        }
    }

    /// One line for the terminal.
    pub fn summary(&self) -> String {
        let run = self.run();
        let per_call = run.ms_per_call();
        let mut tail = format!("({} episodes, {:.1} s, {} policy calls of {per_call:.1} ms)", run.n_episodes, run.wall_s, run.policy_calls);
        let e = &run.execution;
        if e.execution != "sync" || e.delay_steps > 0 {
            tail += &format!(
                "  {} with a {}-step delay: {} steps waited, boundary jump {:.4}, jerk {:.4}",
                e.execution, e.delay_steps, e.wait_steps, e.smoothness.boundary_jump, e.smoothness.jerk
            );
        }
        match self {
            TaskReport::Obstacle(r) => format!(
                "success {:.1}%  collided {:.1}%  left {:.1}%  right {:.1}%  {tail}",
                100.0 * r.success_rate,
                100.0 * r.collision_rate,
                100.0 * r.left_share,
                100.0 * r.right_share
            ),
            TaskReport::PushT(r) => format!("mean score {:.3}  success {:.1}%  {tail}", r.mean_score, 100.0 * r.success_rate),
            TaskReport::Robomimic(r) => format!("{} success {:.1}%  {:.0} env steps/s  {tail}", r.robomimic_task, 100.0 * r.success_rate, r.env_steps_per_s),
        }
    }
}

/// Evaluates `policy` on `cfg.task`'s environment with `opts` (writing `eval.json` and plots or
/// videos into `opts.out_dir` when given). The caller seeds libtorch's generator (and holds
/// [`crate::torch_rng_lock`]).
pub fn evaluate_task(policy: &Policy, cfg: &RunConfig, opts: &EvalOptions, noise: &mut dyn NoiseSource) -> anyhow::Result<TaskReport> {
    match cfg.task.name {
        TaskName::Obstacle => Ok(TaskReport::Obstacle(obstacle::evaluate(policy, &cfg.task.obstacle, opts, noise)?)),
        TaskName::PushtLowdim | TaskName::PushtImage | TaskName::PushtPointCloud => Ok(TaskReport::PushT(pusht::evaluate(policy, opts, noise)?)),
        TaskName::Lerobot => anyhow::bail!("task `lerobot` has no evaluation: a LeRobot dataset comes with no simulator"),
        TaskName::Robomimic => {
            let r = cfg.task.robomimic.as_ref().ok_or_else(|| anyhow::anyhow!("task `robomimic` needs [task.robomimic]"))?;
            Ok(TaskReport::Robomimic(robomimic::evaluate(policy, r, opts, noise)?))
        }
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
    /// The engine of the policy calls (`tch` or `native`) and its weights' precision.
    #[serde(default = "tch_name")]
    pub runtime: String,
    #[serde(default = "f32_name")]
    pub precision: String,
    /// The CPU model, its instruction sets and the native kernel path this process takes
    /// (`CpuFeatures::describe`): the machine beside the figures.
    #[serde(default)]
    pub cpu: String,
    /// The chunk strategy, the simulated inference delay, the waiting and the smoothness.
    #[serde(flatten)]
    pub execution: crate::policy::ExecutionReport,
}

fn tch_name() -> String {
    "tch".into()
}

fn f32_name() -> String {
    "f32".into()
}

impl RunInfo {
    /// Milliseconds per (batched) policy call.
    pub fn ms_per_call(&self) -> f64 {
        1e3 * self.policy_s / self.policy_calls.max(1) as f64
    }

    /// The header of an evaluation of `policy` on `task` that used `runner`.
    pub fn new(task: &str, policy: &Policy, opts: &EvalOptions, runner: &RecedingHorizon, wall_s: f64) -> Result<Self, crate::config::ConfigError> {
        Ok(Self {
            task: task.into(),
            checkpoint: opts.source.map(|(checkpoint, _)| checkpoint.display().to_string()),
            config_hash: opts.source.map(|(_, cfg)| cfg.hash()).transpose()?,
            policy_kind: policy.kind().name().into(),
            num_inference_steps: opts.num_inference_steps,
            n_episodes: opts.episodes,
            wall_s,
            policy_calls: runner.plans,
            policy_s: runner.policy_s,
            runtime: policy.engine().0.into(),
            precision: policy.engine().1.name().into(),
            cpu: crate::runtime::cpu::CpuFeatures::detect().describe(),
            execution: runner.execution_report(),
        })
    }

}
