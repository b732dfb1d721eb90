//! `config.json`: the features, their normalization modes, and every field that changes the
//! computation (a value this port does not implement is refused, naming the field).
use std::collections::BTreeMap;
use std::path::Path;

use serde::de::{MapAccess, Visitor};
use serde::{Deserialize, Deserializer};
use serde_json::Value;

use crate::json_fields::Fields;
use crate::InteropError;
use crate::diffusion::{BetaSchedule, PredictionType, SamplerKind, Scheduler, SchedulerConfig};
use crate::nn::{ConditionalUnet1DConfig, ResNetNorm, RgbEncoderConfig};

use super::*;

/// A LeRobot feature type (`PolicyFeature.type`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum FeatureType {
    /// `STATE`: the robot state, `observation.state`.
    State,
    /// `VISUAL`: a camera, (C, H, W).
    Visual,
    /// `ENV`: the environment state, `observation.environment_state`.
    Env,
    /// `ACTION`.
    Action,
}

impl FeatureType {
    pub(super) fn parse(s: &str) -> Option<Self> {
        Some(match s {
            "STATE" => Self::State,
            "VISUAL" => Self::Visual,
            "ENV" => Self::Env,
            "ACTION" => Self::Action,
            _ => return None,
        })
    }
}

/// A LeRobot normalization mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum NormMode {
    /// (x − mean)/(std + eps).
    MeanStd,
    /// 2(x − min)/(max − min) − 1.
    MinMax,
    /// Unchanged.
    Identity,
}

impl NormMode {
    pub(super) fn parse(s: &str) -> Option<Self> {
        Some(match s {
            "MEAN_STD" => Self::MeanStd,
            "MIN_MAX" => Self::MinMax,
            "IDENTITY" => Self::Identity,
            _ => return None,
        })
    }
}

/// One input or output feature: its key, type and per-step shape.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Feature {
    /// `observation.state`, `observation.images.top`, `action`, …
    pub key: String,
    /// The feature's type.
    pub ty: FeatureType,
    /// The shape of one step ((D,) or (C, H, W)).
    pub shape: Vec<i64>,
}

/// What a LeRobot `DiffusionConfig` fixes about the computation, validated.
#[derive(Debug, Clone)]
pub struct LeRobotConfig {
    /// To, the observation steps per window.
    pub n_obs_steps: i64,
    /// The length of the denoised action sequence.
    pub horizon: i64,
    /// How many actions of the chunk are returned, from step To − 1.
    pub n_action_steps: i64,
    /// Input features in `config.json` order (the order of the cameras in the condition).
    pub input_features: Vec<Feature>,
    /// The action feature.
    pub action: Feature,
    /// `normalization_mapping`: the mode of each feature type.
    pub normalization_mapping: BTreeMap<FeatureType, NormMode>,
    /// The U-Net (input_dim = action dim, global_cond_dim = G).
    pub unet: ConditionalUnet1DConfig,
    /// The image encoder, when there are cameras.
    pub rgb_encoder: Option<RgbEncoderConfig>,
    /// One encoder per camera (`diffusion.rgb_encoder.{i}.*`) instead of a shared one.
    pub separate_rgb_encoder_per_camera: bool,
    /// The noise scheduler (`num_inference_steps` set).
    pub scheduler: SchedulerConfig,
}

/// `config.json` fields that do not change inference (training, hub and runtime settings).
pub(super) const IGNORED_FIELDS: &[&str] = &[
    "device",
    "use_amp",
    "use_peft",
    "push_to_hub",
    "repo_id",
    "private",
    "tags",
    "license",
    "pretrained_path",
    "drop_n_last_frames",
    "compile_model",
    "compile_mode",
    "do_mask_loss_for_padding",
    "optimizer_lr",
    "optimizer_betas",
    "optimizer_eps",
    "optimizer_weight_decay",
    "scheduler_name",
    "scheduler_warmup_steps",
    // Only chooses the backbone's initial weights; model.safetensors overrides them.
    "pretrained_backbone_weights",
];

/// The fields mapped onto the computation.
pub(super) const MAPPED_FIELDS: &[&str] = &[
    "type",
    "n_obs_steps",
    "horizon",
    "n_action_steps",
    "input_features",
    "output_features",
    "normalization_mapping",
    "vision_backbone",
    "resize_shape",
    "crop_ratio",
    "crop_shape",
    "crop_is_random",
    "use_group_norm",
    "spatial_softmax_num_keypoints",
    "use_separate_rgb_encoder_per_camera",
    "down_dims",
    "kernel_size",
    "n_groups",
    "diffusion_step_embed_dim",
    "use_film_scale_modulation",
    "noise_scheduler_type",
    "num_train_timesteps",
    "beta_schedule",
    "beta_start",
    "beta_end",
    "prediction_type",
    "clip_sample",
    "clip_sample_range",
    "num_inference_steps",
];

/// A JSON object's entries in document order (serde_json's `Map` sorts them, and the order of
/// `input_features` is the order of the cameras in the condition).
pub(crate) struct Ordered(pub(crate) Vec<(String, Value)>);

impl<'de> Deserialize<'de> for Ordered {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = Ordered;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("a JSON object")
            }
            fn visit_map<A: MapAccess<'de>>(self, mut m: A) -> Result<Ordered, A::Error> {
                let mut v = Vec::new();
                while let Some(e) = m.next_entry()? {
                    v.push(e);
                }
                Ok(Ordered(v))
            }
        }
        d.deserialize_map(V)
    }
}

#[derive(Deserialize)]
pub(super) struct FeatureOrder {
    #[serde(default)]
    input_features: Option<Ordered>,
    #[serde(default)]
    output_features: Option<Ordered>,
}

pub(super) fn parse_features(f: &Fields, field: &str, entries: Option<Ordered>) -> Result<Vec<Feature>, InteropError> {
    let Some(Ordered(entries)) = entries else { return Err(f.unsupported(field, "is missing")) };
    entries
        .into_iter()
        .map(|(key, v)| {
            let ty_s = v.get("type").and_then(Value::as_str).unwrap_or("");
            let ty = FeatureType::parse(ty_s)
                .ok_or_else(|| f.unsupported(&format!("{field}.{key}.type"), format!("{ty_s:?} is not one of STATE, VISUAL, ENV, ACTION")))?;
            let shape: Vec<i64> = v
                .get("shape")
                .and_then(|s| serde_json::from_value(s.clone()).ok())
                .filter(|s: &Vec<i64>| !s.is_empty() && s.iter().all(|&d| d > 0))
                .ok_or_else(|| f.unsupported(&format!("{field}.{key}.shape"), "must be a non-empty list of positive sizes"))?;
            Ok(Feature { key, ty, shape })
        })
        .collect()
}

impl LeRobotConfig {
    /// Reads `dir/config.json`.
    pub fn from_dir(dir: &Path) -> Result<Self, InteropError> {
        let path = dir.join(CONFIG_FILE);
        let text = crate::atomic::read_to_string(&path)?;
        Self::from_json(&text, &path)
    }

    /// Parses a serialized LeRobot `DiffusionConfig` (`path` only names it in errors).
    ///
    /// Mapped: `n_obs_steps`, `horizon`, `n_action_steps`, `input_features`, `output_features`,
    /// `normalization_mapping`, `crop_shape`, `crop_is_random`, `use_group_norm`,
    /// `spatial_softmax_num_keypoints`, `use_separate_rgb_encoder_per_camera`, `down_dims`,
    /// `kernel_size`, `n_groups`, `diffusion_step_embed_dim`, `use_film_scale_modulation`,
    /// `noise_scheduler_type`, `num_train_timesteps`, `beta_schedule`, `beta_start`, `beta_end`,
    /// `prediction_type`, `clip_sample`, `clip_sample_range`, `num_inference_steps`. Only one
    /// value is implemented for `type` ("diffusion"), `vision_backbone` ("resnet18"),
    /// `resize_shape` (null) and `crop_ratio` (1.0). Training, hub and runtime fields
    /// ([`IGNORED_FIELDS`]) are ignored; any other field is refused, since it may change the
    /// computation. Absent fields take LeRobot's defaults.
    pub fn from_json(text: &str, path: &Path) -> Result<Self, InteropError> {
        let format = |msg: String| InteropError::Format { path: path.to_path_buf(), msg };
        let value: Value = serde_json::from_str(text).map_err(|e| format(format!("not valid JSON: {e}")))?;
        let obj = value.as_object().ok_or_else(|| format("expected a JSON object".into()))?;
        let f = Fields::new(path, obj, "");
        if let Some(k) = obj.keys().find(|k| !MAPPED_FIELDS.contains(&k.as_str()) && !IGNORED_FIELDS.contains(&k.as_str())) {
            return Err(f.unsupported(k, "unknown field (not in lerobot 0.4's DiffusionConfig); it may change the computation"));
        }
        f.only("type", &["diffusion".into()])?;
        f.only("vision_backbone", &["resnet18".into()])?;
        f.only("resize_shape", &[Value::Null])?;
        if let Some(r) = obj.get("crop_ratio") {
            if r.as_f64() != Some(1.0) {
                return Err(f.unsupported("crop_ratio", format!("{r} is not supported (supported: 1.0)")));
            }
        }

        let order: FeatureOrder = serde_json::from_str(text).map_err(|e| format(format!("reading the features: {e}")))?;
        let input_features = parse_features(&f, "input_features", order.input_features)?;
        let outputs = parse_features(&f, "output_features", order.output_features)?;
        let action = match outputs.as_slice() {
            [a] if a.key == ACTION_KEY && a.ty == FeatureType::Action && a.shape.len() == 1 => a.clone(),
            _ => return Err(f.unsupported("output_features", "must hold exactly `action`, of type ACTION and shape (D,)")),
        };
        let one_of = |ty: FeatureType| input_features.iter().filter(move |x| x.ty == ty);
        let state: Vec<&Feature> = one_of(FeatureType::State).collect();
        if state.len() != 1 || state[0].key != STATE_KEY || state[0].shape.len() != 1 {
            return Err(f.unsupported("input_features", format!("must hold exactly one STATE feature, `{STATE_KEY}` of shape (D,)")));
        }
        let env: Vec<&Feature> = one_of(FeatureType::Env).collect();
        if env.len() > 1 || env.iter().any(|e| e.key != ENV_STATE_KEY || e.shape.len() != 1) {
            return Err(f.unsupported("input_features", format!("the ENV feature must be `{ENV_STATE_KEY}` of shape (D,)")));
        }
        let cameras: Vec<&Feature> = one_of(FeatureType::Visual).collect();
        if cameras.is_empty() && env.is_empty() {
            return Err(f.unsupported("input_features", "needs at least one VISUAL feature or the environment state (as LeRobot)"));
        }
        if let Some(c) = cameras.iter().find(|c| c.shape.len() != 3 || c.shape != cameras[0].shape) {
            return Err(f.unsupported(&format!("input_features.{}.shape", c.key), "every camera must have the same (C, H, W) shape"));
        }
        if let Some(a) = input_features.iter().find(|x| x.ty == FeatureType::Action) {
            return Err(f.unsupported(&format!("input_features.{}", a.key), "ACTION is not an input"));
        }

        let mut normalization_mapping = BTreeMap::from([
            (FeatureType::Visual, NormMode::MeanStd),
            (FeatureType::State, NormMode::MinMax),
            (FeatureType::Action, NormMode::MinMax),
        ]);
        if let Some(m) = obj.get("normalization_mapping") {
            let m = m.as_object().ok_or_else(|| f.unsupported("normalization_mapping", "must be an object"))?;
            for (k, v) in m {
                let field = format!("normalization_mapping.{k}");
                let ty = FeatureType::parse(k).ok_or_else(|| f.unsupported(&field, "unknown feature type"))?;
                let mode =
                    v.as_str().and_then(NormMode::parse).ok_or_else(|| f.unsupported(&field, format!("{v} is not MEAN_STD, MIN_MAX or IDENTITY")))?;
                normalization_mapping.insert(ty, mode);
            }
        }

        let n_obs_steps = f.positive("n_obs_steps", 2)?;
        let horizon = f.positive("horizon", 16)?;
        let n_action_steps = f.positive("n_action_steps", 8)?;
        if n_obs_steps - 1 + n_action_steps > horizon {
            return Err(f.unsupported(
                "n_action_steps",
                format!("n_obs_steps - 1 + n_action_steps = {} exceeds the horizon {horizon}", n_obs_steps - 1 + n_action_steps),
            ));
        }

        let rgb_encoder = match cameras.first() {
            None => None,
            Some(c) => {
                let crop: Option<[i64; 2]> = f.get("crop_shape", Some([84, 84]), "null or [height, width]")?;
                let cfg = RgbEncoderConfig {
                    image_shape: [c.shape[0], c.shape[1], c.shape[2]],
                    crop_shape: crop,
                    crop_is_random: f.get("crop_is_random", true, "a boolean")?,
                    norm: if f.get("use_group_norm", true, "a boolean")? { ResNetNorm::GroupNorm } else { ResNetNorm::BatchNorm },
                    spatial_softmax_num_keypoints: f.positive("spatial_softmax_num_keypoints", 32)?,
                };
                cfg.validate().map_err(|e| f.unsupported("crop_shape", e.to_string()))?;
                Some(cfg)
            }
        };
        let separate_rgb_encoder_per_camera = f.get("use_separate_rgb_encoder_per_camera", false, "a boolean")?;

        let per_step =
            state[0].shape[0] + cameras.len() as i64 * rgb_encoder.as_ref().map_or(0, |r| r.feature_dim()) + env.first().map_or(0, |e| e.shape[0]);
        let unet = ConditionalUnet1DConfig {
            input_dim: action.shape[0],
            local_cond_dim: None,
            global_cond_dim: Some(per_step * n_obs_steps),
            diffusion_step_embed_dim: f.positive("diffusion_step_embed_dim", 128)?,
            down_dims: f.get("down_dims", vec![512, 1024, 2048], "a list of integers")?,
            kernel_size: f.positive("kernel_size", 5)?,
            n_groups: f.positive("n_groups", 8)?,
            cond_predict_scale: f.get("use_film_scale_modulation", true, "a boolean")?,
            stop_time_cond: false,
            dropout: 0.0,
        };
        unet.validate().map_err(|e| f.unsupported("down_dims", e.to_string()))?;
        if horizon % unet.horizon_factor() != 0 {
            return Err(f.unsupported("horizon", format!("{horizon} is not divisible by the U-Net's downsampling factor {}", unet.horizon_factor())));
        }

        let sampler = match f.get::<String>("noise_scheduler_type", "DDPM".into(), "a string")?.as_str() {
            "DDPM" => SamplerKind::Ddpm,
            "DDIM" => SamplerKind::Ddim,
            other => return Err(f.unsupported("noise_scheduler_type", format!("{other:?} is not supported (supported: \"DDPM\", \"DDIM\")"))),
        };
        let num_train_timesteps = f.positive("num_train_timesteps", 100)? as usize;
        let num_inference_steps: Option<i64> = f.get("num_inference_steps", None, "null or an integer")?;
        let scheduler = SchedulerConfig {
            num_train_timesteps,
            beta_schedule: f.get("beta_schedule", BetaSchedule::SquaredcosCapV2, "\"squaredcos_cap_v2\" or \"linear\"")?,
            beta_start: f.get("beta_start", 1e-4, "a number")?,
            beta_end: f.get("beta_end", 0.02, "a number")?,
            prediction_type: f.get("prediction_type", PredictionType::Epsilon, "\"epsilon\" or \"sample\"")?,
            clip_sample: f.get("clip_sample", true, "a boolean")?,
            clip_sample_range: f.get("clip_sample_range", 1.0, "a number")?,
            // diffusers' defaults, which LeRobot does not override.
            set_alpha_to_one: true,
            steps_offset: 0,
            sampler,
            num_inference_steps: Some(match num_inference_steps {
                None => num_train_timesteps,
                Some(n) if n > 0 => n as usize,
                Some(n) => return Err(f.unsupported("num_inference_steps", format!("must be positive, got {n}"))),
            }),
            eta: 0.0,
        };
        Scheduler::new(&scheduler).map_err(|e| f.unsupported("noise scheduler fields", e.to_string()))?;

        Ok(Self {
            n_obs_steps,
            horizon,
            n_action_steps,
            input_features,
            action,
            normalization_mapping,
            unet,
            rgb_encoder,
            separate_rgb_encoder_per_camera,
            scheduler,
        })
    }

    /// The camera features, in condition order.
    pub fn cameras(&self) -> impl Iterator<Item = &Feature> {
        self.input_features.iter().filter(|x| x.ty == FeatureType::Visual)
    }

    /// The state feature (always present).
    pub fn state(&self) -> Option<&Feature> {
        self.input_features.iter().find(|x| x.ty == FeatureType::State)
    }

    /// The environment-state feature, if any.
    pub fn env_state(&self) -> Option<&Feature> {
        self.input_features.iter().find(|x| x.ty == FeatureType::Env)
    }

    /// The default number of denoising steps.
    pub fn num_inference_steps(&self) -> usize {
        self.scheduler.default_inference_steps()
    }
}
