//! [`LeRobotDiffusion`]: the policy itself, loaded from a `pretrained_model/` folder and run with
//! LeRobot's numerics on our networks.
use std::collections::BTreeMap;
use std::path::Path;

use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

use crate::{sample_chunk, InteropError};
use crate::diffusion::{NoiseSource, Scheduler};
use crate::nn::{load_into, read_safetensors, ConditionalUnet1D, RgbEncoder, StateDictError};
use diffpolicy_runtime::policy::NativePolicy;

use super::*;

/// A LeRobot diffusion policy, loaded and ready to predict.
#[derive(Debug)]
pub struct LeRobotDiffusion {
    /// The validated config.
    pub config: LeRobotConfig,
    vs: VarStore,
    unet: ConditionalUnet1D,
    rgb_encoders: Vec<RgbEncoder>,
    scheduler: Scheduler,
    normalizer: LeRobotNormalizer,
    unnormalizer: LeRobotNormalizer,
    rename_map: BTreeMap<String, String>,
    /// The libtorch-free engine, once [`Self::select_runtime`] attached it (see `native.rs`).
    pub(super) native: Option<Box<NativePolicy>>,
}

/// The statistics buffers of the older layout, taken out of the weights: `(module, key) → tensor`
/// with module one of `normalize_inputs`, `normalize_targets`, `unnormalize_outputs`.
pub(super) fn take_legacy_buffers(weights: &mut BTreeMap<String, Tensor>) -> BTreeMap<String, BTreeMap<String, Tensor>> {
    let mut out: BTreeMap<String, BTreeMap<String, Tensor>> = BTreeMap::new();
    let keys: Vec<String> = weights.keys().filter(|k| k.contains(".buffer_")).cloned().collect();
    for k in keys {
        let Some((module, rest)) = k.split_once(".buffer_") else { continue };
        if let Some(t) = weights.remove(&k) {
            out.entry(module.to_string()).or_default().insert(rest.to_string(), t);
        }
    }
    out
}

impl LeRobotDiffusion {
    /// Loads a `pretrained_model/` directory onto `device`.
    ///
    /// # Errors
    /// An unsupported config value (naming the field), weights that do not match the network
    /// (missing, unexpected or mis-shaped keys, in LeRobot's names), or missing statistics.
    pub fn load(dir: &Path, device: Device) -> Result<Self, InteropError> {
        let config = LeRobotConfig::from_dir(dir)?;
        let model_path = dir.join(MODEL_FILE);
        let mut weights = read_safetensors(&model_path)?;
        let legacy = take_legacy_buffers(&mut weights);

        let mut vs = VarStore::new(device);
        let root = vs.root() / "diffusion";
        let unet = ConditionalUnet1D::new(&(&root / "unet"), &config.unet)?;
        let n_cams = config.cameras().count();
        let rgb_encoders = match &config.rgb_encoder {
            None => Vec::new(),
            Some(rc) if config.separate_rgb_encoder_per_camera => {
                (0..n_cams).map(|i| RgbEncoder::new(&(&root / "rgb_encoder" / i), rc)).collect::<Result<_, _>>()?
            }
            Some(rc) => vec![RgbEncoder::new(&(&root / "rgb_encoder"), rc)?],
        };
        let mapped: BTreeMap<String, Tensor> = weights.into_iter().map(|(k, t)| (key_from_lerobot(&k), t)).collect();
        load_into(&mut vs, &mapped, "").map_err(|e| InteropError::Weights { path: model_path.clone(), source: in_lerobot_names(e) })?;
        vs.freeze();

        // Which features each normalizer handles, by its mapping; features outside a processor's
        // own `features` list pass through (as LeRobot's).
        let modes_in = |feats: &mut dyn Iterator<Item = &Feature>,
                        map: &BTreeMap<FeatureType, NormMode>,
                        only: Option<&Vec<String>>|
         -> Vec<(String, NormMode)> {
            feats
                .map(|x| {
                    let handled = only.is_none_or(|o| o.contains(&x.key));
                    (x.key.clone(), if handled { map.get(&x.ty).copied().unwrap_or(NormMode::Identity) } else { NormMode::Identity })
                })
                .collect()
        };
        let modes = |feats: &mut dyn Iterator<Item = &Feature>, map: &BTreeMap<FeatureType, NormMode>| modes_in(feats, map, None);
        let (normalizer, unnormalizer, rename_map) = if legacy.is_empty() {
            let pre = read_processor(dir, "policy_preprocessor", "normalizer_processor")?;
            let post = read_processor(dir, "policy_postprocessor", "unnormalizer_processor")?;
            let (Some(pre), Some(post)) = (pre, post) else {
                return Err(InteropError::Format {
                    path: dir.to_path_buf(),
                    msg: "no normalization statistics: neither policy_{pre,post}processor normalizer steps nor normalize_inputs.buffer_* keys in model.safetensors".into(),
                });
            };
            let pre_stats = read_safetensors(&pre.state_file)?;
            let post_stats = read_safetensors(&post.state_file)?;
            let pre_map = pre.norm_map.unwrap_or_else(|| config.normalization_mapping.clone());
            let post_map = post.norm_map.unwrap_or_else(|| config.normalization_mapping.clone());
            (
                LeRobotNormalizer::new(
                    &modes_in(&mut config.input_features.iter(), &pre_map, pre.features.as_ref()),
                    &pre_stats,
                    EpsRule::Processor(pre.eps),
                    &pre.state_file,
                )?,
                LeRobotNormalizer::new(
                    &modes_in(&mut std::iter::once(&config.action), &post_map, post.features.as_ref()),
                    &post_stats,
                    EpsRule::Processor(post.eps),
                    &post.state_file,
                )?,
                pre.rename_map,
            )
        } else {
            // Buffers are named by the feature key with '.' → '_'.
            let flat = |module: &str, feats: &[&Feature]| -> BTreeMap<String, Tensor> {
                let m = legacy.get(module);
                let mut out = BTreeMap::new();
                for x in feats {
                    let buf = x.key.replace('.', "_");
                    for (k, t) in m.into_iter().flatten() {
                        if let Some(stat) = k.strip_prefix(&format!("{buf}.")) {
                            out.insert(format!("{}.{stat}", x.key), t.shallow_clone());
                        }
                    }
                }
                out
            };
            let inputs: Vec<&Feature> = config.input_features.iter().collect();
            let map = &config.normalization_mapping;
            (
                LeRobotNormalizer::new(&modes(&mut inputs.iter().copied(), map), &flat("normalize_inputs", &inputs), EpsRule::Legacy, &model_path)?,
                LeRobotNormalizer::new(
                    &modes(&mut std::iter::once(&config.action), map),
                    &flat("unnormalize_outputs", &[&config.action]),
                    EpsRule::Legacy,
                    &model_path,
                )?,
                BTreeMap::new(),
            )
        };
        let scheduler = Scheduler::new(&config.scheduler)?;
        Ok(Self { config, vs, unet, rgb_encoders, scheduler, normalizer, unnormalizer, rename_map, native: None })
    }

    /// The variables (LeRobot's encoder names, our U-Net names under `diffusion.unet.`).
    pub fn var_store(&self) -> &VarStore {
        &self.vs
    }

    /// The preprocessor's normalizer (inputs) and the postprocessor's unnormalizer (action).
    pub fn normalizers(&self) -> (&LeRobotNormalizer, &LeRobotNormalizer) {
        (&self.normalizer, &self.unnormalizer)
    }

    /// The device the policy runs on.
    pub fn device(&self) -> Device {
        self.vs.device()
    }

    /// Checks and normalizes the raw input windows (keys as LeRobot's features, after the
    /// preprocessor's rename map); uint8 images are scaled to [0, 1] first.
    ///
    /// # Shapes
    /// each `observation.*`: (B, To, *feature shape) → the same, float32 on the policy's device.
    pub fn normalize_inputs(&self, obs: &BTreeMap<String, Tensor>) -> Result<BTreeMap<String, Tensor>, InteropError> {
        self.checked_inputs(obs)?
            .into_iter()
            .map(|(k, x)| {
                let n = self.normalizer.normalize(&k, &x.f_to_device(self.device())?)?;
                Ok((k, n))
            })
            .collect()
    }

    /// The raw input windows renamed by the preprocessor's rename map, each checked against its
    /// feature's shape and made float32 (uint8 images scaled to [0, 1]).
    ///
    /// # Shapes
    /// each `observation.*`: (B, To, *feature shape) → the same, float32.
    pub(super) fn checked_inputs(&self, obs: &BTreeMap<String, Tensor>) -> Result<BTreeMap<String, Tensor>, InteropError> {
        let renamed: BTreeMap<&str, &Tensor> = obs.iter().map(|(k, t)| (self.rename_map.get(k).map_or(k.as_str(), String::as_str), t)).collect();
        let mut batch = None;
        let mut out = BTreeMap::new();
        for feat in &self.config.input_features {
            let bad = |msg: String| InteropError::Input { key: feat.key.clone(), msg };
            let t = renamed.get(feat.key.as_str()).ok_or_else(|| bad("missing from the input".into()))?;
            let size = t.size();
            let b = *batch.get_or_insert(size.first().copied().unwrap_or(0));
            let mut want = vec![b, self.config.n_obs_steps];
            want.extend_from_slice(&feat.shape);
            if size != want {
                return Err(bad(format!("expected shape (B, n_obs_steps, ...) = {want:?}, got {size:?}")));
            }
            let x = match t.kind() {
                Kind::Uint8 if feat.ty == FeatureType::Visual => t.f_to_kind(Kind::Float)?.f_div_scalar(255.0)?,
                _ if t.is_floating_point() => t.f_to_kind(Kind::Float)?,
                k => return Err(bad(format!("expected a floating tensor (or uint8 images), got {k:?}"))),
            };
            out.insert(feat.key.clone(), x);
        }
        Ok(out)
    }

    /// LeRobot's `_prepare_global_conditioning` on normalized inputs.
    ///
    /// # Shapes
    /// inputs (B, To, …) → (B, G), per step [state ‖ cameras… ‖ env_state].
    pub fn global_cond(&self, normalized: &BTreeMap<String, Tensor>) -> Result<Tensor, InteropError> {
        let get = |k: &str| normalized.get(k).ok_or_else(|| InteropError::Input { key: k.to_string(), msg: "missing from the input".into() });
        let state = get(STATE_KEY)?;
        let (b, s) = (state.size()[0], state.size()[1]);
        let mut feats = vec![state.shallow_clone()];
        let cams: Vec<&Tensor> = self.config.cameras().map(|c| get(&c.key)).collect::<Result<_, _>>()?;
        if !cams.is_empty() {
            // (B, To, N, C, H, W), as LeRobot stacks `observation.images` at dim -4.
            let images = Tensor::f_stack(&cams, 2)?;
            let is = images.size();
            let n = cams.len() as i64;
            let per_image = |x: &Tensor| -> Result<Tensor, InteropError> { Ok(x.f_reshape([-1, is[3], is[4], is[5]])?) };
            let f = if self.rgb_encoders.len() == 1 {
                self.rgb_encoders[0].forward(&per_image(&images)?, false)?.f_reshape([b, s, -1])?
            } else {
                let per_cam = (0..n)
                    .map(|i| Ok(self.rgb_encoders[i as usize].forward(&per_image(&images.f_select(2, i)?)?, false)?))
                    .collect::<Result<Vec<_>, InteropError>>()?;
                Tensor::f_stack(&per_cam, 1)?.f_reshape([b, s, -1])?
            };
            feats.push(f);
        }
        if let Some(e) = self.config.env_state() {
            feats.push(get(&e.key)?.shallow_clone());
        }
        Ok(Tensor::f_cat(&feats, -1)?.f_flatten(1, -1)?)
    }

    /// The whole normalized chunk x₀ (B, horizon, Da), sampled from x_T = `noise` (or N(0, I)).
    pub fn sample_normalized(
        &self,
        global_cond: &Tensor,
        noise: Option<&Tensor>,
        num_inference_steps: usize,
        step_noise: &mut dyn NoiseSource,
    ) -> Result<Tensor, InteropError> {
        let shape = [global_cond.size()[0], self.config.horizon, self.config.action.shape[0]];
        sample_chunk(&self.scheduler, &self.unet, global_cond, noise, shape, num_inference_steps, step_noise)
    }

    /// The unnormalized action chunk for raw observation windows, as LeRobot's
    /// `generate_actions` followed by the postprocessor; `num_inference_steps` `None` takes the
    /// config's.
    ///
    /// # Shapes
    /// - `obs`: `observation.*` windows (B, To, …);
    /// - `noise`: x_T (B, horizon, Da), optional (else drawn from `step_noise`);
    /// - returns (B, n_action_steps, Da).
    pub fn predict(
        &self,
        obs: &BTreeMap<String, Tensor>,
        noise: Option<&Tensor>,
        num_inference_steps: Option<usize>,
        step_noise: &mut dyn NoiseSource,
    ) -> Result<Tensor, InteropError> {
        let seq = self.predict_sequence(obs, noise, num_inference_steps, step_noise)?;
        Ok(seq.f_narrow(1, self.config.n_obs_steps - 1, self.config.n_action_steps)?)
    }

    /// The whole unnormalized predicted sequence; [`Self::predict`] keeps its executable
    /// steps `[n_obs_steps − 1, n_obs_steps − 1 + n_action_steps)`.
    ///
    /// # Shapes
    /// as [`Self::predict`], but returns (B, horizon, Da).
    pub fn predict_sequence(
        &self,
        obs: &BTreeMap<String, Tensor>,
        noise: Option<&Tensor>,
        num_inference_steps: Option<usize>,
        step_noise: &mut dyn NoiseSource,
    ) -> Result<Tensor, InteropError> {
        let steps = num_inference_steps.unwrap_or(self.config.num_inference_steps());
        if let Some(native) = &self.native {
            return self.predict_native(native, obs, noise, steps, step_noise);
        }
        tch::no_grad(|| {
            let normalized = self.normalize_inputs(obs)?;
            let cond = self.global_cond(&normalized)?;
            let x0 = self.sample_normalized(&cond, noise, steps, step_noise)?;
            self.unnormalizer.unnormalize(ACTION_KEY, &x0)
        })
    }
}

/// Rewrites a load mismatch in LeRobot's key names.
pub(super) fn in_lerobot_names(e: StateDictError) -> StateDictError {
    match e {
        StateDictError::Mismatch { prefix, missing, unexpected, shape_mismatches } => StateDictError::Mismatch {
            prefix,
            missing: missing.iter().map(|k| key_to_lerobot(k)).collect(),
            unexpected: unexpected.iter().map(|k| key_to_lerobot(k)).collect(),
            shape_mismatches: shape_mismatches.into_iter().map(|(k, a, b)| (key_to_lerobot(&k), a, b)).collect(),
        },
        other => other,
    }
}
