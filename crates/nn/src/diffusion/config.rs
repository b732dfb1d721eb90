//! [`SchedulerConfig`]: what defines a noise scheduler, serde-friendly, with diffusion_policy's
//! defaults (100 training steps, `squaredcos_cap_v2`, epsilon prediction, clipping to [−1, 1]).
//!
//! [`FromDiffusers::from_diffusers`] maps a diffusers scheduler config (the `scheduler_config.json`
//! of a `DDPMScheduler`/`DDIMScheduler`, or diffusion_policy's `noise_scheduler` kwargs) onto it,
//! refusing any setting this port does not implement (thresholding, other spacings, other
//! variance types, trained betas, zero-SNR rescaling) instead of silently ignoring it.
use super::schedule::BetaSchedule;
use super::DiffusionError;

// The config types are the tch-free runtime's (one definition for both engines).
pub use diffpolicy_runtime::scheduler::{PredictionType, SamplerKind, SchedulerConfig};

/// Building a [`SchedulerConfig`] from a diffusers scheduler config.
pub trait FromDiffusers: Sized {
    /// See the implementation on [`SchedulerConfig`].
    fn from_diffusers(value: &serde_json::Value, sampler: SamplerKind, num_inference_steps: Option<usize>) -> Result<Self, DiffusionError>;
}

impl FromDiffusers for SchedulerConfig {
    /// Maps a diffusers scheduler config (JSON object) onto a `SchedulerConfig`.
    ///
    /// Keys read: `num_train_timesteps`, `beta_schedule`, `beta_start`, `beta_end`,
    /// `prediction_type`, `clip_sample`, `clip_sample_range`, `set_alpha_to_one`, `steps_offset`.
    /// Keys that must hold the only value implemented here: `variance_type` (`fixed_small`),
    /// `timestep_spacing` (`leading`), `thresholding` (false), `trained_betas` (null),
    /// `rescale_betas_zero_snr` (false). Keys ignored: `_class_name`, `_diffusers_version`,
    /// `_use_default_values`, `dynamic_thresholding_ratio`, `sample_max_value` (they only matter
    /// with thresholding). Any other key is an error. Absent keys take diffusers' defaults for
    /// that class (which equal this struct's defaults except `num_train_timesteps` = 1000,
    /// `beta_schedule` = `linear`, `clip_sample_range` = 1.0).
    ///
    /// `sampler` chooses the class; when the JSON has `_class_name` it must agree.
    fn from_diffusers(
        value: &serde_json::Value,
        sampler: SamplerKind,
        num_inference_steps: Option<usize>,
    ) -> Result<Self, DiffusionError> {
        let obj = value
            .as_object()
            .ok_or_else(|| DiffusionError::config("<diffusers config>", "expected a JSON object"))?;
        let mut cfg = SchedulerConfig {
            num_train_timesteps: 1000,
            beta_schedule: BetaSchedule::Linear,
            sampler,
            num_inference_steps,
            ..SchedulerConfig::default()
        };
        let bad = |k: &str, v: &serde_json::Value, want: &str| {
            DiffusionError::config(k, format!("{v} is not supported (expected {want})"))
        };
        for (k, v) in obj {
            match k.as_str() {
                "_class_name" => {
                    let want = match sampler {
                        SamplerKind::Ddpm => "DDPMScheduler",
                        SamplerKind::Ddim => "DDIMScheduler",
                    };
                    if v.as_str() != Some(want) {
                        return Err(bad(k, v, want));
                    }
                }
                "_diffusers_version" | "_use_default_values" | "dynamic_thresholding_ratio" | "sample_max_value" => {}
                "num_train_timesteps" => cfg.num_train_timesteps = json_usize(k, v)?,
                "steps_offset" => cfg.steps_offset = json_usize(k, v)?,
                "beta_start" => cfg.beta_start = json_f64(k, v)?,
                "beta_end" => cfg.beta_end = json_f64(k, v)?,
                "clip_sample_range" => cfg.clip_sample_range = json_f64(k, v)?,
                "clip_sample" => cfg.clip_sample = json_bool(k, v)?,
                "set_alpha_to_one" => cfg.set_alpha_to_one = json_bool(k, v)?,
                "beta_schedule" => {
                    cfg.beta_schedule = serde_json::from_value(v.clone())
                        .map_err(|_| bad(k, v, "\"squaredcos_cap_v2\" or \"linear\""))?
                }
                "prediction_type" => {
                    cfg.prediction_type =
                        serde_json::from_value(v.clone()).map_err(|_| bad(k, v, "\"epsilon\" or \"sample\""))?
                }
                "variance_type" if v.as_str() == Some("fixed_small") => {}
                "variance_type" => return Err(bad(k, v, "\"fixed_small\"")),
                "timestep_spacing" if v.as_str() == Some("leading") => {}
                "timestep_spacing" => return Err(bad(k, v, "\"leading\"")),
                "thresholding" | "rescale_betas_zero_snr" if v.as_bool() == Some(false) => {}
                "thresholding" | "rescale_betas_zero_snr" => return Err(bad(k, v, "false")),
                "trained_betas" if v.is_null() => {}
                "trained_betas" => return Err(bad(k, v, "null")),
                _ => return Err(DiffusionError::config(k, "unknown diffusers scheduler key")),
            }
        }
        Ok(cfg)
    }
}

fn json_usize(k: &str, v: &serde_json::Value) -> Result<usize, DiffusionError> {
    v.as_u64()
        .and_then(|x| usize::try_from(x).ok())
        .ok_or_else(|| DiffusionError::config(k, format!("expected a non-negative integer, got {v}")))
}

fn json_f64(k: &str, v: &serde_json::Value) -> Result<f64, DiffusionError> {
    v.as_f64().ok_or_else(|| DiffusionError::config(k, format!("expected a number, got {v}")))
}

fn json_bool(k: &str, v: &serde_json::Value) -> Result<bool, DiffusionError> {
    v.as_bool().ok_or_else(|| DiffusionError::config(k, format!("expected a boolean, got {v}")))
}
