//! Noise schedules and the DDPM/DDIM samplers, with diffusers' numerics.
//!
//! Diffusion Policy (Chi et al., RSS 2023) trains a network to predict the noise ε (or the clean
//! action chunk x_0) from x_t = √ᾱ_t·x_0 + √(1−ᾱ_t)·ε, and samples by running a reverse
//! sampler from x_T ~ N(0, I). The pieces, one file per concept:
//! - [`schedule`]: the β schedules (`squaredcos_cap_v2`, `linear`), α and ᾱ;
//! - [`ddpm`]: the DDPM step (Ho et al. 2020) as diffusers' `DDPMScheduler` (`fixed_small`);
//! - [`ddim`]: the DDIM step (Song et al. 2021) as diffusers' `DDIMScheduler`;
//! - [`noise`]: injectable noise sources (libtorch's generator, or a replay of recorded noise);
//! - [`config`]: [`SchedulerConfig`], and its mapping from a diffusers scheduler config;
//! - [`scheduler`]: [`Scheduler`], the object the policy uses (timesteps, `add_noise`, `step`,
//!   `sample`, the training target);
//! - [`guidance`]: sampling a chunk that continues committed actions (real-time chunking).
//!
//! Replays of diffusers 0.27.2 loops (`schedulers.safetensors`) agree to 1e-4 (see
//! `tests/parity/scheduler_parity.rs`).
pub mod config;
pub mod ddim;
pub mod ddpm;
pub mod guidance;
pub mod noise;
pub mod schedule;
pub mod scheduler;

pub use guidance::{rtc_weights, ChunkGuide, GuideMode};
pub use config::{FromDiffusers, PredictionType, SamplerKind, SchedulerConfig};
pub use noise::{NoiseSource, ReplayNoise, TorchNoise};
pub use schedule::BetaSchedule;
pub use scheduler::Scheduler;

/// Errors from building a scheduler or running a step.
#[derive(Debug, thiserror::Error)]
pub enum DiffusionError {
    /// A configuration value is out of range or unsupported; `field` names it.
    #[error("invalid scheduler config `{field}`: {reason}")]
    InvalidConfig { field: String, reason: String },
    /// A timestep outside [0, num_train_timesteps).
    #[error("timestep {t} is out of range [0, {num_train_timesteps})")]
    TimestepOutOfRange { t: i64, num_train_timesteps: usize },
    /// An inference step count that the schedule cannot use.
    #[error("num_inference_steps = {n} must be in 1..={num_train_timesteps} (num_train_timesteps){extra}")]
    InferenceSteps { n: usize, num_train_timesteps: usize, extra: String },
    /// A tensor of the wrong shape or kind.
    #[error("{what}: expected shape {expected}, got {got:?}")]
    Shape { what: &'static str, expected: String, got: Vec<i64> },
    /// A replayed noise source ran out.
    #[error("replay noise exhausted: {consumed} recorded tensors were used and another of shape {shape:?} was requested")]
    NoiseExhausted { consumed: usize, shape: Vec<i64> },
    /// A replayed noise tensor does not have the requested shape.
    #[error("replay noise #{index} has shape {got:?}, but the step requested {expected:?}")]
    NoiseShape { index: usize, expected: Vec<i64>, got: Vec<i64> },
    /// A libtorch error.
    #[error(transparent)]
    Torch(#[from] tch::TchError),
}

impl DiffusionError {
    pub(crate) fn config(field: &str, reason: impl Into<String>) -> Self {
        Self::InvalidConfig { field: field.to_string(), reason: reason.into() }
    }
}
