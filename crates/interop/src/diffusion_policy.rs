//! diffusion_policy workspace checkpoints (`.ckpt`, Chi et al., RSS 2023): the low-dim U-Net
//! policy (`DiffusionUnetLowdimPolicy` with `obs_as_global_cond`), run with the reference's
//! numerics on our [`ConditionalUnet1D`].
//!
//! A `.ckpt` is a dill pickle (cfg as an OmegaConf tree, `state_dicts`, `pickles`); it is read
//! without running any of it by [`convert_ckpt`] (`dp_ckpt.rs`, on a restricted unpickler),
//! which writes `model.safetensors` (the `ema_model` state dict when `cfg.training.use_ema`,
//! else `model`) and `config.json` (the cfg as plain JSON).
//!
//! Prediction, as `DiffusionUnetLowdimPolicy.predict_action`:
//! 1. ô = obs[:, :To]·scale_obs + offset_obs (`normalizer.params_dict.obs.*`);
//! 2. global_cond = ô flattened to (B, To·Do);
//! 3. x_T = `noise` (or N(0, I)), (B, horizon, Da); the scheduler's reverse loop over
//!    `num_inference_steps` with the network `model.*`;
//! 4. a = (x₀ − offset_action)/scale_action; keep steps [s, s + n_action_steps), s = To − 1 with
//!    `oa_step_convention`, else To.
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde_json::Value;
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

use super::json_fields::Fields;
use super::{sample_chunk, InteropError};
use crate::data::normalizer::LinearNormalizer;
use crate::diffusion::{FromDiffusers, NoiseSource, SamplerKind, Scheduler, SchedulerConfig};
use crate::nn::{load_into, read_safetensors, ConditionalUnet1D, ConditionalUnet1DConfig};

/// The input key of the low-dim policy.
pub const OBS_KEY: &str = "obs";

/// The Python interpreter of the project's Python tools (the client, the ONNX check):
/// `$DIFFPOLICY_PYTHON`, else the project's venv (`~/.cache/diffpolicy/venv-torch-2.15.0/bin/python`)
/// when it exists, else `python3`. Reading a `.ckpt` needs no Python.
pub fn python_interpreter() -> PathBuf {
    if let Some(p) = std::env::var_os("DIFFPOLICY_PYTHON") {
        return PathBuf::from(p);
    }
    let venv = std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cache/diffpolicy/venv-torch-2.15.0/bin/python"));
    match venv {
        Some(v) if v.is_file() => v,
        _ => PathBuf::from("python3"),
    }
}

pub use super::dp_ckpt::{convert_ckpt, with_converted};

/// What the low-dim policy's cfg fixes.
#[derive(Debug, Clone)]
pub struct DpLowdimConfig {
    /// To.
    pub n_obs_steps: i64,
    /// The denoised sequence length.
    pub horizon: i64,
    /// Actions returned per chunk.
    pub n_action_steps: i64,
    /// Do.
    pub obs_dim: i64,
    /// Da.
    pub action_dim: i64,
    /// The first returned step is To − 1 (true) or To.
    pub oa_step_convention: bool,
    /// `policy.model`.
    pub unet: ConditionalUnet1DConfig,
    /// `policy.noise_scheduler` (with `num_inference_steps`).
    pub scheduler: SchedulerConfig,
    /// Which state dict the converter took (`ema_model` or `model`).
    pub state_dict: String,
}

/// The `policy` keys of a `DiffusionUnetLowdimPolicy` cfg.
const POLICY_KEYS: &[&str] = &[
    "_target_",
    "model",
    "noise_scheduler",
    "horizon",
    "obs_dim",
    "action_dim",
    "n_action_steps",
    "n_obs_steps",
    "num_inference_steps",
    "obs_as_local_cond",
    "obs_as_global_cond",
    "pred_action_steps_only",
    "oa_step_convention",
];

/// `policy.noise_scheduler` (a diffusers DDPM or DDIM scheduler) with `policy.num_inference_steps`,
/// as the reverse loop of both diffusion_policy U-Net policies runs it; `path` names the cfg in
/// errors.
pub(crate) fn scheduler_from_cfg(policy: &serde_json::Map<String, Value>, path: &Path) -> Result<SchedulerConfig, InteropError> {
    let unsupported = |field: &str, reason: String| InteropError::Unsupported { path: path.to_path_buf(), field: field.to_string(), reason };
    let mut sched = policy.get("noise_scheduler").cloned().unwrap_or(Value::Null);
    let sched_target = sched.get("_target_").and_then(Value::as_str).unwrap_or("").to_string();
    let sampler = match sched_target.rsplit('.').next() {
        Some("DDPMScheduler") => SamplerKind::Ddpm,
        Some("DDIMScheduler") => SamplerKind::Ddim,
        _ => {
            return Err(unsupported(
                "policy.noise_scheduler._target_",
                format!("{sched_target:?} is not supported (supported: DDPMScheduler, DDIMScheduler)"),
            ))
        }
    };
    if let Some(m) = sched.as_object_mut() {
        m.remove("_target_");
    }
    let f = Fields::new(path, policy, "policy.");
    let steps = match f.get::<Option<i64>>("num_inference_steps", None, "a positive integer or null")? {
        None => None,
        Some(n) if n > 0 => Some(n as usize),
        Some(n) => return Err(f.unsupported("num_inference_steps", format!("must be positive, got {n}"))),
    };
    let mut scheduler =
        SchedulerConfig::from_diffusers(&sched, sampler, steps).map_err(|e| unsupported("policy.noise_scheduler", e.to_string()))?;
    scheduler.num_inference_steps = Some(scheduler.default_inference_steps());
    Ok(scheduler)
}

impl DpLowdimConfig {
    /// Maps a converted cfg (`config.json`); `path` names it in errors.
    pub fn from_json(cfg: &Value, path: &Path) -> Result<Self, InteropError> {
        let unsupported = |field: &str, reason: String| InteropError::Unsupported { path: path.to_path_buf(), field: field.to_string(), reason };
        let policy = cfg.get("policy").and_then(Value::as_object).ok_or_else(|| unsupported("policy", "is missing".into()))?;
        let target = policy.get("_target_").and_then(Value::as_str).unwrap_or("");
        if !target.ends_with("DiffusionUnetLowdimPolicy") {
            return Err(unsupported("policy._target_", format!("{target:?} is not supported (supported: DiffusionUnetLowdimPolicy)")));
        }
        let f = Fields::new(path, policy, "policy.");
        if let Some(k) = f.keys().find(|k| !POLICY_KEYS.contains(&k.as_str())) {
            return Err(f.unsupported(k, "unknown policy argument (it would reach the scheduler's step)"));
        }
        let int = |k: &str| f.required_positive(k);
        let flag = |k: &str, default: bool| f.get(k, default, "a boolean");
        if flag("obs_as_local_cond", false)? || !flag("obs_as_global_cond", false)? {
            return Err(unsupported(
                "policy.obs_as_global_cond",
                "only global conditioning is supported (obs_as_global_cond true, obs_as_local_cond false)".into(),
            ));
        }
        if flag("pred_action_steps_only", false)? {
            return Err(unsupported("policy.pred_action_steps_only", "true is not supported".into()));
        }
        let mut model = policy.get("model").cloned().unwrap_or(Value::Null);
        let model_target = model.get("_target_").and_then(Value::as_str).unwrap_or("").to_string();
        if !model_target.ends_with("ConditionalUnet1D") {
            return Err(unsupported("policy.model._target_", format!("{model_target:?} is not supported (supported: ConditionalUnet1D)")));
        }
        if let Some(m) = model.as_object_mut() {
            m.remove("_target_");
        }
        let unet: ConditionalUnet1DConfig = serde_json::from_value(model).map_err(|e| unsupported("policy.model", e.to_string()))?;
        let scheduler = scheduler_from_cfg(policy, path)?;
        let c = Self {
            n_obs_steps: int("n_obs_steps")?,
            horizon: int("horizon")?,
            n_action_steps: int("n_action_steps")?,
            obs_dim: int("obs_dim")?,
            action_dim: int("action_dim")?,
            oa_step_convention: flag("oa_step_convention", false)?,
            unet,
            scheduler,
            state_dict: cfg.pointer("/_converted/state_dict").and_then(Value::as_str).unwrap_or("unknown").to_string(),
        };
        if c.unet.input_dim != c.action_dim || c.unet.global_cond_dim != Some(c.obs_dim * c.n_obs_steps) {
            return Err(unsupported(
                "policy.model",
                format!(
                    "input_dim/global_cond_dim {}/{:?} do not match action_dim {} and obs_dim·n_obs_steps {}",
                    c.unet.input_dim,
                    c.unet.global_cond_dim,
                    c.action_dim,
                    c.obs_dim * c.n_obs_steps
                ),
            ));
        }
        if c.first_action_step() + c.n_action_steps > c.horizon {
            return Err(unsupported(
                "policy.n_action_steps",
                format!("the chunk [{}, {}) exceeds the horizon {}", c.first_action_step(), c.first_action_step() + c.n_action_steps, c.horizon),
            ));
        }
        Ok(c)
    }

    /// The first returned step of the denoised sequence.
    pub fn first_action_step(&self) -> i64 {
        if self.oa_step_convention {
            self.n_obs_steps - 1
        } else {
            self.n_obs_steps
        }
    }
}

/// A diffusion_policy low-dim U-Net policy, loaded from a converted checkpoint.
#[derive(Debug)]
pub struct DpLowdimPolicy {
    /// The mapped cfg.
    pub config: DpLowdimConfig,
    vs: VarStore,
    unet: ConditionalUnet1D,
    scheduler: Scheduler,
    normalizer: LinearNormalizer,
}

impl DpLowdimPolicy {
    /// Converts a `.ckpt` into a fresh temporary folder and loads it.
    pub fn load_ckpt(ckpt: &Path, device: Device) -> Result<Self, InteropError> {
        with_converted(ckpt, |dir| Self::load_converted(dir, device))
    }

    /// Loads `dir/{config.json, model.safetensors}` as written by the converter.
    pub fn load_converted(dir: &Path, device: Device) -> Result<Self, InteropError> {
        let cfg_path = dir.join("config.json");
        let text = crate::atomic::read_to_string(&cfg_path)?;
        let cfg: Value =
            serde_json::from_str(&text).map_err(|e| InteropError::Format { path: cfg_path.clone(), msg: format!("not valid JSON: {e}") })?;
        let config = DpLowdimConfig::from_json(&cfg, &cfg_path)?;
        let model_path = dir.join("model.safetensors");
        let weights = read_safetensors(&model_path)?;
        let mut vs = VarStore::new(device);
        let unet = ConditionalUnet1D::new(&(vs.root() / "model"), &config.unet)?;
        // The network's weights; the normalizer is read below, and the rest (`_dummy_variable`,
        // `mask_generator.*`) holds no parameters.
        let model_only: BTreeMap<String, Tensor> =
            weights.iter().filter(|(k, _)| k.starts_with("model.")).map(|(k, t)| (k.clone(), t.shallow_clone())).collect();
        load_into(&mut vs, &model_only, "").map_err(|source| InteropError::Weights { path: model_path.clone(), source })?;
        vs.freeze();
        let normalizer = LinearNormalizer::from_named_tensors(weights.iter())
            .map_err(|e| InteropError::Format { path: model_path.clone(), msg: e.to_string() })?;
        normalizer
            .check_dims(&[("obs", config.obs_dim as usize), ("action", config.action_dim as usize)])
            .map_err(|e| InteropError::Format { path: model_path.clone(), msg: e.to_string() })?;
        let scheduler = Scheduler::new(&config.scheduler)?;
        Ok(Self { config, vs, unet, scheduler, normalizer })
    }

    /// The device the policy runs on.
    pub fn device(&self) -> Device {
        self.vs.device()
    }

    /// The same network, weights and normalizer as one of our diffusion policies (the U-Net's
    /// names are the reference's in both), so that it can run on our engines. Ours executes the
    /// steps from T_o − 1; with `oa_step_convention = false` the reference executes them from
    /// T_o ([`DpLowdimConfig::first_action_step`]), which the caller takes from the whole
    /// predicted sequence.
    pub fn to_policy(&self) -> Result<crate::policy::Policy, InteropError> {
        use crate::policy::config::{NoiseNetKind, PolicyConfig, PolicyKind};
        let c = &self.config;
        let cfg = PolicyConfig {
            kind: PolicyKind::Diffusion,
            horizon: c.horizon as usize,
            n_obs_steps: c.n_obs_steps as usize,
            n_action_steps: c.n_action_steps as usize,
            network: NoiseNetKind::Unet,
            unet: c.unet.clone(),
            transformer: None,
            scheduler: c.scheduler.clone(),
            lstm_gmm: None,
            ibc: None,
            edm: None,
            consistency: None,
            image: None,
            point_cloud: None,
            prefix_conditioning: None,
        };
        let unsupported = |e: anyhow::Error| InteropError::Unsupported { path: PathBuf::from("config.json"), field: "policy".into(), reason: format!("{e:#}") };
        let mut policy =
            crate::policy::Policy::new(&cfg, c.obs_dim as usize, c.action_dim as usize, self.normalizer.clone(), self.device()).map_err(unsupported)?;
        let weights: BTreeMap<String, Tensor> = self.vs.variables().into_iter().collect();
        load_into(policy.vs_mut(), &weights, "").map_err(|source| InteropError::Weights { path: PathBuf::from("model.safetensors"), source })?;
        policy.vs_mut().freeze();
        Ok(policy)
    }

    /// The unnormalized action chunk, as `predict_action(...)["action"]`.
    ///
    /// # Shapes
    /// - `obs`: (B, ≥To, Do) raw; the first To steps are used;
    /// - `noise`: x_T (B, horizon, Da), optional (else drawn from `step_noise`);
    /// - returns (B, n_action_steps, Da).
    pub fn predict(
        &self,
        obs: &Tensor,
        noise: Option<&Tensor>,
        num_inference_steps: Option<usize>,
        step_noise: &mut dyn NoiseSource,
    ) -> Result<Tensor, InteropError> {
        let seq = self.predict_sequence(obs, noise, num_inference_steps, step_noise)?;
        Ok(seq.f_narrow(1, self.config.first_action_step(), self.config.n_action_steps)?)
    }

    /// The whole unnormalized denoised sequence (`predict_action(...)["action_pred"]`);
    /// [`Self::predict`] keeps its executable steps.
    ///
    /// # Shapes
    /// as [`Self::predict`], but returns (B, horizon, Da).
    pub fn predict_sequence(
        &self,
        obs: &Tensor,
        noise: Option<&Tensor>,
        num_inference_steps: Option<usize>,
        step_noise: &mut dyn NoiseSource,
    ) -> Result<Tensor, InteropError> {
        let c = &self.config;
        let size = obs.size();
        if size.len() != 3 || size[1] < c.n_obs_steps || size[2] != c.obs_dim {
            return Err(InteropError::Input { key: OBS_KEY.into(), msg: format!("expected (B, >= {}, {}), got {size:?}", c.n_obs_steps, c.obs_dim) });
        }
        let b = size[0];
        let norm_err = |e: crate::data::normalizer::NormalizerError| InteropError::Input { key: OBS_KEY.into(), msg: e.to_string() };
        tch::no_grad(|| {
            let obs = obs.f_to_kind(Kind::Float)?.f_to_device(self.device())?.f_narrow(1, 0, c.n_obs_steps)?;
            let cond = self.normalizer.normalize("obs", &obs).map_err(norm_err)?.f_reshape([b, -1])?;
            let steps = num_inference_steps.unwrap_or(c.scheduler.default_inference_steps());
            let x = sample_chunk(&self.scheduler, &self.unet, &cond, noise, [b, c.horizon, c.action_dim], steps, step_noise)?;
            self.normalizer.unnormalize("action", &x).map_err(norm_err)
        })
    }
}

/// Maps one camera's image encoder of a diffusion_policy hybrid-image policy (robomimic's
/// VisualCore) onto [`RgbEncoder`](crate::nn::RgbEncoder) key names, for
/// the state dict of a policy (keys `obs_encoder.obs_nets.<camera>.*`):
/// - `backbone.nets.N.*` → `backbone.N.*`, and its duplicate `nets.0.nets.N.*` must be equal;
/// - `pool.nets.*` → `pool.nets.*` (duplicate `nets.1.nets.*`);
/// - `pool.pos_x`, `pool.pos_y` (1, H·W) → `pool.pos_grid` (H·W, 2) (duplicates `nets.1.pos_*`);
///   `pool.temperature` must be 1 (LeRobot's head has none);
/// - `nets.3.*` (the Linear) → `out.*`; robomimic's feature activation is the encoder's ReLU.
///
/// The image goes first in diffusion_policy's per-step condition (`[image, agent_pos]`) and the
/// crop randomizer draws one corner per sample in training, unlike LeRobot; the mapping covers
/// the weights only.
pub fn rgb_encoder_from_dp_hybrid(state: &BTreeMap<String, Tensor>, camera: &str) -> Result<BTreeMap<String, Tensor>, InteropError> {
    let prefix = format!("obs_encoder.obs_nets.{camera}.");
    let bad = |k: &str, msg: &str| InteropError::Input { key: format!("{prefix}{k}"), msg: msg.to_string() };
    let mut out = BTreeMap::new();
    let mut copies: Vec<(String, &Tensor)> = Vec::new();
    let (mut pos_x, mut pos_y) = (None, None);
    for (k, t) in state {
        let Some(rest) = k.strip_prefix(&prefix) else { continue };
        if let Some(r) = rest.strip_prefix("backbone.nets.") {
            out.insert(format!("backbone.{r}"), t.shallow_clone());
        } else if let Some(r) = rest.strip_prefix("nets.0.nets.") {
            copies.push((format!("backbone.{r}"), t));
        } else if let Some(r) = rest.strip_prefix("pool.nets.") {
            out.insert(format!("pool.nets.{r}"), t.shallow_clone());
        } else if let Some(r) = rest.strip_prefix("nets.1.nets.") {
            copies.push((format!("pool.nets.{r}"), t));
        } else if let Some(r) = rest.strip_prefix("nets.3.") {
            out.insert(format!("out.{r}"), t.shallow_clone());
        } else {
            match rest {
                "pool.pos_x" => pos_x = Some(t),
                "pool.pos_y" => pos_y = Some(t),
                "nets.1.pos_x" | "nets.1.pos_y" => {}
                "pool.temperature" | "nets.1.temperature" => {
                    if (t.f_to_kind(Kind::Double)?.f_sub_scalar(1.0)?.f_abs()?.f_max()?.f_double_value(&[])?) != 0.0 {
                        return Err(bad(rest, "a SpatialSoftmax temperature other than 1 is not supported"));
                    }
                }
                _ => return Err(bad(rest, "not a key of robomimic's VisualCore")),
            }
        }
    }
    for (k, t) in copies {
        let same = out.get(&k).map(|o| o.size() == t.size() && o.f_equal(t).unwrap_or(false)).unwrap_or(false);
        if !same {
            return Err(bad(&k, "the duplicated `nets.*` copy differs from (or lacks) its `backbone`/`pool` original"));
        }
    }
    let (Some(x), Some(y)) = (pos_x, pos_y) else { return Err(bad("pool.pos_x", "missing (with pool.pos_y)")) };
    out.insert("pool.pos_grid".into(), Tensor::f_cat(&[x.f_reshape([-1, 1])?, y.f_reshape([-1, 1])?], 1)?);
    Ok(out)
}
