//! `policy.json`, written beside `model.onnx`: everything a sampling loop around the graph needs
//! that the graph does not hold.
//!
//! One chunk with the exported network (the loop `diffpolicy predict` runs):
//! 1. cond = flatten(obs[:, :T_o] · scale_obs + offset_obs), shape (B, T_o·D_o); the transformer
//!    takes it unflattened as `cond` (B, T_o, D_o); a visuomotor graph takes the normalized state
//!    window as `state` and the frames as `images` instead, and builds the condition itself;
//! 2. diffusion: x ~ N(0, I) of (B, T, D_a); for t in `timesteps`: x ← step(model(x, t, cond), t, x)
//!    with DDPM or DDIM on `alphas_cumprod` (diffusers' `DDPMScheduler` / `DDIMScheduler` built
//!    from `scheduler` give the same steps); BC-MSE: x = model(0, 0, cond); the consistency student:
//!    `consistency` (EDM σ range and the jump times);
//! 3. actions = ((x − offset_action) / scale_action)[:, T_o − 1 : T_o − 1 + T_e].
use std::path::Path;

use serde::Serialize;

use diffpolicy_runtime::checkpoint::{Checkpoint, Kind};
use diffpolicy_runtime::scheduler::{Scheduler, SchedulerConfig};
use diffpolicy_runtime::weights::Weights;

use crate::Result;

/// The sidecar's `format` value.
pub const FORMAT: &str = "diffpolicy-onnx-v1";

/// One field's affine normalization: normalized = raw · scale + offset.
#[derive(Debug, Serialize)]
pub struct Affine {
    pub scale: Vec<f32>,
    pub offset: Vec<f32>,
}

#[derive(Debug, Serialize)]
pub struct Normalizer {
    pub obs: Affine,
    pub action: Affine,
}

/// A graph input or output.
#[derive(Debug, Serialize)]
pub struct Port {
    pub name: &'static str,
    pub shape: Vec<String>,
    pub meaning: &'static str,
}

/// The sampling settings of a diffusion (or BC-MSE) network.
#[derive(Debug, Serialize)]
pub struct Sampling {
    pub config: SchedulerConfig,
    /// The inference steps the run evaluated with.
    pub num_inference_steps: usize,
    /// The timesteps of those steps, in the order they run.
    pub timesteps: Vec<i64>,
    /// ᾱ_t for t = 0 … num_train_timesteps − 1.
    pub alphas_cumprod: Vec<f32>,
}

#[derive(Debug, Serialize)]
pub struct Sidecar {
    pub format: &'static str,
    pub model: &'static str,
    pub opset: i64,
    pub network: &'static str,
    pub kind: &'static str,
    /// The checkpoint it was exported from, and whether its EMA weights were taken.
    pub source: String,
    pub ema: bool,
    pub horizon: usize,
    pub n_obs_steps: usize,
    pub n_action_steps: usize,
    pub obs_dim: usize,
    pub action_dim: usize,
    pub inputs: Vec<Port>,
    pub outputs: Vec<Port>,
    pub normalizer: Normalizer,
    /// Diffusion and BC-MSE: the scheduler.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub scheduler: Option<Sampling>,
    /// The run's `[policy]` table (windows, `unet`, `scheduler`, `consistency`) as stored.
    pub policy: serde_json::Value,
}

fn affine(ws: &Weights, field: &str, dim: usize) -> Result<Affine> {
    let n = diffpolicy_runtime::normalizer::FieldNormalizer::load(ws, field, dim)?;
    Ok(Affine { scale: n.scale, offset: n.offset })
}

impl Sidecar {
    pub fn new(ck: &Checkpoint, source: &Path) -> Result<Self> {
        let port = |name, shape: &[&str], meaning| Port { name, shape: shape.iter().map(|s| s.to_string()).collect(), meaning };
        let (da, g) = (ck.action_dim.to_string(), (ck.n_obs_steps * ck.obs_dim).to_string());
        #[allow(clippy::vec_init_then_push)]
        let mut inputs = vec![
            port("sample", &["batch", "horizon", &da], "the noisy action chunk x_t, normalized (zeros for BC-MSE)"),
            port("timestep", &["batch"], "the diffusion step t as f32 (the student: its EDM time)"),
        ];
        match &ck.image {
            None if ck.transformer.is_some() => {
                let (to, d) = (ck.n_obs_steps.to_string(), ck.obs_dim.to_string());
                inputs[0].shape[1] = ck.horizon.to_string();
                inputs.push(port("cond", &["batch", &to, &d], "the normalized observation window (B, T_o, D_o), one condition token per step"));
            }
            None => inputs.push(port("global_cond", &["batch", &g], "the normalized observation window, flattened: (B, T_o * D_o)")),
            Some(img) => {
                let [c, h, w] = img.encoder.image_shape.map(|v| v.to_string());
                let (to, ds, n) = (ck.n_obs_steps.to_string(), ck.obs_dim.to_string(), img.cameras.len().to_string());
                inputs.push(port("state", &["batch", &to, &ds], "the normalized state window (B, T_o, D_s)"));
                inputs.push(port("images", &["batch", &to, &n, &c, &h, &w], "the cameras' frames in [0, 1], cameras in `policy.image.cameras` order"));
            }
        }
        if ck.unet.stop_time_cond {
            inputs.push(port("stop_time", &["batch"], "the student's stop time"));
        }
        let horizon = if ck.transformer.is_some() { ck.horizon.to_string() } else { "horizon".into() };
        let outputs = vec![port("output", &["batch", &horizon, &da], "the predicted noise, or the clean chunk for prediction_type = sample")];
        let scheduler = match ck.kind {
            Kind::Consistency => None,
            Kind::Diffusion | Kind::BcMse => {
                let s = Scheduler::new(&ck.scheduler)?;
                let n = if ck.num_inference_steps == 0 { ck.scheduler.default_inference_steps() } else { ck.num_inference_steps };
                Some(Sampling { config: ck.scheduler.clone(), num_inference_steps: n, timesteps: s.timesteps(n)?, alphas_cumprod: s.alphas_cumprod().to_vec() })
            }
        };
        Ok(Self {
            format: FORMAT,
            model: "model.onnx",
            opset: crate::OPSET,
            network: if ck.transformer.is_some() { "transformer_for_diffusion" } else { "conditional_unet1d" },
            kind: ck.kind.name(),
            source: source.display().to_string(),
            ema: ck.ema,
            horizon: ck.horizon,
            n_obs_steps: ck.n_obs_steps,
            n_action_steps: ck.n_action_steps,
            obs_dim: ck.obs_dim,
            action_dim: ck.action_dim,
            inputs,
            outputs,
            normalizer: Normalizer { obs: affine(&ck.tensors, "obs", ck.obs_dim)?, action: affine(&ck.tensors, "action", ck.action_dim)? },
            scheduler,
            policy: serde_json::to_value(&ck.policy_table)?,
        })
    }
}
