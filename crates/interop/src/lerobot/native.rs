//! A LeRobot diffusion policy on the libtorch-free runtime (`diffpolicy_runtime`).
//!
//! LeRobot's policy is our network with other names and its own normalizer, so it is written as
//! one of our checkpoints (in a temporary folder, removed once loaded) and run by the runtime's
//! [`NativePolicy`]:
//!
//! - `model.*`: the U-Net, under our (diffusion_policy's) names ([`unet_key_from_lerobot`]);
//! - `obs_encoder.rgb_encoder[.i].*`: the camera encoders, whose names below that are LeRobot's
//!   in both;
//! - `normalizer.params_dict.{obs, action, <camera>}.{scale, offset}`: every LeRobot
//!   normalization is an affine map per element ([`LeRobotNormalizer::affine`]): MIN_MAX
//!   x̂ = 2(x − min)/d − 1, MEAN_STD x̂ = (x − mean)/(std + eps), IDENTITY; a camera's is per
//!   channel. The action is unnormalized by the inverse map.
//! - The condition of each step is LeRobot's `[state ‖ cameras… ‖ env_state]`: without cameras
//!   that is one observation vector `[state ‖ env_state]` (its normalizer the two joined); with
//!   cameras it is the runtime's `[state ‖ cameras]`, so a checkpoint with cameras *and* an
//!   environment state is refused natively.
//!
//! The noise is drawn in the shapes tch draws it (x_T first, then each step's z), so both
//! engines sample from the same draws; `auto` runs the native engine where a probe chunk matches
//! tch's (`policy::engine::choose_engine`).
use std::collections::BTreeMap;

use tch::{Device, Kind, Tensor};

use crate::diffusion::{NoiseSource, ReplayNoise};
use crate::policy::engine::{choose_engine, predict_native, probe_draws, probe_frames, probe_values, relative_deviation, EngineInfo, PROBE_STEPS};
use crate::policy::checkpoint::{Checkpoint, FORMAT};
use crate::policy::RuntimeSelection;
use crate::InteropError;
use diffpolicy_runtime::policy::{LoadOptions, NativePolicy};
use diffpolicy_runtime::Backend;

use super::*;

impl LeRobotDiffusion {
    /// Attaches the engine `sel` asks for: from then on [`Self::predict_sequence`] runs on it.
    ///
    /// # Errors
    /// `native` where the runtime cannot run this checkpoint (naming why), or a non-f32 precision
    /// with `tch` or `auto`.
    pub fn select_runtime(&mut self, sel: &RuntimeSelection) -> anyhow::Result<EngineInfo> {
        self.native = None;
        let (native, info) = choose_engine(sel, || self.load_native(sel), |n| self.probe(n))?;
        self.native = native.map(Box::new);
        Ok(info)
    }

    /// The engine [`Self::predict_sequence`] runs on: `tch` or `native`.
    pub fn engine(&self) -> &'static str {
        if self.native.is_some() {
            "native"
        } else {
            "tch"
        }
    }

    fn load_native(&self, sel: &RuntimeSelection) -> anyhow::Result<NativePolicy> {
        anyhow::ensure!(self.device() == Device::Cpu, "the native runtime runs on the CPU; this policy is on {:?}", self.device());
        let dir = tempfile::tempdir()?;
        let path = dir.path().join("lerobot.safetensors");
        self.native_checkpoint()?.save(&path)?;
        let opts = LoadOptions { precision: sel.precision, backend: Backend::Native, threads: sel.threads, prefer_ema: false };
        Ok(NativePolicy::load(&path, &opts)?)
    }

    /// The policy as one of our checkpoints (the module docs say how each part maps).
    ///
    /// # Errors
    /// Cameras together with an environment state, or a variable outside the U-Net and the
    /// encoders.
    pub fn native_checkpoint(&self) -> Result<Checkpoint, InteropError> {
        let c = &self.config;
        let unsupported = |reason: String| InteropError::Unsupported { path: CONFIG_FILE.into(), field: "input_features".into(), reason };
        let cams: Vec<&Feature> = c.cameras().collect();
        if !cams.is_empty() && c.env_state().is_some() {
            return Err(unsupported(format!(
                "the native runtime conditions on [state ‖ cameras]; LeRobot puts `{ENV_STATE_KEY}` after the camera features (run it with --runtime tch)"
            )));
        }
        let mut ck = Checkpoint::default();
        for (name, t) in self.var_store().variables() {
            let ours = if let Some(rest) = name.strip_prefix(UNET_PREFIX) {
                format!("model.{rest}")
            } else if let Some(rest) = name.strip_prefix("diffusion.rgb_encoder") {
                format!("obs_encoder.rgb_encoder{rest}")
            } else {
                return Err(InteropError::Format { path: MODEL_FILE.into(), msg: format!("variable `{name}` is neither the U-Net's nor an image encoder's") });
            };
            ck.tensors.insert(ours, t);
        }
        // obs = [state ‖ env_state], action, and each camera's per-channel map.
        let low: Vec<&Feature> = c.state().into_iter().chain(c.env_state()).collect();
        let obs_dim: i64 = low.iter().map(|f| f.shape.iter().product::<i64>()).sum();
        let (mut scales, mut offsets) = (Vec::new(), Vec::new());
        for f in &low {
            let (s, o) = self.affine_or_identity(self.normalizers().0, f)?;
            scales.push(s);
            offsets.push(o);
        }
        let mut field = |name: &str, scale: Tensor, offset: Tensor| {
            ck.tensors.insert(format!("normalizer.params_dict.{name}.scale"), scale);
            ck.tensors.insert(format!("normalizer.params_dict.{name}.offset"), offset);
        };
        field("obs", Tensor::f_cat(&scales, 0)?, Tensor::f_cat(&offsets, 0)?);
        let (s, o) = self.affine_or_identity(self.normalizers().1, &c.action)?;
        field("action", s, o);
        for cam in &cams {
            if let Some((s, o)) = self.normalizers().0.affine(&cam.key)? {
                // (C, 1, 1) statistics (or a scalar) → one value per channel.
                let ch = cam.shape[0];
                let per_channel = |t: Tensor| -> Result<Tensor, InteropError> {
                    let flat = t.f_flatten(0, -1)?;
                    match flat.size()[0] {
                        n if n == ch => Ok(flat),
                        1 => Ok(flat.f_expand([ch], false)?.f_contiguous()?),
                        n => Err(InteropError::Format {
                            path: MODEL_FILE.into(),
                            msg: format!("`{}`'s normalization statistics have {n} values; the native runtime takes one per channel ({ch})", cam.key),
                        }),
                    }
                };
                field(&cam.key, per_channel(s)?, per_channel(o)?);
            }
        }
        let mut policy = toml::Table::new();
        let mut put = |k: &str, v: toml::Value| {
            policy.insert(k.into(), v);
        };
        put("kind", "diffusion".into());
        put("horizon", c.horizon.into());
        put("n_obs_steps", c.n_obs_steps.into());
        put("n_action_steps", c.n_action_steps.into());
        put("network", "unet".into());
        put("unet", to_toml(&c.unet)?);
        put("scheduler", to_toml(&c.scheduler)?);
        if let Some(rc) = &c.rgb_encoder {
            let mut image = toml::Table::new();
            image.insert("cameras".into(), toml::Value::Array(cams.iter().map(|f| f.key.clone().into()).collect()));
            image.insert("encoder".into(), to_toml(&rc.with_explicit_crop())?);
            image.insert("separate_encoder_per_camera".into(), c.separate_rgb_encoder_per_camera.into());
            put("image", toml::Value::Table(image));
        }
        let mut config = toml::Table::new();
        config.insert("policy".into(), toml::Value::Table(policy));
        let text = toml::to_string(&config).map_err(|e| InteropError::Format { path: CONFIG_FILE.into(), msg: format!("{e}") })?;
        ck.metadata.insert("format".into(), FORMAT.into());
        ck.metadata.insert("config".into(), text);
        ck.metadata.insert("state".into(), serde_json::json!({"obs_dim": obs_dim, "action_dim": c.action.shape[0]}).to_string());
        Ok(ck)
    }

    /// A low-dimensional feature's affine map, (D,) each; IDENTITY as ones and zeros.
    fn affine_or_identity(&self, norm: &LeRobotNormalizer, f: &Feature) -> Result<(Tensor, Tensor), InteropError> {
        let d = f.shape.iter().product::<i64>();
        Ok(match norm.affine(&f.key)? {
            Some((s, o)) => (s.f_reshape([d])?, o.f_reshape([d])?),
            None => (Tensor::f_ones([d], (Kind::Float, Device::Cpu))?, Tensor::f_zeros([d], (Kind::Float, Device::Cpu))?),
        })
    }

    /// The whole unnormalized sequence on the native engine, from raw windows.
    ///
    /// # Shapes
    /// as [`Self::predict_sequence`]: `observation.*` (B, To, …) → (B, horizon, Da).
    pub(super) fn predict_native(
        &self,
        native: &NativePolicy,
        obs: &BTreeMap<String, Tensor>,
        noise: Option<&Tensor>,
        steps: usize,
        step_noise: &mut dyn NoiseSource,
    ) -> Result<Tensor, InteropError> {
        let x = self.checked_inputs(obs)?;
        let get = |k: &str| x.get(k).ok_or_else(|| InteropError::Input { key: k.to_string(), msg: "missing from the input".into() });
        let c = &self.config;
        let low: Vec<&Tensor> = c.state().into_iter().chain(c.env_state()).map(|f| get(&f.key)).collect::<Result<_, _>>()?;
        let state = Tensor::f_cat(&low, -1)?;
        let cams: Vec<&Tensor> = c.cameras().map(|f| get(&f.key)).collect::<Result<_, _>>()?;
        let images = if cams.is_empty() { None } else { Some(Tensor::f_stack(&cams, 2)?) };
        let shape = [state.size()[0], c.horizon, c.action.shape[0]];
        if let Some(n) = noise {
            if n.size() != shape {
                return Err(InteropError::Input { key: "noise".into(), msg: format!("expected (B, horizon, action_dim) = {shape:?}, got {:?}", n.size()) });
            }
        }
        let mut source = crate::predict::FirstDraw { first: noise.map(Tensor::shallow_clone), rest: step_noise };
        let chunk = predict_native(native, &state, images.as_ref(), steps, &mut source).map_err(|e| InteropError::Input { key: STATE_KEY.into(), msg: format!("{e:#}") })?;
        Ok(chunk.action_pred)
    }

    /// max |native − tch| / max |tch| of one sequence on a probe window.
    fn probe(&self, native: &NativePolicy) -> anyhow::Result<f64> {
        let c = &self.config;
        let to = c.n_obs_steps;
        let mut inputs = BTreeMap::new();
        for f in &c.input_features {
            let n = (to * f.shape.iter().product::<i64>()) as usize;
            let v = if f.ty == FeatureType::Visual { probe_frames(n) } else { probe_values(n) };
            let mut shape = vec![1, to];
            shape.extend_from_slice(&f.shape);
            inputs.insert(f.key.clone(), Tensor::f_from_slice(&v)?.f_reshape(shape)?);
        }
        let steps = PROBE_STEPS.min(c.scheduler.num_train_timesteps);
        let len = (c.horizon * c.action.shape[0]) as usize;
        let draws = probe_draws(steps, len);
        let replay = || ReplayNoise::new(draws.iter().map(|v| Tensor::from_slice(v).reshape([1, c.horizon, c.action.shape[0]])).collect());
        anyhow::ensure!(self.native.is_none(), "internal: probing with the native engine attached");
        let want = self.predict_sequence(&inputs, None, Some(steps), &mut replay())?;
        let got = self.predict_native(native, &inputs, None, steps, &mut replay())?;
        let flat = |t: &Tensor| -> anyhow::Result<Vec<f32>> { Ok(Vec::<f32>::try_from(&t.f_to_kind(Kind::Float)?.f_flatten(0, -1)?.f_contiguous()?)?) };
        Ok(relative_deviation(&flat(&got)?, &flat(&want)?))
    }
}

/// A config as a TOML value.
fn to_toml<T: serde::Serialize>(v: &T) -> Result<toml::Value, InteropError> {
    toml::Value::try_from(v).map_err(|e| InteropError::Format { path: CONFIG_FILE.into(), msg: format!("{e}") })
}
