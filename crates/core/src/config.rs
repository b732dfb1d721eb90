//! Run configuration: one TOML document with `[task]`, `[policy]`, `[train]` and `[eval]` tables.
//!
//! Configs start from a built-in preset (the TOML files in `configs/` at the repository root,
//! compiled in), optionally replaced by a user's TOML file, then patched with `--set key=value`
//! overrides. Every key is checked: an unknown key is an error that names it, and the resolved
//! config is stored in every checkpoint so a run can be reproduced or resumed exactly.
use std::path::Path;

use serde::{Deserialize, Serialize};
use sha2::Digest;

pub use crate::policy::config::{NoiseNetKind, PolicyConfig, PolicyKind};
use crate::policy::{Policy, Sampling};
use crate::nn::ema::EmaConfig;
pub use crate::nn::lr_schedule::LrScheduleKind;

/// Errors from reading, patching or validating a configuration.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read config file {path}")]
    Read { path: String, source: std::io::Error },
    #[error("invalid config {origin}: {message}")]
    Parse { origin: String, message: String },
    #[error("unknown config key `{key}`{hint}")]
    UnknownKey { key: String, hint: String },
    #[error("invalid override `{0}`: expected key=value")]
    BadOverride(String),
    #[error("unknown preset `{name}` (available: {available})")]
    UnknownPreset { name: String, available: String },
    #[error("invalid config value for `{key}`: {message}")]
    Invalid { key: String, message: String },
    #[error("the config cannot be written as TOML: {0}")]
    Serialize(String),
}

/// Which data a run trains on and which environment evaluates it.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct TaskConfig {
    /// `obstacle` (the built-in multimodal 2-D task), `pusht_lowdim` (keypoint Push-T),
    /// `pusht_image` (agent position + 96×96 camera; needs `[policy.image]`),
    /// `pusht_point_cloud` (agent position + a depth camera's point cloud, DP3; needs
    /// `[policy.point_cloud]`) or
    /// `lerobot` (the low-dimensional features of a LeRobot v3.0 dataset; no evaluation).
    pub name: TaskName,
    /// The dataset of tasks that train from a file: a zarr replay buffer (`pusht_lowdim`) or a
    /// LeRobot dataset root (`lerobot`).
    #[serde(default)]
    pub dataset: String,
    /// Number of scripted demonstrations to generate when the task makes its own data.
    pub n_demos: usize,
    /// Seed of the demonstration generator.
    pub demo_seed: u64,
    /// Geometry and dynamics of the obstacle task (defaults: the documented layout).
    #[serde(default)]
    pub obstacle: diffpolicy_obstacle::ObstacleConfig,
    /// `lerobot`: train on the low-dimensional features alone, leaving the cameras out.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub skip_video: bool,
    /// `lerobot`: fit the normalizer to the frames instead of taking `meta/stats.json`'s min/max.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub recompute_stats: bool,
    /// `lerobot`: how camera frames are loaded (default `auto`; the batches are the same
    /// either way).
    #[serde(default, skip_serializing_if = "VideoLoading::is_auto")]
    pub video_loading: VideoLoading,
    /// `pusht_point_cloud`: the virtual depth camera, point count and colour of the point
    /// clouds, in training data and evaluation alike (absent: the defaults). Its FPS seeds are
    /// `demo_seed + frame` for the data.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub point_cloud: Option<diffpolicy_pusht::point_cloud::PointCloudConfig>,
    /// `robomimic`: the task, its observation and action layout, and the simulator workers.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub robomimic: Option<RobomimicConfig>,
}

/// `[task.robomimic]`: a robomimic task trained from a robomimic hdf5 file (or its zarr
/// conversion) and evaluated in robosuite through the simulator bridge.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RobomimicConfig {
    /// `lift`, `can`, `square` or `transport`.
    pub task: diffpolicy_robomimic::Task,
    /// diffusion_policy's absolute actions (position, 6-D rotation, gripper per arm, from the
    /// recorded controller goals `actions_abs`) and absolute control at evaluation; `false`:
    /// robomimic's delta actions.
    #[serde(default = "yes")]
    pub abs_action: bool,
    /// The low-dim observation keys, concatenated in this order (default: diffusion_policy's
    /// `object`, `robot0_eef_pos`, `robot0_eef_quat`, `robot0_gripper_qpos`, and robot1's).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub obs_keys: Vec<String>,
    /// Simulator worker processes at evaluation (each steps its share of the episodes).
    #[serde(default = "two")]
    pub workers: usize,
    /// At most this many episodes alive at once at evaluation (0: all of them): the episodes run
    /// in waves of this size on the same workers, so memory is bounded (a Transport env with its
    /// renderer takes ~650 MB; 50 at once did not fit in 24 GB). The numbers depend on it (the
    /// policy's noise is drawn per batch), so it is part of the run's config.
    #[serde(default, skip_serializing_if = "is_zero_usize")]
    pub max_live_episodes: usize,
    /// The frame of absolute goals: `base` (robosuite 1.5, our generated data) or `world`
    /// (robomimic's released `*_abs.hdf5`, made with robosuite 1.2).
    #[serde(default = "base_frame")]
    pub abs_frame: String,
}

fn yes() -> bool {
    true
}
fn two() -> usize {
    2
}
fn base_frame() -> String {
    "base".into()
}

impl RobomimicConfig {
    /// The observation keys in use.
    pub fn keys(&self) -> Vec<String> {
        if self.obs_keys.is_empty() {
            self.task.lowdim_keys()
        } else {
            self.obs_keys.clone()
        }
    }
}

/// Which task a run trains on (`task.name`), as TOML spells it.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum TaskName {
    /// The built-in multimodal 2-D task (its demonstrations are generated).
    Obstacle,
    /// Keypoint Push-T from a zarr replay buffer.
    PushtLowdim,
    /// Image Push-T (agent position + one 96×96 camera) from a zarr replay buffer.
    PushtImage,
    /// Point-cloud Push-T (agent position + a depth camera's points, DP3).
    PushtPointCloud,
    /// A LeRobot v3.0 (or v2.1) dataset; no simulator to evaluate in.
    Lerobot,
    /// A robomimic task (`[task.robomimic]`) from a robomimic hdf5 file, evaluated in robosuite.
    Robomimic,
}

impl TaskName {
    /// The name as TOML spells it.
    pub fn name(&self) -> &'static str {
        match self {
            Self::Obstacle => "obstacle",
            Self::PushtLowdim => "pusht_lowdim",
            Self::PushtImage => "pusht_image",
            Self::PushtPointCloud => "pusht_point_cloud",
            Self::Lerobot => "lerobot",
            Self::Robomimic => "robomimic",
        }
    }

    /// Whether the task evaluates in the Push-T environment.
    pub fn is_pusht(&self) -> bool {
        matches!(self, Self::PushtLowdim | Self::PushtImage | Self::PushtPointCloud)
    }
}

impl std::fmt::Display for TaskName {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// How a LeRobot dataset's camera frames reach the training batches.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, Default, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum VideoLoading {
    /// `memory` when every decoded frame fits in 4 GiB, else `stream`.
    #[default]
    Auto,
    /// Decode every frame once, up front, into memory (fastest per step).
    Memory,
    /// Decode each batch's frames when it is built, through a bounded frame cache (512 MiB of
    /// frames), with the next batch's frames decoded in the background during the current step.
    Stream,
}

impl VideoLoading {
    /// Whether this is the default (`auto`).
    pub fn is_auto(&self) -> bool {
        *self == Self::Auto
    }
}

/// The optimisation loop.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct TrainingConfig {
    pub seed: u64,
    /// Optimizer steps (batches) in total.
    pub steps: usize,
    pub batch_size: usize,
    pub lr: f64,
    pub betas: [f64; 2],
    pub eps: f64,
    pub weight_decay: f64,
    /// diffusers' schedule: `cosine`, `constant`, `constant_with_warmup` or `linear`.
    pub lr_scheduler: LrScheduleKind,
    pub lr_warmup_steps: usize,
    /// Clip the global gradient norm to this value; 0 disables clipping.
    pub grad_clip_norm: f64,
    pub use_ema: bool,
    #[serde(default)]
    pub ema: EmaConfig,
    /// Share of episodes held out for validation.
    pub val_ratio: f64,
    /// Cap on training episodes (0 = all).
    pub max_train_episodes: usize,
    pub log_every: usize,
    pub checkpoint_every: usize,
    /// Torch intra-op threads (0 = libtorch's default).
    pub threads: usize,
    /// Run the closed-loop evaluation every this many steps, on the EMA weights when the run
    /// uses EMA (0 = never). Scores go to `evals.jsonl` and `score.png`.
    #[serde(default)]
    pub eval_every: usize,
    /// Episodes of each in-loop evaluation (0 = `eval.episodes`), with `eval`'s seeds and steps.
    #[serde(default)]
    pub eval_episodes: usize,
    /// Fine-tuning: start from this diffpolicy checkpoint's weights (its EMA copy when it has
    /// one) instead of a fresh initialization. The architecture must be the same (every tensor
    /// by name and shape); the optimizer, learning-rate schedule, EMA and step count start
    /// afresh, and the normalizer is fitted on this run's data as usual.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub init_weights: Option<std::path::PathBuf>,
}

/// Closed-loop evaluation.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct EvalConfig {
    pub episodes: usize,
    pub seed: u64,
    pub max_steps: usize,
    /// Denoising steps at inference (0: the scheduler's own setting).
    pub num_inference_steps: usize,
    /// Rollout videos (GIFs) of the first episodes, where the task renders them.
    #[serde(default)]
    pub videos: usize,
    /// `pusht_point_cloud`: the depth camera at evaluation when it differs from training's
    /// `task.point_cloud.camera` (the viewpoint-robustness check); absent: the same camera.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub camera: Option<diffpolicy_pusht::point_cloud::DepthCamera>,
    /// `pusht_image`: turn the top-down camera by this many degrees about the vertical axis
    /// through the workspace centre at evaluation (the frame rotated, corners filled with the
    /// background), the image policy's side of the viewpoint-robustness check; 0: as trained.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub image_yaw_deg: f64,
    /// How chunks follow each other when inference takes `delay_steps` control steps: `sync`
    /// (the robot waits), `async` (the next chunk requested early), `rtc` (real-time chunking:
    /// the next chunk sampled to continue the current one), `rtc-step` (its guidance clipped per step), `rtc-inpaint` (its cheaper
    /// inpainting-only variant) or `rtc-trained` (for a policy trained with
    /// `policy.prefix_conditioning`: the prefix given clean, no guidance); see `policy::runner`.
    #[serde(default = "sync_name", skip_serializing_if = "is_sync")]
    pub execution: String,
    /// The simulated inference delay, in control steps (0: none).
    #[serde(default, skip_serializing_if = "is_zero_usize")]
    pub delay_steps: usize,
    /// Actions executed per chunk at evaluation, instead of the policy's `n_action_steps`
    /// (0: the policy's; diffusion policies on the tch engine).
    #[serde(default, skip_serializing_if = "is_zero_usize")]
    pub n_action_steps: usize,
}

fn is_zero(v: &f64) -> bool {
    *v == 0.0
}
fn sync_name() -> String {
    "sync".into()
}
fn is_sync(v: &str) -> bool {
    v == "sync"
}
fn is_zero_usize(v: &usize) -> bool {
    *v == 0
}

impl EvalConfig {
    /// `execution` and `delay_steps` as the runner takes them.
    ///
    /// # Errors
    /// An unknown strategy name, naming the key.
    pub fn execution(&self) -> Result<crate::policy::Execution, ConfigError> {
        let strategy = crate::policy::Strategy::parse(&self.execution).map_err(|e| ConfigError::Invalid { key: "eval.execution".into(), message: e.to_string() })?;
        Ok(crate::policy::Execution { strategy, delay: self.delay_steps })
    }
}

/// A whole run.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RunConfig {
    pub task: TaskConfig,
    pub policy: PolicyConfig,
    pub train: TrainingConfig,
    pub eval: EvalConfig,
}

/// Built-in presets: name, TOML text.
pub const PRESETS: &[(&str, &str)] = &[
    ("obstacle", include_str!("../../../configs/obstacle.toml")),
    ("obstacle-tiny", include_str!("../../../configs/obstacle-tiny.toml")),
    ("obstacle-dpt", include_str!("../../../configs/obstacle-dpt.toml")),
    ("pusht-dp-cpu", include_str!("../../../configs/pusht-dp-cpu.toml")),
    ("pusht-dp", include_str!("../../../configs/pusht-dp.toml")),
    ("pusht-dpt-cpu", include_str!("../../../configs/pusht-dpt-cpu.toml")),
    ("pusht-dpt", include_str!("../../../configs/pusht-dpt.toml")),
    ("pusht-edm-cpu", include_str!("../../../configs/pusht-edm-cpu.toml")),
    ("pusht-cp-cpu", include_str!("../../../configs/pusht-cp-cpu.toml")),
    ("pusht-bc-cpu", include_str!("../../../configs/pusht-bc-cpu.toml")),
    ("pusht-bc", include_str!("../../../configs/pusht-bc.toml")),
    ("pusht-lstm-gmm-cpu", include_str!("../../../configs/pusht-lstm-gmm-cpu.toml")),
    ("pusht-lstm-gmm", include_str!("../../../configs/pusht-lstm-gmm.toml")),
    ("pusht-ibc-cpu", include_str!("../../../configs/pusht-ibc-cpu.toml")),
    ("pusht-ibc", include_str!("../../../configs/pusht-ibc.toml")),
    ("pusht-image", include_str!("../../../configs/pusht-image.toml")),
    ("pusht-image-cpu", include_str!("../../../configs/pusht-image-cpu.toml")),
    ("pusht-dp3", include_str!("../../../configs/pusht-dp3.toml")),
    ("pusht-dp3-cpu", include_str!("../../../configs/pusht-dp3-cpu.toml")),
    ("lerobot-lowdim-tiny", include_str!("../../../configs/lerobot-lowdim-tiny.toml")),
    ("lerobot-image-tiny", include_str!("../../../configs/lerobot-image-tiny.toml")),
    ("robomimic-lowdim-cpu", include_str!("../../../configs/robomimic-lowdim-cpu.toml")),
    // The same DP-C preset under the name the other robomimic methods' presets follow.
    ("robomimic-dp-cpu", include_str!("../../../configs/robomimic-lowdim-cpu.toml")),
    ("robomimic-dp", include_str!("../../../configs/robomimic-dp.toml")),
    ("robomimic-dpt-cpu", include_str!("../../../configs/robomimic-dpt-cpu.toml")),
    ("robomimic-dpt", include_str!("../../../configs/robomimic-dpt.toml")),
    ("robomimic-bc-cpu", include_str!("../../../configs/robomimic-bc-cpu.toml")),
    ("robomimic-bc", include_str!("../../../configs/robomimic-bc.toml")),
    ("robomimic-lstm-gmm-cpu", include_str!("../../../configs/robomimic-lstm-gmm-cpu.toml")),
    ("robomimic-lstm-gmm", include_str!("../../../configs/robomimic-lstm-gmm.toml")),
    ("robomimic-ibc-cpu", include_str!("../../../configs/robomimic-ibc-cpu.toml")),
    ("robomimic-ibc", include_str!("../../../configs/robomimic-ibc.toml")),
    ("robomimic-image-cpu", include_str!("../../../configs/robomimic-image-cpu.toml")),
];

impl RunConfig {
    /// The named built-in preset.
    pub fn preset(name: &str) -> Result<Self, ConfigError> {
        let text = preset_text(name)?;
        Self::from_toml_str(text, &format!("preset `{name}`"))
    }

    /// Parses a TOML document (`origin` names it in errors).
    pub fn from_toml_str(text: &str, origin: &str) -> Result<Self, ConfigError> {
        let value: toml::Value =
            toml::from_str(text).map_err(|e| ConfigError::Parse { origin: origin.to_string(), message: e.to_string() })?;
        Self::from_value(value, origin)
    }

    /// Reads a TOML file.
    pub fn from_file(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path)
            .map_err(|source| ConfigError::Read { path: path.display().to_string(), source })?;
        Self::from_toml_str(&text, &path.display().to_string())
    }

    fn from_value(value: toml::Value, origin: &str) -> Result<Self, ConfigError> {
        let cfg: RunConfig = value
            .try_into()
            .map_err(|e: toml::de::Error| ConfigError::Parse { origin: origin.to_string(), message: e.to_string() })?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Applies `key=value` overrides (dotted keys, TOML values; bare words are strings).
    /// Every key must already exist in the config.
    pub fn with_overrides(self, overrides: &[String]) -> Result<Self, ConfigError> {
        if overrides.is_empty() {
            return Ok(self);
        }
        let mut value = toml::Value::try_from(&self)
            .map_err(|e| ConfigError::Parse { origin: "resolved config".into(), message: e.to_string() })?;
        for ov in overrides {
            let (key, raw) = ov.split_once('=').ok_or_else(|| ConfigError::BadOverride(ov.clone()))?;
            let key = key.trim();
            set_path(&mut value, key, parse_value(raw.trim()))?;
        }
        Self::from_value(value, "--set overrides")
    }

    /// Checks cross-field invariants.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let p = &self.policy;
        let t = &self.train;
        let invalid = |key: &str, message: String| Err(ConfigError::Invalid { key: key.into(), message });
        p.validate().map_err(|e| ConfigError::Invalid { key: e.key, message: e.message })?;
        self.eval.execution()?;
        if t.eval_every > 0 && self.eval.episodes == 0 && t.eval_episodes == 0 {
            return invalid("train.eval_every", "evaluating in the loop needs eval.episodes or train.eval_episodes > 0".into());
        }
        if t.batch_size == 0 {
            return invalid("train.batch_size", "must be at least 1".into());
        }
        if t.steps == 0 {
            return invalid("train.steps", "must be at least 1".into());
        }
        // AdamW's hyper-parameters. A negative learning rate climbs the loss; 0 is allowed (it
        // keeps the weights, as a check of the initial ones does).
        if !(t.lr.is_finite() && t.lr >= 0.0) {
            return invalid("train.lr", format!("must be 0 or positive, got {}", t.lr));
        }
        if !(t.eps.is_finite() && t.eps > 0.0) {
            return invalid("train.eps", format!("must be a positive number, got {}", t.eps));
        }
        if let Some(b) = t.betas.iter().find(|b| !(0.0..1.0).contains(*b)) {
            return invalid("train.betas", format!("each must be in [0, 1), got {b}"));
        }
        if !(t.weight_decay.is_finite() && t.weight_decay >= 0.0) {
            return invalid("train.weight_decay", format!("must be 0 or positive, got {}", t.weight_decay));
        }
        if !(t.grad_clip_norm.is_finite() && t.grad_clip_norm >= 0.0) {
            return invalid("train.grad_clip_norm", format!("must be 0 (off) or positive, got {}", t.grad_clip_norm));
        }
        if let Err(e) = crate::nn::lr_schedule::LrSchedule::check(t.lr_scheduler, t.lr_warmup_steps) {
            return invalid("train.lr_warmup_steps", e.to_string());
        }
        if !(0.0..1.0).contains(&t.val_ratio) {
            return invalid("train.val_ratio", "must be in [0, 1)".into());
        }
        if self.task.dataset.is_empty() && self.task.name != TaskName::Obstacle {
            let what = match self.task.name {
                TaskName::Lerobot => "a LeRobot dataset root",
                TaskName::Robomimic => "a robomimic hdf5 file",
                _ => "a zarr replay buffer path",
            };
            return invalid("task.dataset", format!("{} needs {what}", self.task.name));
        }
        match self.task.name {
            TaskName::Obstacle | TaskName::PushtLowdim => {}
            TaskName::PushtImage if self.policy.image.as_ref().is_none_or(|i| i.cameras.len() != 1) => {
                return invalid("policy.image", "pusht_image needs [policy.image] with one camera (cameras = [\"image\"])".into())
            }
            TaskName::PushtImage => {}
            TaskName::PushtPointCloud => {
                let pc = self.task.point_cloud.clone().unwrap_or_default();
                match &self.policy.point_cloud {
                    None => return invalid("policy.point_cloud", "pusht_point_cloud needs [policy.point_cloud] (DP3's encoder)".into()),
                    Some(p) if p.num_points != pc.num_points || p.encoder.in_channels as usize != pc.channels() => {
                        return invalid(
                            "policy.point_cloud",
                            format!("num_points {} / encoder.in_channels {} must equal the task's point clouds: task.point_cloud.num_points {} and {} channels (color = {})", p.num_points, p.encoder.in_channels, pc.num_points, pc.channels(), pc.color),
                        )
                    }
                    Some(_) => {}
                }
            }
            TaskName::Lerobot if self.train.eval_every > 0 => {
                return invalid("train.eval_every", "a LeRobot dataset comes with no simulator to evaluate in: set it to 0 (serve the checkpoint to your robot or simulator)".into())
            }
            TaskName::Lerobot => {}
            TaskName::Robomimic => match &self.task.robomimic {
                None => return invalid("task.robomimic", "task `robomimic` needs [task.robomimic] with `task` (lift, can, square or transport)".into()),
                Some(r) if r.workers == 0 => return invalid("task.robomimic.workers", "must be at least 1".into()),
                Some(r) if r.abs_frame != "base" && r.abs_frame != "world" => {
                    return invalid("task.robomimic.abs_frame", format!("`base` or `world`, got `{}`", r.abs_frame))
                }
                Some(_) if self.policy.point_cloud.is_some() => {
                    return invalid("policy.point_cloud", "the robomimic task has no point clouds: use low-dim keys or cameras ([policy.image])".into())
                }
                Some(_) if self.policy.image.as_ref().is_some_and(|i| i.cameras.iter().any(|c| !c.ends_with("_image"))) => {
                    return invalid("policy.image.cameras", "robomimic cameras are `<camera>_image` keys, e.g. [\"agentview_image\", \"robot0_eye_in_hand_image\"]".into())
                }
                Some(_) => {}
            },
        }
        Ok(())
    }

    /// Puts `policy` (loaded with this config) on the inference setting `s`
    /// ([`Policy::apply_sampling`]), and makes this config follow: its scheduler, consistency
    /// chain and `eval.num_inference_steps` describe the setting, so an evaluation records it.
    pub fn apply_sampling(&mut self, policy: &mut Policy, s: &Sampling) -> anyhow::Result<()> {
        self.eval.num_inference_steps = policy.apply_sampling(s, self.eval.num_inference_steps)?;
        (self.policy.scheduler, self.policy.consistency) = (policy.cfg.scheduler.clone(), policy.cfg.consistency.clone());
        Ok(())
    }

    /// What a LeRobot export records of this run ([`crate::interop::lerobot_export::ExportRun`]).
    pub fn lerobot_export_run(&self) -> crate::interop::lerobot_export::ExportRun {
        let t = &self.train;
        crate::interop::lerobot_export::ExportRun {
            task: self.task.name.to_string(),
            // Keypoint Push-T's observation ends with the agent's (x, y).
            default_state_dims: (self.task.name == TaskName::PushtLowdim).then_some(2),
            num_inference_steps: self.eval.num_inference_steps,
            lr: t.lr,
            betas: t.betas,
            eps: t.eps,
            weight_decay: t.weight_decay,
            lr_warmup_steps: t.lr_warmup_steps,
        }
    }

    /// The config as TOML text.
    pub fn to_toml(&self) -> Result<String, ConfigError> {
        toml::to_string_pretty(self).map_err(|e| ConfigError::Serialize(e.to_string()))
    }

    /// The config less the settings that cannot change a run's numbers (`train.threads`,
    /// `task.video_loading`): what a resumed run must share with its checkpoint.
    pub fn results_relevant(&self) -> RunConfig {
        let mut c = self.clone();
        c.train.threads = 0;
        c.task.video_loading = VideoLoading::Auto;
        c
    }

    /// The dotted keys (`train.lr`, `policy.unet.down_dims`, …) whose values differ between
    /// `self` and `other`, sorted.
    pub fn differing_keys(&self, other: &RunConfig) -> Result<Vec<String>, ConfigError> {
        fn flatten(prefix: &str, v: &toml::Value, out: &mut std::collections::BTreeMap<String, toml::Value>) {
            match v {
                toml::Value::Table(t) => {
                    for (k, v) in t {
                        flatten(&if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") }, v, out);
                    }
                }
                v => {
                    out.insert(prefix.to_string(), v.clone());
                }
            }
        }
        let table = |c: &RunConfig| -> Result<_, ConfigError> {
            let mut out = std::collections::BTreeMap::new();
            flatten("", &toml::Value::try_from(c).map_err(|e| ConfigError::Serialize(e.to_string()))?, &mut out);
            Ok(out)
        };
        let (a, b) = (table(self)?, table(other)?);
        let mut keys: Vec<String> = a.keys().chain(b.keys()).filter(|k| a.get(*k) != b.get(*k)).cloned().collect();
        keys.sort();
        keys.dedup();
        Ok(keys)
    }

    /// A short hash of the resolved config (hex SHA-256 prefix), for reports.
    pub fn hash(&self) -> Result<String, ConfigError> {
        let digest = sha2::Sha256::digest(self.to_toml()?.as_bytes());
        Ok(digest.iter().take(8).map(|b| format!("{b:02x}")).collect())
    }
}

/// The built-in presets with the first sentence of each one's header comment, for
/// `diffpolicy config --list`.
pub fn preset_summaries() -> Vec<(&'static str, String)> {
    PRESETS
        .iter()
        .map(|(name, text)| {
            let header: Vec<&str> = text.lines().map_while(|l| l.strip_prefix('#')).map(str::trim).collect();
            (*name, first_sentence(&header.join(" ")).to_string())
        })
        .collect()
}

/// The text up to the first full stop that ends a sentence (not "et al." or "e.g.").
fn first_sentence(text: &str) -> &str {
    for (i, _) in text.match_indices(". ") {
        let word = text[..i].rsplit(' ').next().unwrap_or("");
        if !["al", "e.g", "i.e", "vs", "cf"].contains(&word) {
            return &text[..=i];
        }
    }
    text.trim()
}

/// The TOML text of a built-in preset.
pub fn preset_text(name: &str) -> Result<&'static str, ConfigError> {
    PRESETS.iter().find(|(n, _)| *n == name).map(|(_, t)| *t).ok_or_else(|| ConfigError::UnknownPreset {
        name: name.to_string(),
        available: PRESETS.iter().map(|(n, _)| *n).collect::<Vec<_>>().join(", "),
    })
}

fn parse_value(raw: &str) -> toml::Value {
    // A TOML value if it parses as one (numbers, booleans, arrays, quoted strings), else a bare string.
    toml::from_str::<toml::Table>(&format!("v = {raw}"))
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(raw.to_string()))
}

fn set_path(root: &mut toml::Value, key: &str, value: toml::Value) -> Result<(), ConfigError> {
    let parts: Vec<&str> = key.split('.').collect();
    let Some((last, tables)) = parts.split_last() else {
        return Err(ConfigError::BadOverride(key.to_string()));
    };
    let mut node = root;
    for (i, part) in tables.iter().enumerate() {
        let unknown = |node: &toml::Value| {
            let mut known: Vec<String> = node.as_table().map(|t| t.keys().cloned().collect()).unwrap_or_default();
            known.sort();
            ConfigError::UnknownKey {
                key: key.to_string(),
                hint: format!(" (`{}` is not a table; known keys there: {})", parts[..=i].join("."), known.join(", ")),
            }
        };
        if !node.get(*part).is_some_and(|v| v.is_table()) {
            return Err(unknown(node));
        }
        node = node.get_mut(*part).ok_or_else(|| ConfigError::BadOverride(key.to_string()))?;
    }
    // A key absent here may be an unset optional field: serde's deny_unknown_fields names it if not.
    let table = node.as_table_mut().ok_or_else(|| ConfigError::BadOverride(key.to_string()))?;
    table.insert(last.to_string(), value);
    Ok(())
}
