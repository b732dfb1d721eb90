//! [`LoadedPolicy`]: any checkpoint `diffpolicy` can run, behind one chunk-prediction call.
//!
//! `predict` and `serve` read three formats (see [`CheckpointFormat`]): a LeRobot diffusion
//! `pretrained_model/`, a diffusion_policy low-dim `.ckpt` (or its converted folder), and our own
//! training checkpoints. Each names its inputs differently; [`PolicySpec`] says what one
//! expects, and [`LoadedPolicy::predict`] maps raw observation windows to raw actions.
//!
//! ```text
//! inputs {key: (B, n_obs_steps, …)} ──► normalize ─► network ─► sample (B, horizon, Da)
//!                                                                   │ unnormalize
//!                                        action_pred (B, horizon, Da) ─► action = steps
//!                                        [first_action_step, first_action_step + n_action_steps)
//! ```
use std::collections::BTreeMap;
use std::path::Path;

use tch::{Device, Kind, Tensor};

use super::diffusion_policy::{with_converted, DpLowdimPolicy, OBS_KEY};
use super::dp_hybrid::{is_hybrid_cfg, join_low_dim, DpHybridPolicy};
use super::lerobot::{FeatureType, LeRobotDiffusion};
use super::predict::CheckpointFormat;
use super::InteropError;
use crate::diffusion::NoiseSource;
use crate::policy::{Policy, Runtime, RuntimeSelection};

/// How a feature's values are given.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FeatureDtype {
    /// A float vector, (D,) per step.
    Float32,
    /// A camera image, (C, H, W) per step, float in [0, 1].
    Image,
}

impl FeatureDtype {
    /// The dtype, in words (`float32`, `image`).
    pub fn name(self) -> &'static str {
        match self {
            Self::Float32 => "float32",
            Self::Image => "image",
        }
    }
}

/// One input feature: its key and the shape of one step.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FeatureSpec {
    pub key: String,
    /// (D,) or (C, H, W).
    pub shape: Vec<i64>,
    pub dtype: FeatureDtype,
}

/// What a loaded policy reads and returns.
#[derive(Debug, Clone, PartialEq)]
pub struct PolicySpec {
    /// The inputs, in the policy's condition order.
    pub features: Vec<FeatureSpec>,
    pub action_dim: i64,
    pub n_obs_steps: usize,
    pub horizon: usize,
    pub n_action_steps: usize,
    /// The first executed step of the predicted sequence (n_obs_steps − 1, or diffusion_policy's
    /// `oa_step_convention = false` n_obs_steps).
    pub first_action_step: usize,
    /// The denoising steps a call uses.
    pub num_inference_steps: usize,
    pub format: CheckpointFormat,
    /// The policy, in words (`diffusion (DP-C)`, `LeRobot diffusion`, …).
    pub policy: String,
}

/// One prediction.
#[derive(Debug)]
pub struct Prediction {
    /// (B, n_action_steps, Da), raw.
    pub action: Tensor,
    /// (B, horizon, Da), raw: the whole predicted sequence.
    pub action_pred: Tensor,
}

/// The network behind a [`LoadedPolicy`].
enum Inner {
    LeRobot(LeRobotDiffusion),
    DpLowdim(DpLowdimPolicy),
    DpHybrid(Box<DpHybridPolicy>),
    Diffpolicy(Box<Policy>),
}

/// A checkpoint of any format `diffpolicy` reads, ready to predict chunks.
pub struct LoadedPolicy {
    inner: Inner,
    spec: PolicySpec,
    /// The engine the network runs on, in words (`tch runtime, f32 weights (…)`).
    engine: String,
}

impl LoadedPolicy {
    /// Loads the checkpoint at `path` (format detected as [`CheckpointFormat::detect`]).
    /// `num_inference_steps` overrides the checkpoint's own step count. Diffpolicy checkpoints
    /// run their EMA weights, on `device` when it is available.
    ///
    /// # Errors
    /// An unreadable or invalid checkpoint, or a recurrent policy (LSTM-GMM), which has no
    /// chunk to predict.
    pub fn load(path: &Path, device: Device, num_inference_steps: Option<usize>) -> Result<Self, InteropError> {
        let tch = RuntimeSelection { runtime: Runtime::Tch, ..Default::default() };
        Self::load_on(path, device, num_inference_steps, &tch)
    }

    /// [`LoadedPolicy::load`] on the engine `runtime` selects ([`Policy::select_runtime`]): our
    /// own checkpoints, diffusion_policy's (low-dim and hybrid image), which map onto our
    /// policies, and LeRobot's (written as one of ours, `lerobot/native.rs`) can all run on the
    /// libtorch-free runtime.
    pub fn load_on(path: &Path, device: Device, num_inference_steps: Option<usize>, runtime: &RuntimeSelection) -> Result<Self, InteropError> {
        let format = CheckpointFormat::detect(path)?;
        let bad = |e: anyhow::Error| InteropError::Format { path: path.to_path_buf(), msg: format!("{e:#}") };
        let mut loaded = Self::load_format(path, format, device, num_inference_steps)?;
        if runtime.runtime == Runtime::Tch && !matches!(loaded.inner, Inner::Diffpolicy(_)) {
            return Ok(loaded);
        }
        match &mut loaded.inner {
            Inner::Diffpolicy(p) => loaded.engine = p.select_runtime(path, runtime).map_err(bad)?.to_string(),
            Inner::DpHybrid(h) => loaded.engine = select_mapped(&mut h.policy, runtime).map_err(bad)?,
            Inner::DpLowdim(d) => {
                let mut p = d.to_policy()?;
                let engine = select_mapped(&mut p, runtime).map_err(bad)?;
                if p.engine().0 == "native" {
                    // Ours runs the same network, normalizer and observation window, now on the
                    // native engine; the executed steps are taken from the predicted sequence at
                    // the spec's first action step (`oa_step_convention`).
                    loaded.inner = Inner::Diffpolicy(Box::new(p));
                }
                loaded.engine = engine;
            }
            Inner::LeRobot(p) => loaded.engine = p.select_runtime(runtime).map_err(bad)?.to_string(),
        }
        Ok(loaded)
    }

    fn load_format(path: &Path, format: CheckpointFormat, device: Device, num_inference_steps: Option<usize>) -> Result<Self, InteropError> {
        // Building a network draws its initial weights (then overwritten) from libtorch's global
        // generator: hold the lock so that a seeded run elsewhere in the process keeps its stream.
        // Our own checkpoints take it in `checkpoint::load_policy`.
        let _rng = (format != CheckpointFormat::Diffpolicy).then(crate::torch_rng_lock);
        let (inner, spec) = match format {
            CheckpointFormat::LeRobot => {
                let p = LeRobotDiffusion::load(path, device)?;
                let c = &p.config;
                let features = c
                    .input_features
                    .iter()
                    .map(|f| FeatureSpec {
                        key: f.key.clone(),
                        shape: f.shape.clone(),
                        dtype: if f.ty == FeatureType::Visual { FeatureDtype::Image } else { FeatureDtype::Float32 },
                    })
                    .collect();
                let spec = PolicySpec {
                    features,
                    action_dim: c.action.shape[0],
                    n_obs_steps: c.n_obs_steps as usize,
                    horizon: c.horizon as usize,
                    n_action_steps: c.n_action_steps as usize,
                    first_action_step: c.n_obs_steps as usize - 1,
                    num_inference_steps: num_inference_steps.unwrap_or(c.num_inference_steps()),
                    format,
                    policy: "LeRobot diffusion (U-Net)".into(),
                };
                (Inner::LeRobot(p), spec)
            }
            CheckpointFormat::DiffusionPolicyCkpt | CheckpointFormat::DiffusionPolicyConverted => {
                let load = |dir: &Path| dp_converted(dir, format, device, num_inference_steps);
                return if format == CheckpointFormat::DiffusionPolicyCkpt { with_converted(path, load) } else { load(path) };
            }
            CheckpointFormat::Diffpolicy => {
                let bad = |e: anyhow::Error| InteropError::Format { path: path.to_path_buf(), msg: format!("{e:#}") };
                let (policy, header) = crate::policy::checkpoint::load_policy(path, true).map_err(bad)?;
                if policy.is_recurrent() {
                    return Err(InteropError::Format {
                        path: path.to_path_buf(),
                        msg: format!("a {} policy is recurrent (one action per step from its LSTM state): it predicts no chunk to serve", policy.kind().name()),
                    });
                }
                let c = &policy.cfg;
                let mut features = vec![FeatureSpec { key: OBS_KEY.into(), shape: vec![policy.obs_dim as i64], dtype: FeatureDtype::Float32 }];
                if let Some(img) = policy.image_config() {
                    let shape = img.encoder.image_shape.to_vec();
                    features.extend(img.cameras.iter().map(|k| FeatureSpec { key: k.clone(), shape: shape.clone(), dtype: FeatureDtype::Image }));
                }
                let spec = PolicySpec {
                    features,
                    action_dim: policy.action_dim as i64,
                    n_obs_steps: c.n_obs_steps,
                    horizon: c.horizon,
                    n_action_steps: c.n_action_steps,
                    first_action_step: c.n_obs_steps.saturating_sub(1),
                    num_inference_steps: resolve_steps(&policy, num_inference_steps.unwrap_or(header.num_inference_steps)),
                    format,
                    policy: c.method_name().to_string(),
                };
                (Inner::Diffpolicy(Box::new(policy)), spec)
            }
        };
        Ok(Self { inner, spec, engine: TCH_ENGINE.into() })
    }

    /// The engine the network runs on, in words.
    pub fn engine(&self) -> &str {
        &self.engine
    }

    /// What the policy reads and returns.
    pub fn spec(&self) -> &PolicySpec {
        &self.spec
    }

    /// Our own policy, when the checkpoint is one of ours (to switch its sampler).
    pub fn diffpolicy_mut(&mut self) -> Option<&mut Policy> {
        match &mut self.inner {
            Inner::Diffpolicy(p) => Some(p),
            _ => None,
        }
    }

    /// Sets the denoising steps of later calls, and how the policy is described.
    pub fn set_sampling(&mut self, steps: usize, description: String) {
        self.spec.num_inference_steps = match &self.inner {
            Inner::Diffpolicy(p) => resolve_steps(p, steps),
            _ => steps,
        };
        self.spec.policy = description;
    }

    /// Predicts from raw observation windows. `noise` supplies x_T as its first draw and any
    /// sampler noise after it.
    ///
    /// # Shapes
    /// - `inputs`: every [`PolicySpec::features`] key, (B, n_obs_steps, …shape), raw (images
    ///   float in [0, 1]);
    /// - returns [`Prediction`]: (B, n_action_steps, Da) and (B, horizon, Da).
    pub fn predict(&self, inputs: &BTreeMap<String, Tensor>, noise: &mut dyn NoiseSource) -> Result<Prediction, InteropError> {
        self.check_inputs(inputs)?;
        let steps = Some(self.spec.num_inference_steps);
        let obs = || inputs.get(OBS_KEY).ok_or_else(|| InteropError::Input { key: OBS_KEY.into(), msg: "missing from the input".into() });
        let seq = match &self.inner {
            Inner::LeRobot(p) => p.predict_sequence(inputs, None, steps, noise)?,
            Inner::DpLowdim(p) => p.predict_sequence(obs()?, None, steps, noise)?,
            Inner::Diffpolicy(p) => return self.predict_ours(p, obs()?, inputs, None, noise),
            Inner::DpHybrid(p) => return self.predict_ours(&p.policy, &join_low_dim(inputs, &p.config.low_dim)?, inputs, None, noise),
        };
        let action = seq.f_narrow(1, self.spec.first_action_step as i64, self.spec.n_action_steps as i64)?;
        Ok(Prediction { action, action_pred: seq })
    }

    /// Every feature present, each window as [`check_input`] wants it.
    fn check_inputs(&self, inputs: &BTreeMap<String, Tensor>) -> Result<(), InteropError> {
        for f in &self.spec.features {
            if !inputs.contains_key(&f.key) {
                let reads: Vec<String> =
                    self.spec.features.iter().map(|f| format!("`{}` (B, {}, {})", f.key, self.spec.n_obs_steps, dims(&f.shape))).collect();
                return Err(InteropError::Input {
                    key: f.key.clone(),
                    msg: format!("missing from the input (this {} reads {})", self.spec.format.describe(), reads.join(", ")),
                });
            }
        }
        for f in &self.spec.features {
            check_input(f, &inputs[&f.key])?;
        }
        Ok(())
    }

    /// Whether [`Self::predict_continuing`] can run this policy (real-time chunking guides our
    /// own diffusion sampler on tch, executing from T_o − 1), and if not, why.
    pub fn continuation_support(&self) -> Result<(), String> {
        let p = match &self.inner {
            Inner::Diffpolicy(p) => p.as_ref(),
            Inner::DpHybrid(h) => &h.policy,
            Inner::LeRobot(_) | Inner::DpLowdim(_) => {
                return Err(format!("real-time chunking runs on diffpolicy checkpoints and converted diffusion_policy image checkpoints; this is a {}", self.spec.format.describe()))
            }
        };
        if !matches!(p.kind(), crate::policy::PolicyKind::Diffusion | crate::policy::PolicyKind::Consistency) {
            return Err(format!("real-time chunking guides a diffusion or consistency policy's sampler; this is a {} policy", p.kind().name()));
        }
        if p.engine().0 == "native" {
            return Err("real-time chunking differentiates through the network: serve with --runtime tch".into());
        }
        if self.spec.first_action_step + 1 != self.spec.n_obs_steps {
            return Err(format!("real-time chunking continues chunks executed from step T_o - 1; this checkpoint executes from step {}", self.spec.first_action_step));
        }
        Ok(())
    }

    /// The longest prefix the policy was trained to continue (`policy.prefix_conditioning`,
    /// for the `rtc-trained` execution); 0 when it was trained without one.
    pub fn prefix_trained_delay(&self) -> usize {
        match &self.inner {
            Inner::Diffpolicy(p) => p.cfg.prefix_trained_delay(),
            _ => 0,
        }
    }

    /// [`Self::predict`] for chunks that continue the ones in `c` (real-time chunking:
    /// `Policy::predict_action_continuing`); see [`Self::continuation_support`].
    ///
    /// # Shapes
    /// - `inputs` as [`Self::predict`]; `c.prev`: (B, horizon, Da), raw
    pub fn predict_continuing(
        &self,
        inputs: &BTreeMap<String, Tensor>,
        noise: &mut dyn NoiseSource,
        c: &crate::policy::diffusion::Continuation,
    ) -> Result<Prediction, InteropError> {
        self.check_inputs(inputs)?;
        let unsupported = |msg: String| InteropError::Input { key: "execution".into(), msg };
        self.continuation_support().map_err(unsupported)?;
        let obs = || inputs.get(OBS_KEY).ok_or_else(|| InteropError::Input { key: OBS_KEY.into(), msg: "missing from the input".into() });
        match &self.inner {
            Inner::Diffpolicy(p) => self.predict_ours(p, obs()?, inputs, Some(c), noise),
            Inner::DpHybrid(h) => self.predict_ours(&h.policy, &join_low_dim(inputs, &h.config.low_dim)?, inputs, Some(c), noise),
            Inner::LeRobot(_) | Inner::DpLowdim(_) => Err(unsupported("no sampler of ours to guide".into())),
        }
    }

    /// One of our policies (or one mapped onto ours) on `obs` and the spec's cameras, continuing
    /// `c` when given.
    fn predict_ours(
        &self,
        p: &Policy,
        obs: &Tensor,
        inputs: &BTreeMap<String, Tensor>,
        c: Option<&crate::policy::diffusion::Continuation>,
        noise: &mut dyn NoiseSource,
    ) -> Result<Prediction, InteropError> {
        let o = obs.f_to_kind(Kind::Float)?.f_to_device(p.device())?;
        // A visuomotor policy's cameras, each (B, T_o, C, H, W), stacked at dim 2.
        let cams: Vec<Tensor> = self
            .spec
            .features
            .iter()
            .filter(|f| f.dtype == FeatureDtype::Image)
            .filter_map(|f| inputs.get(&f.key))
            .map(|t| float_images(t).and_then(|t| t.f_to_device(p.device())))
            .collect::<Result<_, _>>()?;
        let images = if cams.is_empty() { None } else { Some(Tensor::f_stack(&cams, 2)?) };
        let steps = self.spec.num_inference_steps;
        let chunk = match c {
            // The guidance takes its own gradients; it turns them off everywhere else.
            Some(c) => p.predict_action_continuing(&o, images.as_ref(), steps, noise, c),
            None => tch::no_grad(|| p.predict_action(&o, images.as_ref(), steps, noise)),
        }
        .map_err(|e| InteropError::Input { key: OBS_KEY.into(), msg: format!("{e:#}") })?;
        // Ours executes from T_o − 1; a mapped reference policy may start at T_o.
        let action = if self.spec.first_action_step + 1 == self.spec.n_obs_steps {
            chunk.action
        } else {
            chunk.action_pred.f_narrow(1, self.spec.first_action_step as i64, self.spec.n_action_steps as i64)?
        };
        Ok(Prediction { action, action_pred: chunk.action_pred })
    }
}

/// Checks one input window before any engine sees it, as the server checks its requests: the
/// shape (B ≥ 1, steps, the feature's shape), a float tensor (uint8 for images), finite values,
/// and float images within [0, 1].
fn check_input(f: &FeatureSpec, t: &Tensor) -> Result<(), InteropError> {
    let bad = |msg: String| Err(InteropError::Input { key: f.key.clone(), msg });
    let size = t.size();
    if size.len() != 2 + f.shape.len() || size[2..] != f.shape[..] {
        return bad(format!("expected (B, steps, {}), got {size:?}", dims(&f.shape)));
    }
    if size[0] == 0 {
        return bad("a batch of 0 windows".into());
    }
    match (t.kind(), f.dtype) {
        (Kind::Uint8, FeatureDtype::Image) => return Ok(()),
        (k, _) if !t.is_floating_point() => return bad(format!("expected a float tensor{}, got {k:?}", if f.dtype == FeatureDtype::Image { " (or uint8)" } else { "" })),
        _ => {}
    }
    if !bool::try_from(t.f_isfinite()?.f_all()?)? {
        return bad("holds NaN or an infinity (values must be finite)".into());
    }
    if f.dtype == FeatureDtype::Image {
        let (lo, hi) = (t.f_min()?.f_double_value(&[])?, t.f_max()?.f_double_value(&[])?);
        if lo < 0.0 || hi > 1.0 {
            return bad(format!("float images must lie in [0, 1], these span [{lo}, {hi}] (pass uint8 for 0-255 pixels)"));
        }
    }
    Ok(())
}

/// Images as float in [0, 1]: uint8 pixels divided by 255.
fn float_images(t: &Tensor) -> Result<Tensor, tch::TchError> {
    match t.kind() {
        Kind::Uint8 => t.f_to_kind(Kind::Float)?.f_div_scalar(255.0),
        _ => t.f_to_kind(Kind::Float),
    }
}

/// How a policy on libtorch is described.
const TCH_ENGINE: &str = "tch runtime, f32 weights";

/// Selects the engine of a reference checkpoint mapped onto one of our policies: the mapped
/// policy is written as one of our checkpoints in a temporary folder (removed on return; the
/// native engine keeps no file open) and the engine loaded from there, with `auto`'s parity probe.
fn select_mapped(policy: &mut Policy, runtime: &RuntimeSelection) -> anyhow::Result<String> {
    use crate::policy::checkpoint::{Checkpoint, FORMAT};
    let dir = tempfile::tempdir()?;
    let path = dir.path().join("mapped.safetensors");
    let mut ck = Checkpoint::default();
    ck.tensors.extend(policy.vs().variables());
    ck.tensors.extend(policy.normalizer().to_named_tensors());
    let mut cfg = policy.cfg.clone();
    if let Some(img) = cfg.image.as_mut() {
        img.encoder = img.encoder.with_explicit_crop();
    }
    let mut config = toml::Table::new();
    config.insert("policy".into(), toml::Value::try_from(&cfg)?);
    ck.metadata.insert("format".into(), FORMAT.into());
    ck.metadata.insert("config".into(), toml::to_string(&config)?);
    ck.metadata.insert("state".into(), serde_json::json!({"obs_dim": policy.obs_dim, "action_dim": policy.action_dim}).to_string());
    ck.save(&path)?;
    Ok(policy.select_runtime(&path, runtime)?.to_string())
}

/// A converted diffusion_policy checkpoint, low-dim or hybrid image (by its cfg's `_target_`).
fn dp_converted(dir: &Path, format: CheckpointFormat, device: Device, num_inference_steps: Option<usize>) -> Result<LoadedPolicy, InteropError> {
    let cfg_path = dir.join("config.json");
    let text = crate::atomic::read_to_string(&cfg_path)?;
    let cfg: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| InteropError::Format { path: cfg_path.clone(), msg: format!("not valid JSON: {e}") })?;
    if is_hybrid_cfg(&cfg) {
        let p = DpHybridPolicy::load_converted(dir, device)?;
        let c = &p.config.policy;
        let img = c.image.as_ref().ok_or_else(|| InteropError::Format { path: cfg_path.clone(), msg: "no cameras".into() })?;
        let low: Vec<FeatureSpec> =
            p.config.low_dim.iter().map(|(k, d)| FeatureSpec { key: k.clone(), shape: vec![*d], dtype: FeatureDtype::Float32 }).collect();
        let cams: Vec<FeatureSpec> = img
            .cameras
            .iter()
            .map(|k| FeatureSpec { key: k.clone(), shape: img.encoder.image_shape.to_vec(), dtype: FeatureDtype::Image })
            .collect();
        let features = if img.images_first { cams.into_iter().chain(low).collect() } else { low.into_iter().chain(cams).collect() };
        let spec = PolicySpec {
            features,
            action_dim: c.unet.input_dim,
            n_obs_steps: c.n_obs_steps,
            horizon: c.horizon,
            n_action_steps: c.n_action_steps,
            first_action_step: c.n_obs_steps - 1,
            num_inference_steps: num_inference_steps.unwrap_or(c.scheduler.default_inference_steps()),
            format,
            policy: "diffusion_policy hybrid image diffusion (U-Net)".into(),
        };
        return Ok(LoadedPolicy { inner: Inner::DpHybrid(Box::new(p)), spec, engine: TCH_ENGINE.into() });
    }
    let p = DpLowdimPolicy::load_converted(dir, device)?;
    let c = &p.config;
    let spec = PolicySpec {
        features: vec![FeatureSpec { key: OBS_KEY.into(), shape: vec![c.obs_dim], dtype: FeatureDtype::Float32 }],
        action_dim: c.action_dim,
        n_obs_steps: c.n_obs_steps as usize,
        horizon: c.horizon as usize,
        n_action_steps: c.n_action_steps as usize,
        first_action_step: c.first_action_step() as usize,
        num_inference_steps: num_inference_steps.unwrap_or(c.scheduler.default_inference_steps()),
        format,
        policy: "diffusion_policy low-dim diffusion (U-Net)".into(),
    };
    Ok(LoadedPolicy { inner: Inner::DpLowdim(p), spec, engine: TCH_ENGINE.into() })
}

/// A diffusion policy's step count, with 0 (its scheduler's own setting) made explicit.
fn resolve_steps(policy: &Policy, steps: usize) -> usize {
    match (steps, policy.unet()) {
        (0, Some(p)) if policy.kind() == crate::policy::PolicyKind::Diffusion => p.scheduler().config().default_inference_steps(),
        _ => steps,
    }
}

/// `2, 96, 96` for a shape.
fn dims(shape: &[i64]) -> String {
    shape.iter().map(i64::to_string).collect::<Vec<_>>().join(", ")
}
