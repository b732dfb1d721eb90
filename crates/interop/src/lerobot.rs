//! LeRobot diffusion-policy checkpoints (`pretrained_model/`, lerobot 0.4.x; docs/INTEROP.md),
//! run with exactly LeRobot's numerics on our networks.
//!
//! A LeRobot `DiffusionPolicy` (Chi et al., RSS 2023, as ported by LeRobot) computes one action
//! chunk from an observation window of n_obs_steps = To steps:
//! 1. normalize every input feature (preprocessor): MIN_MAX x̂ = 2(x − min)/d − 1 with
//!    d = max − min, or eps where max = min; MEAN_STD x̂ = (x − mean)/(std + eps); IDENTITY x̂ = x;
//! 2. encode the images of all steps and cameras through `diffusion.rgb_encoder` (one batched
//!    call, or one per camera with `use_separate_rgb_encoder_per_camera`), each to 2K features;
//! 3. global condition, per step [state ‖ camera₀ ‖ camera₁ ‖ … ‖ env_state] (cameras in
//!    `input_features` order), flattened over the To steps: G = To·(D_s + N_cam·2K + D_env);
//! 4. sample x₀ from x_T (given, or N(0, I)) with the DDPM or DDIM scheduler over
//!    `num_inference_steps`, the network `diffusion.unet` predicting ε or x₀;
//! 5. keep steps [To − 1, To − 1 + n_action_steps) and unnormalize (postprocessor): MIN_MAX
//!    x = (x̂ + 1)/2·d + min, MEAN_STD x = x̂·std + mean.
//!
//! Two layouts of the normalization statistics are read:
//! - current: `policy_preprocessor.json` / `policy_postprocessor.json` name their
//!   `normalizer_processor` / `unnormalizer_processor` steps' `state_file`
//!   (`policy_preprocessor_step_3_normalizer_processor.safetensors`, keys `observation.state.min`,
//!   …) and `eps`;
//! - older (before LeRobot PR #1452): buffers inside model.safetensors,
//!   `normalize_inputs.buffer_observation_state.min`, `unnormalize_outputs.buffer_action.max`, …,
//!   applied as MIN_MAX x̂ = ((x − min)/(max − min + 1e-8))·2 − 1, MEAN_STD
//!   x̂ = (x − mean)/(std + 1e-8), and unnormalized without eps.
//!
//! LeRobot's U-Net is diffusion_policy's `ConditionalUnet1D` with other key names, mapped here
//! ([`unet_key_from_lerobot`]): a residual block's `conv1`/`conv2` are our `blocks.0`/`blocks.1`,
//! and its down/up samplers are bare convolutions (`down_modules.i.2.weight`) where ours wrap
//! them (`down_modules.i.2.conv.weight`). The step encoder (`diffusion_step_encoder.{1,3}`),
//! `cond_encoder.1`, `residual_conv` and `final_conv` have the same names. The encoder's keys
//! are LeRobot's own.
//!
//! Every `config.json` field that changes the computation is mapped, and values this port does
//! not implement are refused with an error naming the field (see [`LeRobotConfig::from_json`]).
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::de::{MapAccess, Visitor};
use serde::{Deserialize, Deserializer};
use serde_json::Value;
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

use super::json_fields::Fields;
use super::{sample_chunk, InteropError};
use crate::diffusion::{BetaSchedule, NoiseSource, PredictionType, SamplerKind, Scheduler, SchedulerConfig};
use crate::nn::{load_into, read_safetensors, ConditionalUnet1D, ConditionalUnet1DConfig, ResNetNorm, RgbEncoder, RgbEncoderConfig, StateDictError};

/// The weights file of a `pretrained_model/` directory.
pub const MODEL_FILE: &str = "model.safetensors";
/// The config file of a `pretrained_model/` directory.
pub const CONFIG_FILE: &str = "config.json";
/// The input key LeRobot requires: the robot state.
pub const STATE_KEY: &str = "observation.state";
/// The environment-state input key.
pub const ENV_STATE_KEY: &str = "observation.environment_state";
/// The output key.
pub const ACTION_KEY: &str = "action";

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
    fn parse(s: &str) -> Option<Self> {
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
    fn parse(s: &str) -> Option<Self> {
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
const IGNORED_FIELDS: &[&str] = &[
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
const MAPPED_FIELDS: &[&str] = &[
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
struct FeatureOrder {
    #[serde(default)]
    input_features: Option<Ordered>,
    #[serde(default)]
    output_features: Option<Ordered>,
}

fn parse_features(f: &Fields, field: &str, entries: Option<Ordered>) -> Result<Vec<Feature>, InteropError> {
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
        let text = std::fs::read_to_string(&path).map_err(|source| InteropError::Io { op: "reading", path: path.clone(), source })?;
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

/// LeRobot U-Net key (after `diffusion.unet.`) → ours: `conv1`/`conv2` → `blocks.0`/`blocks.1`,
/// `{down,up}_modules.i.2.{weight,bias}` → `….2.conv.{weight,bias}`.
pub fn unet_key_from_lerobot(key: &str) -> String {
    let segs: Vec<&str> = key.split('.').collect();
    match segs.as_slice() {
        [m @ ("down_modules" | "up_modules"), i, "2", wb @ ("weight" | "bias")] => format!("{m}.{i}.2.conv.{wb}"),
        _ => segs
            .iter()
            .map(|s| match *s {
                "conv1" => "blocks.0",
                "conv2" => "blocks.1",
                s => s,
            })
            .collect::<Vec<_>>()
            .join("."),
    }
}

/// The inverse of [`unet_key_from_lerobot`].
pub fn unet_key_to_lerobot(key: &str) -> String {
    let segs: Vec<&str> = key.split('.').collect();
    if let [m @ ("down_modules" | "up_modules"), i, "2", "conv", wb] = segs.as_slice() {
        return format!("{m}.{i}.2.{wb}");
    }
    let mut out = Vec::with_capacity(segs.len());
    let mut i = 0;
    while i < segs.len() {
        match (segs[i], segs.get(i + 1)) {
            ("blocks", Some(&"0")) => out.push("conv1"),
            ("blocks", Some(&"1")) => out.push("conv2"),
            (s, _) => {
                out.push(s);
                i += 1;
                continue;
            }
        }
        i += 2;
    }
    out.join(".")
}

const UNET_PREFIX: &str = "diffusion.unet.";

fn key_from_lerobot(key: &str) -> String {
    match key.strip_prefix(UNET_PREFIX) {
        Some(rest) => format!("{UNET_PREFIX}{}", unet_key_from_lerobot(rest)),
        None => key.to_string(),
    }
}

fn key_to_lerobot(key: &str) -> String {
    match key.strip_prefix(UNET_PREFIX) {
        Some(rest) => format!("{UNET_PREFIX}{}", unet_key_to_lerobot(rest)),
        None => key.to_string(),
    }
}

/// One feature's statistics and mode.
#[derive(Debug)]
struct FeatureNorm {
    mode: NormMode,
    stats: BTreeMap<&'static str, Tensor>,
}

/// How eps enters the formulas.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum EpsRule {
    /// lerobot ≥ 0.4 processors: MIN_MAX d = max − min, replaced by eps where it is 0 (both
    /// ways); MEAN_STD divides by std + eps.
    Processor(f64),
    /// The older `Normalize`/`Unnormalize` modules: + 1e-8 on both denominators when
    /// normalizing, no eps when unnormalizing.
    Legacy,
}

/// LeRobot's normalizer (or unnormalizer) for a set of features.
#[derive(Debug)]
pub struct LeRobotNormalizer {
    features: BTreeMap<String, FeatureNorm>,
    rule: EpsRule,
}

impl LeRobotNormalizer {
    /// A normalizer for `features` (key → mode) from flat `{key}.{stat}` tensors; each feature
    /// that is not IDENTITY needs its statistics (`mean`/`std` or `min`/`max`).
    pub fn new(features: &[(String, NormMode)], stats: &BTreeMap<String, Tensor>, rule: EpsRule, path: &Path) -> Result<Self, InteropError> {
        let mut out = BTreeMap::new();
        for (key, mode) in features {
            let names: &[&'static str] = match mode {
                NormMode::MeanStd => &["mean", "std"],
                NormMode::MinMax => &["min", "max"],
                NormMode::Identity => &[],
            };
            let mut s = BTreeMap::new();
            for &n in names {
                let full = format!("{key}.{n}");
                let t = stats
                    .get(&full)
                    .ok_or_else(|| InteropError::Format { path: path.to_path_buf(), msg: format!("missing normalization statistic `{full}`") })?;
                let t = t.f_to_kind(Kind::Float)?;
                if !bool::try_from(t.f_isfinite()?.f_all()?)? {
                    return Err(InteropError::Format {
                        path: path.to_path_buf(),
                        msg: format!("normalization statistic `{full}` is not finite (was the policy saved without dataset stats?)"),
                    });
                }
                s.insert(n, t);
            }
            out.insert(key.clone(), FeatureNorm { mode: *mode, stats: s });
        }
        Ok(Self { features: out, rule })
    }

    /// The features this normalizer handles.
    pub fn keys(&self) -> impl Iterator<Item = &str> {
        self.features.keys().map(String::as_str)
    }

    fn get(&self, key: &str) -> Result<&FeatureNorm, InteropError> {
        self.features.get(key).ok_or_else(|| InteropError::Input { key: key.to_string(), msg: "no normalization statistics for this feature".into() })
    }

    fn stat(f: &FeatureNorm, name: &str, device: Device) -> Result<Tensor, InteropError> {
        let t = f.stats.get(name).ok_or_else(|| InteropError::Input { key: name.into(), msg: "missing statistic".into() })?;
        Ok(t.f_to_device(device)?)
    }

    fn min_max_denominator(&self, f: &FeatureNorm, device: Device, normalizing: bool) -> Result<(Tensor, Tensor), InteropError> {
        let (min, max) = (Self::stat(f, "min", device)?, Self::stat(f, "max", device)?);
        let range = max.f_sub(&min)?;
        let d = match self.rule {
            EpsRule::Processor(eps) => range.f_where_scalarother(&range.f_ne(0.0)?, eps)?,
            EpsRule::Legacy if normalizing => range.f_add_scalar(1e-8)?,
            EpsRule::Legacy => range,
        };
        Ok((min, d))
    }

    /// Normalizes feature `key`; the statistics broadcast over the leading axes.
    ///
    /// # Shapes
    /// (…, *feature shape) → the same.
    pub fn normalize(&self, key: &str, x: &Tensor) -> Result<Tensor, InteropError> {
        let f = self.get(key)?;
        let dev = x.device();
        Ok(match f.mode {
            NormMode::Identity => x.shallow_clone(),
            NormMode::MinMax => {
                let (min, d) = self.min_max_denominator(f, dev, true)?;
                match self.rule {
                    EpsRule::Processor(_) => x.f_sub(&min)?.f_mul_scalar(2.0)?.f_div(&d)?.f_sub_scalar(1.0)?,
                    EpsRule::Legacy => x.f_sub(&min)?.f_div(&d)?.f_mul_scalar(2.0)?.f_sub_scalar(1.0)?,
                }
            }
            NormMode::MeanStd => {
                let eps = match self.rule {
                    EpsRule::Processor(e) => e,
                    EpsRule::Legacy => 1e-8,
                };
                x.f_sub(&Self::stat(f, "mean", dev)?)?.f_div(&Self::stat(f, "std", dev)?.f_add_scalar(eps)?)?
            }
        })
    }

    /// The inverse map, for the policy's outputs.
    ///
    /// # Shapes
    /// (…, *feature shape) → the same.
    pub fn unnormalize(&self, key: &str, x: &Tensor) -> Result<Tensor, InteropError> {
        let f = self.get(key)?;
        let dev = x.device();
        Ok(match f.mode {
            NormMode::Identity => x.shallow_clone(),
            NormMode::MinMax => {
                let (min, d) = self.min_max_denominator(f, dev, false)?;
                x.f_add_scalar(1.0)?.f_div_scalar(2.0)?.f_mul(&d)?.f_add(&min)?
            }
            NormMode::MeanStd => x.f_mul(&Self::stat(f, "std", dev)?)?.f_add(&Self::stat(f, "mean", dev)?)?,
        })
    }
}

/// A processor pipeline's step of the given registry name: its `config` and stats file.
struct ProcessorStep {
    eps: f64,
    norm_map: Option<BTreeMap<FeatureType, NormMode>>,
    /// The feature keys the step handles (`config.features`); others pass through unchanged.
    features: Option<Vec<String>>,
    state_file: PathBuf,
    rename_map: BTreeMap<String, String>,
}

/// Reads `dir/{pipeline}.json` and its step `registry` (`normalizer_processor` or
/// `unnormalizer_processor`). Without the JSON, looks for `{pipeline}_step_*_{registry}.safetensors`.
fn read_processor(dir: &Path, pipeline: &str, registry: &str) -> Result<Option<ProcessorStep>, InteropError> {
    let json_path = dir.join(format!("{pipeline}.json"));
    let format = |msg: String| InteropError::Format { path: json_path.clone(), msg };
    if !json_path.exists() {
        let suffix = format!("_{registry}.safetensors");
        let prefix = format!("{pipeline}_step_");
        let found = std::fs::read_dir(dir)
            .map_err(|source| InteropError::Io { op: "listing", path: dir.to_path_buf(), source })?
            .filter_map(|e| e.ok().map(|e| e.file_name().to_string_lossy().into_owned()))
            .find(|n| n.starts_with(&prefix) && n.ends_with(&suffix));
        return Ok(found.map(|n| ProcessorStep { eps: 1e-8, norm_map: None, features: None, state_file: dir.join(n), rename_map: BTreeMap::new() }));
    }
    let text = std::fs::read_to_string(&json_path).map_err(|source| InteropError::Io { op: "reading", path: json_path.clone(), source })?;
    let v: Value = serde_json::from_str(&text).map_err(|e| format(format!("not valid JSON: {e}")))?;
    let steps = v.get("steps").and_then(Value::as_array).ok_or_else(|| format("no `steps` list".into()))?;
    let mut rename_map = BTreeMap::new();
    let mut found = None;
    for (i, step) in steps.iter().enumerate() {
        let name = step.get("registry_name").and_then(Value::as_str).unwrap_or("");
        let cfg = step.get("config").cloned().unwrap_or(Value::Null);
        match name {
            "to_batch_processor" | "device_processor" => {}
            "rename_observations_processor" => {
                rename_map = serde_json::from_value(cfg.get("rename_map").cloned().unwrap_or(Value::Null)).unwrap_or_default();
            }
            n if n == registry => {
                let unsupported = |field: &str, reason: String| InteropError::Unsupported {
                    path: json_path.clone(),
                    field: format!("steps[{i}].config.{field}"),
                    reason,
                };
                if let Some(k) = cfg
                    .as_object()
                    .into_iter()
                    .flatten()
                    .map(|(k, _)| k)
                    .find(|k| !["eps", "features", "norm_map", "normalize_observation_keys"].contains(&k.as_str()))
                {
                    return Err(unsupported(k, "unknown normalizer setting".into()));
                }
                if cfg.get("normalize_observation_keys").is_some_and(|v| !v.is_null()) {
                    return Err(unsupported("normalize_observation_keys", "only null (normalize every observation feature) is supported".into()));
                }
                let eps = cfg.get("eps").and_then(Value::as_f64).unwrap_or(1e-8);
                let features = cfg.get("features").and_then(Value::as_object).map(|m| m.keys().cloned().collect());
                let norm_map = match cfg.get("norm_map").and_then(Value::as_object) {
                    None => None,
                    Some(m) => Some(
                        m.iter()
                            .map(|(k, v)| match (FeatureType::parse(k), v.as_str().and_then(NormMode::parse)) {
                                (Some(t), Some(m)) => Ok((t, m)),
                                _ => Err(unsupported(&format!("norm_map.{k}"), format!("{v} is not supported"))),
                            })
                            .collect::<Result<BTreeMap<_, _>, _>>()?,
                    ),
                };
                let file =
                    step.get("state_file").and_then(Value::as_str).ok_or_else(|| format(format!("step {i} ({registry}) has no state_file")))?;
                found = Some(ProcessorStep { eps, norm_map, features, state_file: dir.join(file), rename_map: BTreeMap::new() });
            }
            other => {
                return Err(InteropError::Unsupported {
                    path: json_path.clone(),
                    field: format!("steps[{i}].registry_name"),
                    reason: format!("processor step {other:?} is not supported"),
                })
            }
        }
    }
    if let Some(s) = found.as_mut() {
        s.rename_map = rename_map;
    }
    Ok(found)
}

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
}

/// The statistics buffers of the older layout, taken out of the weights: `(module, key) → tensor`
/// with module one of `normalize_inputs`, `normalize_targets`, `unnormalize_outputs`.
fn take_legacy_buffers(weights: &mut BTreeMap<String, Tensor>) -> BTreeMap<String, BTreeMap<String, Tensor>> {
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
        Ok(Self { config, vs, unet, rgb_encoders, scheduler, normalizer, unnormalizer, rename_map })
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
            out.insert(feat.key.clone(), self.normalizer.normalize(&feat.key, &x.f_to_device(self.device())?)?);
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
        tch::no_grad(|| {
            let normalized = self.normalize_inputs(obs)?;
            let cond = self.global_cond(&normalized)?;
            let x0 = self.sample_normalized(&cond, noise, num_inference_steps.unwrap_or(self.config.num_inference_steps()), step_noise)?;
            self.unnormalizer.unnormalize(ACTION_KEY, &x0)
        })
    }
}

/// Rewrites a load mismatch in LeRobot's key names.
fn in_lerobot_names(e: StateDictError) -> StateDictError {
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unet_keys_round_trip() {
        for (theirs, ours) in [
            ("down_modules.0.0.conv1.block.0.weight", "down_modules.0.0.blocks.0.block.0.weight"),
            ("up_modules.1.1.conv2.block.1.bias", "up_modules.1.1.blocks.1.block.1.bias"),
            ("mid_modules.0.conv1.block.0.weight", "mid_modules.0.blocks.0.block.0.weight"),
            ("down_modules.1.2.weight", "down_modules.1.2.conv.weight"),
            ("up_modules.0.2.bias", "up_modules.0.2.conv.bias"),
            ("down_modules.0.0.cond_encoder.1.weight", "down_modules.0.0.cond_encoder.1.weight"),
            ("final_conv.0.block.0.weight", "final_conv.0.block.0.weight"),
            ("diffusion_step_encoder.3.bias", "diffusion_step_encoder.3.bias"),
        ] {
            assert_eq!(unet_key_from_lerobot(theirs), ours);
            assert_eq!(unet_key_to_lerobot(ours), theirs);
        }
    }
}
