//! diffusion_policy's hybrid image policy (`DiffusionUnetHybridImagePolicy`, Chi et al.,
//! RSS 2023; docs/INTEROP.md), the policy of the published image Push-T runs, mapped onto our
//! own visuomotor [`Policy`] so that it runs with exactly the reference's numerics.
//!
//! Per call, with observation keys in `shape_meta.obs` order:
//! 1. each key is normalized by its own `normalizer.params_dict.<key>` (images by
//!    diffusion_policy's image range normalizer, x ↦ 2x − 1, which is ours);
//! 2. each camera goes through its own robomimic VisualCore (ResNet-18 → SpatialSoftmax →
//!    Linear, then the encoder's ReLU; centre crop at evaluation with `eval_fixed_crop`), which
//!    [`rgb_encoder_from_dp_hybrid`] maps onto our [`RgbEncoder`](crate::nn::RgbEncoder);
//! 3. per step the features are concatenated in `shape_meta.obs` order (Push-T:
//!    [image 64 ‖ agent_pos 2]), then flattened over the To steps: our `images_first` layout
//!    when the cameras come before the low-dim keys, the default one when after;
//! 4. the U-Net `model.*` (diffusion_policy's ConditionalUnet1D, our key names) samples the
//!    (B, horizon, Da) chunk from x_T with the cfg's scheduler; steps [To − 1, To − 1 +
//!    n_action_steps) are returned, unnormalized.
//!
//! The low-dim keys become our observation vector `obs`, concatenated in `shape_meta` order with
//! their normalizers joined; the cameras keep their diffusion_policy names.
use std::path::Path;

use serde::Deserialize;
use serde_json::Value;
use tch::{Device, Kind, Tensor};

use super::diffusion_policy::{rgb_encoder_from_dp_hybrid, scheduler_from_cfg};
use super::lerobot::Ordered;
use super::json_fields::Fields;
use super::InteropError;
use crate::policy::config::{NoiseNetKind, PolicyConfig, PolicyKind};
use crate::data::normalizer::{FieldNormalizer, InputStats, LinearNormalizer};
use crate::nn::{load_into, read_safetensors, ConditionalUnet1DConfig, ResNetNorm, RgbEncoderConfig};
use crate::policy::diffusion::unet_config_for;
use crate::policy::image_obs::ImageObsConfig;
use crate::policy::Policy;

/// The policy target this module reads.
pub const HYBRID_TARGET: &str = "DiffusionUnetHybridImagePolicy";

/// The `policy` keys of a `DiffusionUnetHybridImagePolicy` cfg (its `__init__` arguments).
const POLICY_KEYS: &[&str] = &[
    "_target_",
    "shape_meta",
    "noise_scheduler",
    "horizon",
    "n_action_steps",
    "n_obs_steps",
    "num_inference_steps",
    "obs_as_global_cond",
    "crop_shape",
    "diffusion_step_embed_dim",
    "down_dims",
    "kernel_size",
    "n_groups",
    "cond_predict_scale",
    "obs_encoder_group_norm",
    "eval_fixed_crop",
];

/// What a hybrid policy's cfg fixes, mapped.
#[derive(Debug, Clone)]
pub struct DpHybridConfig {
    /// Our policy config (a visuomotor U-Net diffusion policy).
    pub policy: PolicyConfig,
    /// The low-dim keys and their widths, in `shape_meta.obs` order: our `obs` vector.
    pub low_dim: Vec<(String, i64)>,
    /// Which state dict the converter took (`ema_model` or `model`).
    pub state_dict: String,
}

impl DpHybridConfig {
    /// Maps a converted cfg (`config.json`, given as its text to keep `shape_meta`'s key order);
    /// `path` names it in errors.
    pub fn from_json(text: &str, path: &Path) -> Result<Self, InteropError> {
        let unsupported = |field: &str, reason: String| InteropError::Unsupported { path: path.to_path_buf(), field: field.to_string(), reason };
        let format = |msg: String| InteropError::Format { path: path.to_path_buf(), msg };
        let cfg: Value = serde_json::from_str(text).map_err(|e| format(format!("not valid JSON: {e}")))?;
        let policy = cfg.get("policy").and_then(Value::as_object).ok_or_else(|| unsupported("policy", "is missing".into()))?;
        let target = policy.get("_target_").and_then(Value::as_str).unwrap_or("");
        if !target.ends_with(HYBRID_TARGET) {
            return Err(unsupported("policy._target_", format!("{target:?} is not supported here (supported: {HYBRID_TARGET})")));
        }
        let f = Fields::new(path, policy, "policy.");
        check_policy_flags(&f)?;
        let meta = ShapeMeta::parse(text, path)?;
        let image = image_config(&f, &meta)?;
        let unet = unet_config(&f, meta.action_dim)?;
        let (horizon, n_obs_steps, n_action_steps) = windows(&f, &unet)?;
        let mut policy = PolicyConfig {
            kind: PolicyKind::Diffusion,
            horizon,
            n_obs_steps,
            n_action_steps,
            network: NoiseNetKind::Unet,
            unet,
            transformer: None,
            scheduler: scheduler_from_cfg(policy, path)?,
            lstm_gmm: None,
            ibc: None,
            edm: None,
            consistency: None,
            image: Some(image),
            point_cloud: None,
            prefix_conditioning: None,
        };
        let obs_dim = meta.low_dim.iter().map(|(_, d)| *d as usize).sum();
        policy.unet = unet_config_for(&policy, obs_dim, meta.action_dim as usize);
        let state_dict = cfg.pointer("/_converted/state_dict").and_then(Value::as_str).unwrap_or("unknown").to_string();
        Ok(Self { policy, low_dim: meta.low_dim, state_dict })
    }
}

/// Refuses unknown policy arguments and the settings this port does not implement.
fn check_policy_flags(f: &Fields) -> Result<(), InteropError> {
    if let Some(k) = f.keys().find(|k| !POLICY_KEYS.contains(&k.as_str())) {
        return Err(f.unsupported(k, "unknown policy argument (it would reach the scheduler's step)"));
    }
    let flag = |k: &str, default: bool| f.get(k, default, "a boolean");
    if !flag("obs_as_global_cond", true)? {
        return Err(f.unsupported("obs_as_global_cond", "only global conditioning is supported (inpainting is not)"));
    }
    if !flag("eval_fixed_crop", false)? {
        return Err(f.unsupported(
            "eval_fixed_crop",
            "false: robomimic's crop randomizer then crops at random at evaluation too, which no other implementation reproduces; \
             only eval_fixed_crop = true (a centre crop, as the published configs) is supported"
        ));
    }
    Ok(())
}

/// `policy.shape_meta`, in document order: the cameras (same shape each), the low-dim keys and
/// which come first in the condition.
struct ShapeMeta {
    cameras: Vec<(String, [i64; 3])>,
    low_dim: Vec<(String, i64)>,
    images_first: bool,
    action_dim: i64,
}

impl ShapeMeta {
    fn parse(text: &str, path: &Path) -> Result<Self, InteropError> {
        let unsupported = |field: &str, reason: String| InteropError::Unsupported { path: path.to_path_buf(), field: field.to_string(), reason };
        #[derive(Deserialize)]
        struct Doc {
            policy: PolicyDoc,
        }
        #[derive(Deserialize)]
        struct PolicyDoc {
            shape_meta: ShapeMetaDoc,
        }
        #[derive(Deserialize)]
        struct ShapeMetaDoc {
            obs: Ordered,
            action: Value,
        }
        let doc: Doc = serde_json::from_str(text).map_err(|e| unsupported("policy.shape_meta", format!("expected {{obs: {{…}}, action: {{shape}}}}: {e}")))?;
        let shape_of = |field: &str, v: &Value| -> Result<Vec<i64>, InteropError> {
            v.get("shape")
                .and_then(Value::as_array)
                .and_then(|a| a.iter().map(Value::as_i64).collect::<Option<Vec<i64>>>())
                .filter(|s| !s.is_empty() && s.iter().all(|d| *d > 0))
                .ok_or_else(|| unsupported(field, "needs a `shape` of positive integers".into()))
        };
        let action = shape_of("policy.shape_meta.action", &doc.policy.shape_meta.action)?;
        let [action_dim] = action[..] else { return Err(unsupported("policy.shape_meta.action.shape", format!("must be (Da,), got {action:?}"))) };
        let (mut cameras, mut low_dim, mut kinds) = (Vec::new(), Vec::new(), Vec::new());
        for (key, meta) in &doc.policy.shape_meta.obs.0 {
            let field = format!("policy.shape_meta.obs.{key}");
            let shape = shape_of(&field, meta)?;
            match meta.get("type").and_then(Value::as_str).unwrap_or("low_dim") {
                "rgb" => {
                    let [c, h, w] = shape[..] else { return Err(unsupported(&format!("{field}.shape"), format!("an rgb key must be (C, H, W), got {shape:?}"))) };
                    cameras.push((key.clone(), [c, h, w]));
                    kinds.push(true);
                }
                "low_dim" => {
                    let [d] = shape[..] else { return Err(unsupported(&format!("{field}.shape"), format!("a low_dim key must be (D,), got {shape:?}"))) };
                    low_dim.push((key.clone(), d));
                    kinds.push(false);
                }
                other => return Err(unsupported(&format!("{field}.type"), format!("{other:?} is not supported (supported: rgb, low_dim)"))),
            }
        }
        let Some(&(_, image_shape)) = cameras.first() else {
            return Err(unsupported("policy.shape_meta.obs", "has no rgb key (a low-dim policy is DiffusionUnetLowdimPolicy)".into()));
        };
        if let Some((k, s)) = cameras.iter().find(|(_, s)| *s != image_shape) {
            return Err(unsupported(&format!("policy.shape_meta.obs.{k}.shape"), format!("every camera must have the shape {image_shape:?}, got {s:?}")));
        }
        // Cameras and low-dim keys must each be contiguous: [cameras ‖ low-dim] or [low-dim ‖ cameras].
        let switches = kinds.windows(2).filter(|w| w[0] != w[1]).count();
        if switches > 1 {
            return Err(unsupported(
                "policy.shape_meta.obs",
                "interleaves rgb and low_dim keys; supported: all rgb keys before the low-dim ones, or after".into(),
            ));
        }
        let images_first = kinds.first().copied().unwrap_or(true);
        Ok(Self { cameras, low_dim, images_first, action_dim })
    }
}

/// The cameras' encoder, with the constructor's defaults where the cfg leaves an argument out
/// (crop_shape (76, 76); robomimic's 32 spatial-softmax keypoints, checked against the weights).
fn image_config(f: &Fields, meta: &ShapeMeta) -> Result<ImageObsConfig, InteropError> {
    let crop_shape: Option<[i64; 2]> = f.get("crop_shape", Some([76, 76]), "null or [height, width]")?;
    let encoder = RgbEncoderConfig {
        image_shape: meta.cameras[0].1,
        crop_shape,
        crop_is_random: true,
        norm: if f.get("obs_encoder_group_norm", false, "a boolean")? { ResNetNorm::GroupNorm } else { ResNetNorm::BatchNorm },
        spatial_softmax_num_keypoints: 32,
    };
    encoder.validate().map_err(|e| f.unsupported("crop_shape", e.to_string()))?;
    Ok(ImageObsConfig {
        cameras: meta.cameras.iter().map(|(k, _)| k.clone()).collect(),
        encoder,
        separate_encoder_per_camera: meta.cameras.len() > 1,
        images_first: meta.images_first,
        color_jitter: None,
        pretrained_backbone: String::new(),
    })
}

/// The U-Net, with the constructor's defaults (dsed 256, down_dims (256, 512, 1024), kernel 5,
/// 8 groups, FiLM scale on); its global condition width is filled in from the windows later.
fn unet_config(f: &Fields, action_dim: i64) -> Result<ConditionalUnet1DConfig, InteropError> {
    let down_dims: Vec<i64> = f.get("down_dims", vec![256, 512, 1024], "a list of integers")?;
    let unet = ConditionalUnet1DConfig {
        input_dim: action_dim,
        local_cond_dim: None,
        global_cond_dim: None,
        diffusion_step_embed_dim: f.positive("diffusion_step_embed_dim", 256)?,
        down_dims,
        kernel_size: f.positive("kernel_size", 5)?,
        n_groups: f.positive("n_groups", 8)?,
        cond_predict_scale: f.get("cond_predict_scale", true, "a boolean")?,
        stop_time_cond: false,
        dropout: 0.0,
    };
    unet.validate().map_err(|e| f.unsupported("down_dims", e.to_string()))?;
    Ok(unet)
}

/// (horizon, n_obs_steps, n_action_steps), checked against each other and the U-Net's
/// downsampling.
fn windows(f: &Fields, unet: &ConditionalUnet1DConfig) -> Result<(usize, usize, usize), InteropError> {
    let n_obs_steps = f.required_positive("n_obs_steps")?;
    let horizon = f.required_positive("horizon")?;
    let n_action_steps = f.required_positive("n_action_steps")?;
    if n_obs_steps - 1 + n_action_steps > horizon {
        return Err(f.unsupported("n_action_steps", format!("the chunk [{}, {}) exceeds the horizon {horizon}", n_obs_steps - 1, n_obs_steps - 1 + n_action_steps)));
    }
    if horizon % unet.horizon_factor() != 0 {
        return Err(f.unsupported("horizon", format!("{horizon} is not divisible by the U-Net's downsampling factor {}", unet.horizon_factor())));
    }
    Ok((horizon as usize, n_obs_steps as usize, n_action_steps as usize))
}

/// Whether a converted cfg is a hybrid image policy's.
pub fn is_hybrid_cfg(cfg: &Value) -> bool {
    cfg.pointer("/policy/_target_").and_then(Value::as_str).is_some_and(|t| t.ends_with(HYBRID_TARGET))
}

/// A diffusion_policy hybrid image policy, loaded from a converted checkpoint onto our [`Policy`].
pub struct DpHybridPolicy {
    /// The mapped cfg.
    pub config: DpHybridConfig,
    /// Our policy: inputs `obs` (the low-dim keys, concatenated) and one window per camera.
    pub policy: Policy,
}

impl DpHybridPolicy {
    /// Loads `dir/{config.json, model.safetensors}` as written by the converter.
    ///
    /// # Errors
    /// An unsupported cfg value (naming the field), weights that do not match (in
    /// diffusion_policy's names), an image normalizer other than the range one, or I/O errors.
    pub fn load_converted(dir: &Path, device: Device) -> Result<Self, InteropError> {
        let cfg_path = dir.join("config.json");
        let text = crate::atomic::read_to_string(&cfg_path)?;
        let config = DpHybridConfig::from_json(&text, &cfg_path)?;
        let model_path = dir.join("model.safetensors");
        let weights = read_safetensors(&model_path)?;
        let format = |msg: String| InteropError::Format { path: model_path.clone(), msg };
        let image = config.policy.image.clone().ok_or_else(|| format("no cameras".into()))?;

        // Our parameters: the U-Net as it is, each camera's VisualCore renamed.
        let mut mapped: std::collections::BTreeMap<String, Tensor> =
            weights.iter().filter(|(k, _)| k.starts_with("model.")).map(|(k, t)| (k.clone(), t.shallow_clone())).collect();
        for (i, cam) in image.cameras.iter().enumerate() {
            let root = if image.separate_encoder_per_camera { format!("obs_encoder.rgb_encoder.{i}.") } else { "obs_encoder.rgb_encoder.".to_string() };
            for (k, t) in rgb_encoder_from_dp_hybrid(&weights, cam)? {
                mapped.insert(format!("{root}{k}"), t);
            }
        }
        if let Some(k) = weights.keys().find(|k| {
            !(k.starts_with("model.") || k.starts_with("normalizer.") || k.starts_with("mask_generator.") || image.cameras.iter().any(|c| k.starts_with(&format!("obs_encoder.obs_nets.{c}."))))
        }) {
            return Err(format(format!("unexpected weight `{k}` (not the U-Net, a camera's encoder or the normalizer)")));
        }
        // The keypoint count is the SpatialSoftmax conv's width (Policy::new sizes the condition).
        let mut policy_cfg = config.policy.clone();
        if let (Some(img), Some(w)) = (policy_cfg.image.as_mut(), mapped.iter().find(|(k, _)| k.ends_with("pool.nets.weight")).map(|(_, t)| t)) {
            img.encoder.spatial_softmax_num_keypoints = w.size()[0];
        }

        let normalizer = joined_normalizer(&weights, &config, &image.cameras).map_err(format)?;
        let obs_dim = config.low_dim.iter().map(|(_, d)| *d as usize).sum();
        let action_dim = policy_cfg.unet.input_dim as usize;
        let mut policy = Policy::new(&policy_cfg, obs_dim, action_dim, normalizer, device)
            .map_err(|e| InteropError::Unsupported { path: dir.join("config.json"), field: "policy".into(), reason: format!("{e:#}") })?;
        load_into(policy.vs_mut(), &mapped, "").map_err(|source| InteropError::Weights { path: model_path.clone(), source })?;
        policy.vs_mut().freeze();
        Ok(Self { config: DpHybridConfig { policy: policy.cfg.clone(), ..config }, policy })
    }
}

/// Our normalizer from diffusion_policy's per-key one: `obs` = the low-dim keys' fields joined in
/// order, `action` as it is; each camera's field must be the image range normalizer (2x − 1).
fn joined_normalizer(weights: &std::collections::BTreeMap<String, Tensor>, config: &DpHybridConfig, cameras: &[String]) -> Result<LinearNormalizer, String> {
    let dp = LinearNormalizer::from_named_tensors(weights.iter()).map_err(|e| e.to_string())?;
    let field = |k: &str| dp.fields.get(k).ok_or_else(|| format!("no normalizer for `{k}` (normalizer.params_dict.{k}.*)"));
    for c in cameras {
        let f = field(c)?;
        if f.scale.iter().any(|s| *s != 2.0) || f.offset.iter().any(|o| *o != -1.0) {
            return Err(format!(
                "normalizer.params_dict.{c}: scale {:?} / offset {:?}; only diffusion_policy's image range normalizer (scale 2, offset -1) is supported",
                f.scale, f.offset
            ));
        }
    }
    let mut obs = FieldNormalizer { scale: vec![], offset: vec![], input_stats: InputStats { min: vec![], max: vec![], mean: vec![], std: vec![] } };
    for (k, d) in &config.low_dim {
        let f = field(k)?;
        if f.scale.len() != *d as usize {
            return Err(format!("normalizer.params_dict.{k}: {} values for a key of width {d}", f.scale.len()));
        }
        obs.scale.extend(&f.scale);
        obs.offset.extend(&f.offset);
        obs.input_stats.min.extend(&f.input_stats.min);
        obs.input_stats.max.extend(&f.input_stats.max);
        obs.input_stats.mean.extend(&f.input_stats.mean);
        obs.input_stats.std.extend(&f.input_stats.std);
    }
    let mut out = LinearNormalizer::new();
    out.insert("obs", obs);
    out.insert("action", field("action")?.clone());
    Ok(out)
}

/// The low-dim inputs `keys` joined into our `obs` vector (B, T, ΣD).
///
/// # Errors
/// A missing key or one of another width, named.
pub fn join_low_dim(inputs: &std::collections::BTreeMap<String, Tensor>, keys: &[(String, i64)]) -> Result<Tensor, InteropError> {
    let parts: Vec<Tensor> = keys
        .iter()
        .map(|(k, d)| {
            let t = inputs.get(k).ok_or_else(|| InteropError::Input { key: k.clone(), msg: "missing from the input".into() })?;
            if t.dim() != 3 || t.size()[2] != *d {
                return Err(InteropError::Input { key: k.clone(), msg: format!("expected (B, T, {d}), got {:?}", t.size()) });
            }
            Ok(t.f_to_kind(Kind::Float)?)
        })
        .collect::<Result<_, _>>()?;
    Ok(Tensor::f_cat(&parts, 2)?)
}
