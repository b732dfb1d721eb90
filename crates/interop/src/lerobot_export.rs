//! `diffpolicy export --format lerobot`: one of our diffusion-policy checkpoints written as a
//! LeRobot diffusion `pretrained_model/` directory (lerobot 0.4.x layout, the files, keys and
//! config fields of `../shared/fixtures/lerobot_diffusion_small`), so that LeRobot, or our own
//! [`LeRobotDiffusion`](super::LeRobotDiffusion) loader, runs it.
//!
//! Written files:
//! - `config.json`: `"type": "diffusion"`, then the windows, the U-Net, the image encoder, the
//!   scheduler and the optimizer of our config under LeRobot's `DiffusionConfig` field names, in
//!   the fixture's field order;
//! - `model.safetensors`: the U-Net (EMA weights where the run kept them) under
//!   `diffusion.unet.*`, renamed by [`unet_key_to_lerobot`], and a visuomotor policy's image
//!   encoder(s) under `diffusion.rgb_encoder.*` (or `diffusion.rgb_encoder.{i}.*`, one per
//!   camera), whose names below that are already LeRobot's;
//! - `policy_preprocessor.json` + `policy_preprocessor_step_3_normalizer_processor.safetensors`
//!   and `policy_postprocessor.json` + `policy_postprocessor_step_0_unnormalizer_processor.safetensors`:
//!   MIN_MAX statistics (`<feature>.min`, `<feature>.max`), and for each camera MEAN_STD
//!   statistics mean = std = 0.5 per channel, with eps 1e-8.
//!
//! **Features.** LeRobot's diffusion policy needs an `observation.state` and at least one camera
//! or an `observation.environment_state`. Our observation vector of D features is split: its
//! last S features become `observation.state` and the first D − S
//! `observation.environment_state`, min-max normalized (`normalization_mapping.ENV`). For a
//! low-dim policy S defaults to 2 on keypoint Push-T (the agent position after the 18 keypoint
//! coordinates); for a visuomotor policy S defaults to D (the whole vector is the state). Camera
//! `image` becomes `observation.image`, a camera already named `observation.*` keeps its name,
//! and any other camera `NAME` becomes `observation.images.NAME`, in our camera order.
//!
//! **The condition.** LeRobot concatenates each step as [state ‖ cameras ‖ env], where ours is
//! [env ‖ state ‖ cameras] (or [cameras ‖ env ‖ state] with `policy.image.images_first`,
//! diffusion_policy's order); the columns of every FiLM `cond_encoder.1.weight` that read the
//! observation are permuted to match, so the exported network computes exactly the same
//! function: cond = [emb(k) ‖ step₀ ‖ step₁ ‖ …], each step's columns reordered.
//!
//! **Images.** Ours maps a frame x ∈ [0, 1] to 2x − 1; LeRobot's MEAN_STD with mean = std = 0.5
//! maps it to (x − 0.5)/(0.5 + 1e-8), the same up to a relative 2·10⁻⁸. The crop, GroupNorm or
//! (frozen) BatchNorm and keypoint count are written as LeRobot's fields; colour jitter is a
//! training-time augmentation and is not part of the policy.
//!
//! **Normalization.** Ours maps x to 2(x − min)/(max − min) − 1 as LeRobot's MIN_MAX; the two
//! differ only for a feature whose range is below 1e-4 (diffusion_policy's range_eps sends it to
//! 0, LeRobot's eps to −1), which is refused with the feature's index.
use std::path::{Path, PathBuf};

use anyhow::Context;
use serde_json::{json, Value};
use tch::Tensor;

use super::lerobot::{unet_key_to_lerobot, ACTION_KEY, CONFIG_FILE, ENV_STATE_KEY, MODEL_FILE, STATE_KEY};
use crate::policy::{NoiseNetKind, PolicyKind};
use crate::diffusion::{BetaSchedule, PredictionType, SamplerKind};
use crate::nn::{save_safetensors_atomic, ResNetNorm};
use crate::policy::Policy;

/// The preprocessor's normalizer statistics file (step 3, as LeRobot's pipeline numbers it).
pub const PRE_STATS_FILE: &str = "policy_preprocessor_step_3_normalizer_processor.safetensors";
/// The postprocessor's unnormalizer statistics file.
pub const POST_STATS_FILE: &str = "policy_postprocessor_step_0_unnormalizer_processor.safetensors";
/// The eps LeRobot's processors write.
const EPS: f64 = 1e-8;

/// How to export.
#[derive(Debug, Clone, Default)]
pub struct ExportOptions {
    /// How many trailing observation features are the robot state (`observation.state`);
    /// `None`: the task's (2 for keypoint Push-T).
    pub state_dims: Option<usize>,
}

/// What LeRobot's `config.json` records of the training run besides the policy, and the task's
/// default state split (built from a run config by `RunConfig::lerobot_export_run`).
#[derive(Debug, Clone, PartialEq)]
pub struct ExportRun {
    /// The task's name, for messages.
    pub task: String,
    /// How many trailing observation features are the robot state when the caller does not
    /// say (`None`: the task has no such convention).
    pub default_state_dims: Option<usize>,
    /// `eval.num_inference_steps` (0: the scheduler's own setting).
    pub num_inference_steps: usize,
    pub lr: f64,
    pub betas: [f64; 2],
    pub eps: f64,
    pub weight_decay: f64,
    pub lr_warmup_steps: usize,
}

/// What [`export_lerobot`] wrote.
#[derive(Debug, Clone)]
pub struct ExportSummary {
    pub dir: PathBuf,
    pub state_dims: usize,
    pub env_dims: usize,
    /// The LeRobot keys of the cameras, in condition order (empty for a low-dim policy).
    pub cameras: Vec<String>,
    pub tensors: usize,
}

/// The LeRobot feature key of our camera `name` (see the [module docs](self)).
pub fn lerobot_camera_key(name: &str) -> String {
    if name.starts_with("observation.") {
        name.to_string()
    } else if name == "image" {
        "observation.image".to_string()
    } else {
        format!("observation.images.{name}")
    }
}

/// Writes `policy` (loaded from a checkpoint of the run `run`) as a LeRobot `pretrained_model/`
/// at `out`, which must not exist yet; the files are written to a sibling temporary folder that
/// is renamed into place, so a failure leaves nothing half-written.
///
/// # Errors
/// A policy LeRobot's diffusion policy cannot express (not a U-Net diffusion policy, a
/// point-cloud policy, a sampler setting it lacks, degenerate normalizer ranges, cameras whose
/// LeRobot keys collide), bad `state_dims`, an existing `out`, or an I/O error.
pub fn export_lerobot(policy: &Policy, run: &ExportRun, out: &Path, opts: &ExportOptions) -> anyhow::Result<ExportSummary> {
    let layout = Layout::check(policy, run, out, opts)?;
    let weights = lerobot_weights(policy, &layout)?;
    let stats = lerobot_stats(policy, &layout)?;
    let norm_map = norm_map(&layout);
    let config = config_json(policy, run, &layout, &norm_map);
    let (pre, post) = processor_files(policy, &layout, &norm_map);
    let texts = [(CONFIG_FILE, config), ("policy_preprocessor.json", pre), ("policy_postprocessor.json", post)];
    let tensors = [(MODEL_FILE, &weights), (PRE_STATS_FILE, &stats), (POST_STATS_FILE, &stats)];
    write_folder(out, &texts, &tensors)?;
    let Layout { state_dims, env_dims, cameras } = layout;
    Ok(ExportSummary { dir: out.to_path_buf(), state_dims, env_dims, cameras, tensors: weights.len() })
}

/// How our observation vector and cameras become LeRobot's features: the last `state_dims`
/// features are `observation.state`, the first `env_dims` `observation.environment_state`.
struct Layout {
    state_dims: usize,
    env_dims: usize,
    /// The cameras' LeRobot keys, in condition order.
    cameras: Vec<String>,
}

impl Layout {
    /// Refuses what LeRobot's diffusion policy cannot express (see [`export_lerobot`]).
    fn check(policy: &Policy, run: &ExportRun, out: &Path, opts: &ExportOptions) -> anyhow::Result<Self> {
        let p = &policy.cfg;
        anyhow::ensure!(
            p.kind == PolicyKind::Diffusion && p.network == NoiseNetKind::Unet,
            "LeRobot's diffusion policy is the U-Net diffusion policy; this checkpoint is a {} policy{}",
            p.kind.name(),
            if p.network == NoiseNetKind::Transformer { " on the transformer" } else { "" }
        );
        anyhow::ensure!(p.point_cloud.is_none(), "policy.point_cloud: LeRobot's diffusion policy has no point-cloud encoder (DP3)");
        let image = policy.image_config();
        let d = policy.obs_dim;
        let s = match opts.state_dims {
            Some(s) => s,
            None if image.is_some() => d,
            None => match run.default_state_dims {
                Some(s) => s,
                None => anyhow::bail!(
                    "task `{}`: say how many trailing observation features are the robot state (--state-dims); LeRobot needs them apart from the environment state",
                    run.task
                ),
            },
        };
        if image.is_some() {
            anyhow::ensure!((1..=d).contains(&s), "--state-dims {s}: must be between 1 and the {d} observation features");
        } else {
            anyhow::ensure!(
                (1..d).contains(&s),
                "--state-dims {s}: must leave at least one of the {d} observation features for observation.environment_state (LeRobot's diffusion policy needs a camera or the environment state)"
            );
        }
        let cameras: Vec<String> = image.map_or(Vec::new(), |i| i.cameras.iter().map(|c| lerobot_camera_key(c)).collect());
        for (i, c) in cameras.iter().enumerate() {
            anyhow::ensure!(
                !cameras[..i].contains(c) && c != STATE_KEY && c != ENV_STATE_KEY && c != ACTION_KEY,
                "policy.image.cameras: two cameras, or a camera and a state feature, become the same LeRobot key `{c}`"
            );
        }
        anyhow::ensure!(!out.exists(), "{} already exists; export writes a new folder", out.display());
        let sc = &p.scheduler;
        anyhow::ensure!(sc.eta == 0.0, "policy.scheduler.eta = {}: LeRobot's DDIM runs with eta 0", sc.eta);
        anyhow::ensure!(
            sc.set_alpha_to_one && sc.steps_offset == 0,
            "policy.scheduler: LeRobot's schedulers use set_alpha_to_one = true and steps_offset = 0"
        );
        Ok(Self { state_dims: s, env_dims: d - s, cameras })
    }
}

/// The policy's weights under LeRobot's names, with the observation columns of the FiLM weights
/// permuted into LeRobot's condition order.
fn lerobot_weights(policy: &Policy, layout: &Layout) -> anyhow::Result<Vec<(String, Tensor)>> {
    let (p, image, d, env) = (&policy.cfg, policy.image_config(), policy.obs_dim, layout.env_dims);
    let to = p.n_obs_steps;
    let dsed = p.unet.diffusion_step_embed_dim;
    let cols = Tensor::from_slice(&condition_columns(dsed, to, d, env, image.map_or(0, |i| i.feature_dim() as usize), image.is_some_and(|i| i.images_first)));
    let mut weights: Vec<(String, Tensor)> = Vec::new();
    let mut vars: Vec<(String, Tensor)> = policy.vs().variables().into_iter().collect();
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    for (name, t) in vars {
        let t = t.f_detach()?.f_to_device(tch::Device::Cpu)?;
        if let Some(key) = name.strip_prefix("model.") {
            let t = if key.ends_with("cond_encoder.1.weight") { t.f_index_select(1, &cols)?.f_contiguous()? } else { t };
            weights.push((format!("diffusion.unet.{}", unet_key_to_lerobot(key)), t));
        } else if let Some(key) = name.strip_prefix("obs_encoder.").filter(|k| k.starts_with("rgb_encoder.")) {
            weights.push((format!("diffusion.{key}"), t));
        } else {
            anyhow::bail!("unexpected parameter `{name}` outside the U-Net and the image encoder");
        }
    }

    Ok(weights)
}

/// LeRobot's features: the state, the cameras, the environment state and (`with_action`) the action.
fn features(policy: &Policy, layout: &Layout, with_action: bool) -> Vec<(String, Value)> {
    let shape = policy.image_config().map(|i| i.encoder.image_shape.to_vec());
    let mut f = vec![(STATE_KEY.to_string(), json!({"type": "STATE", "shape": [layout.state_dims]}))];
    f.extend(layout.cameras.iter().map(|c| (c.clone(), json!({"type": "VISUAL", "shape": shape}))));
    if layout.env_dims > 0 {
        f.push((ENV_STATE_KEY.to_string(), json!({"type": "ENV", "shape": [layout.env_dims]})));
    }
    if with_action {
        f.push((ACTION_KEY.to_string(), json!({"type": "ACTION", "shape": [policy.action_dim]})));
    }
    f
}

/// The normalization mode of each feature type, in the fixture's order; ENV only where there
/// is an environment state.
fn norm_map(layout: &Layout) -> Value {
    let mut modes = vec![("VISUAL", json!("MEAN_STD")), ("STATE", json!("MIN_MAX"))];
    if layout.env_dims > 0 {
        modes.push(("ENV", json!("MIN_MAX")));
    }
    modes.push(("ACTION", json!("MIN_MAX")));
    ordered_value(&modes)
}

/// The processors' statistics: our min/max per feature, and mean = std = 0.5 for the cameras
/// (our images are in [0, 1] and the encoder maps them to [-1, 1] itself).
fn lerobot_stats(policy: &Policy, layout: &Layout) -> anyhow::Result<Vec<(String, Tensor)>> {
    let (image, env) = (policy.image_config(), layout.env_dims);
    let (obs_min, obs_max) = min_max(policy, "obs", policy.obs_dim)?;
    let (act_min, act_max) = min_max(policy, "action", policy.action_dim)?;
    let mut stats: Vec<(String, Tensor)> = vec![
        (format!("{ACTION_KEY}.max"), Tensor::from_slice(&act_max)),
        (format!("{ACTION_KEY}.min"), Tensor::from_slice(&act_min)),
        (format!("{STATE_KEY}.max"), Tensor::from_slice(&obs_max[env..])),
        (format!("{STATE_KEY}.min"), Tensor::from_slice(&obs_min[env..])),
    ];
    if env > 0 {
        stats.push((format!("{ENV_STATE_KEY}.max"), Tensor::from_slice(&obs_max[..env])));
        stats.push((format!("{ENV_STATE_KEY}.min"), Tensor::from_slice(&obs_min[..env])));
    }
    if let Some(img) = image {
        let half = Tensor::f_full([img.encoder.image_shape[0], 1, 1], 0.5, (tch::Kind::Float, tch::Device::Cpu))?;
        for c in &layout.cameras {
            stats.push((format!("{c}.mean"), half.shallow_clone()));
            stats.push((format!("{c}.std"), half.shallow_clone()));
        }
    }
    stats.sort_by(|a, b| a.0.cmp(&b.0));
    Ok(stats)
}

/// LeRobot's `config.json` for the policy and its training run.
fn config_json(policy: &Policy, run: &ExportRun, layout: &Layout, norm_map: &Value) -> String {
    let (p, image) = (&policy.cfg, policy.image_config());
    let (sc, to, dsed) = (&p.scheduler, p.n_obs_steps, p.unet.diffusion_step_embed_dim);
    let enc = image.map(|i| (&i.encoder, i.separate_encoder_per_camera));

    ordered(&[
        // The policy type, which lerobot's `PreTrainedConfig.from_pretrained` needs (its
        // `save_pretrained` writes it first; the fixture's config.json lacks it).
        ("type", json!("diffusion")),
        ("n_obs_steps", json!(to)),
        ("input_features", ordered_value(&borrowed(&features(policy, layout, false)))),
        ("output_features", json!({ACTION_KEY: {"type": "ACTION", "shape": [policy.action_dim]}})),
        ("device", json!("cpu")),
        ("use_amp", json!(false)),
        ("use_peft", json!(false)),
        ("push_to_hub", json!(false)),
        ("repo_id", Value::Null),
        ("private", Value::Null),
        ("tags", Value::Null),
        ("license", Value::Null),
        ("pretrained_path", Value::Null),
        ("horizon", json!(p.horizon)),
        ("n_action_steps", json!(p.n_action_steps)),
        ("normalization_mapping", norm_map.clone()),
        // LeRobot's rule for diffusion_policy's pad_after: horizon − n_action_steps − n_obs_steps + 1.
        ("drop_n_last_frames", json!((p.horizon + 1).saturating_sub(p.n_action_steps + to))),
        ("vision_backbone", json!("resnet18")),
        ("resize_shape", Value::Null),
        ("crop_ratio", json!(1.0)),
        // LeRobot's defaults where there is no camera (they are then unused).
        ("crop_shape", enc.map_or(json!([84, 84]), |(e, _)| json!(e.crop_shape))),
        ("crop_is_random", json!(enc.is_none_or(|(e, _)| e.crop_is_random))),
        ("pretrained_backbone_weights", Value::Null),
        ("use_group_norm", json!(enc.is_none_or(|(e, _)| e.norm == ResNetNorm::GroupNorm))),
        ("spatial_softmax_num_keypoints", json!(enc.map_or(32, |(e, _)| e.spatial_softmax_num_keypoints))),
        ("use_separate_rgb_encoder_per_camera", json!(enc.is_some_and(|(_, sep)| sep))),
        ("down_dims", json!(p.unet.down_dims)),
        ("kernel_size", json!(p.unet.kernel_size)),
        ("n_groups", json!(p.unet.n_groups)),
        ("diffusion_step_embed_dim", json!(dsed)),
        ("use_film_scale_modulation", json!(p.unet.cond_predict_scale)),
        ("noise_scheduler_type", json!(match sc.sampler { SamplerKind::Ddpm => "DDPM", SamplerKind::Ddim => "DDIM" })),
        ("num_train_timesteps", json!(sc.num_train_timesteps)),
        ("beta_schedule", json!(beta_schedule_name(sc.beta_schedule))),
        ("beta_start", json!(sc.beta_start)),
        ("beta_end", json!(sc.beta_end)),
        ("prediction_type", json!(match sc.prediction_type { PredictionType::Epsilon => "epsilon", PredictionType::Sample => "sample" })),
        ("clip_sample", json!(sc.clip_sample)),
        ("clip_sample_range", json!(sc.clip_sample_range)),
        ("num_inference_steps", match run.num_inference_steps { 0 => json!(sc.num_inference_steps), n => json!(n) }),
        ("compile_model", json!(false)),
        ("compile_mode", json!("reduce-overhead")),
        ("do_mask_loss_for_padding", json!(false)),
        ("optimizer_lr", json!(run.lr)),
        ("optimizer_betas", json!(run.betas)),
        ("optimizer_eps", json!(run.eps)),
        ("optimizer_weight_decay", json!(run.weight_decay)),
        ("scheduler_name", json!("cosine")),
        ("scheduler_warmup_steps", json!(run.lr_warmup_steps)),
    ])
}

/// The pre- and postprocessor pipelines (`policy_preprocessor.json`, `policy_postprocessor.json`).
fn processor_files(policy: &Policy, layout: &Layout, norm_map: &Value) -> (String, String) {
    let normalizer_step = |registry: &str, feats: Value, file: &str| {
        ordered_value(&[
            ("registry_name", json!(registry)),
            ("config", ordered_value(&[("eps", json!(EPS)), ("features", feats), ("norm_map", norm_map.clone())])),
            ("state_file", json!(file)),
        ])
    };
    let device_step = json!({"registry_name": "device_processor", "config": {"device": "cpu", "float_dtype": null}});
    let pre = ordered(&[
        ("name", json!("policy_preprocessor")),
        (
            "steps",
            Value::Array(vec![
                json!({"registry_name": "rename_observations_processor", "config": {"rename_map": {}}}),
                json!({"registry_name": "to_batch_processor", "config": {}}),
                device_step.clone(),
                normalizer_step("normalizer_processor", ordered_value(&borrowed(&features(policy, layout, true))), PRE_STATS_FILE),
            ]),
        ),
    ]);
    let post = ordered(&[
        ("name", json!("policy_postprocessor")),
        (
            "steps",
            Value::Array(vec![
                normalizer_step("unnormalizer_processor", json!({ACTION_KEY: {"type": "ACTION", "shape": [policy.action_dim]}}), POST_STATS_FILE),
                device_step,
            ]),
        ),
    ]);

    (pre, post)
}

/// Writes the folder `out` whole or not at all: into a sibling temporary folder, renamed into place.
fn write_folder(out: &Path, texts: &[(&str, String)], tensors: &[(&str, &Vec<(String, Tensor)>)]) -> anyhow::Result<()> {
    let parent = out.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    std::fs::create_dir_all(parent).with_context(|| format!("cannot create {}", parent.display()))?;
    let name = out.file_name().with_context(|| format!("{}: not a folder name", out.display()))?.to_string_lossy();
    let tmp = parent.join(format!(".{name}.tmp-{}", std::process::id()));
    let write = || -> anyhow::Result<()> {
        std::fs::create_dir_all(&tmp).with_context(|| format!("cannot create {}", tmp.display()))?;
        let text = |path: PathBuf, body: String| std::fs::write(&path, body).with_context(|| format!("cannot write {}", path.display()));
        for (file, body) in texts {
            text(tmp.join(file), body.clone())?;
        }
        for (file, named) in tensors {
            save_safetensors_atomic(tmp.join(file), named)?;
        }
        std::fs::rename(&tmp, out).with_context(|| format!("cannot move {} to {}", tmp.display(), out.display()))
    };
    if let Err(e) = write() {
        let _ = std::fs::remove_dir_all(&tmp);
        return Err(e);
    }
    Ok(())
}

/// For each column of LeRobot's FiLM condition, the column of ours it reads (see the
/// [module docs](self)): the dsed step-embedding columns unchanged, then per observation step
/// our state features env..D, the F camera features, and our environment features 0..env.
fn condition_columns(dsed: i64, steps: usize, d: usize, env: usize, f: usize, images_first: bool) -> Vec<i64> {
    let mut cols: Vec<i64> = (0..dsed).collect();
    for j in 0..steps {
        let base = dsed as usize + j * (d + f);
        let (obs_at, cam_at) = if images_first { (base + f, base) } else { (base, base + d) };
        cols.extend((env..d).map(|c| (obs_at + c) as i64));
        cols.extend((0..f).map(|c| (cam_at + c) as i64));
        cols.extend((0..env).map(|c| (obs_at + c) as i64));
    }
    cols
}

/// `(String, Value)` pairs as the `(&str, Value)` pairs [`ordered_value`] takes.
fn borrowed(pairs: &[(String, Value)]) -> Vec<(&str, Value)> {
    pairs.iter().map(|(k, v)| (k.as_str(), v.clone())).collect()
}

/// A field's min and max, refusing ranges LeRobot would normalize differently.
fn min_max(policy: &Policy, field: &str, dim: usize) -> anyhow::Result<(Vec<f32>, Vec<f32>)> {
    let f = policy.normalizer().fields.get(field).with_context(|| format!("the checkpoint's normalizer has no `{field}` field"))?;
    let (min, max) = (f.input_stats.min.clone(), f.input_stats.max.clone());
    anyhow::ensure!(min.len() == dim && max.len() == dim, "normalizer field `{field}`: min/max have {} values, expected {dim}", min.len());
    // Both maps are x ↦ x·scale + offset with scale = 2 / (max − min): check ours is that one.
    for i in 0..dim {
        let range = max[i] - min[i];
        anyhow::ensure!(
            range >= 1e-4,
            "normalizer field `{field}`, feature {i}: its range {range} is below 1e-4, which our normalizer maps to 0 and LeRobot's MIN_MAX to -1; LeRobot cannot reproduce this policy"
        );
        let scale = 2.0 / range;
        anyhow::ensure!(
            ((f.scale[i] - scale) / scale).abs() < 1e-4,
            "normalizer field `{field}`, feature {i}: scale {} is not the min-max scale {scale} (not fitted in limits mode to [-1, 1])",
            f.scale[i]
        );
    }
    Ok((min, max))
}

fn beta_schedule_name(b: BetaSchedule) -> Value {
    serde_json::to_value(b).unwrap_or(Value::Null)
}

/// A JSON object with its keys in the given order, pretty-printed with 4-space indents as the
/// fixture (serde_json's `Map` would sort them).
fn ordered(pairs: &[(&str, Value)]) -> String {
    let mut s = String::from("{\n");
    for (i, (k, v)) in pairs.iter().enumerate() {
        let body = pretty(v).replace('\n', "\n    ");
        s += &format!("    {}: {body}{}\n", Value::from(*k), if i + 1 < pairs.len() { "," } else { "" });
    }
    s + "}"
}

/// As [`ordered`], as a raw JSON value to nest in another.
fn ordered_value(pairs: &[(&str, Value)]) -> Value {
    // Kept as a pre-rendered string wrapped in a marker the renderer splices back in.
    Value::String(format!("{RAW}{}", ordered(pairs)))
}

/// Marks a pre-rendered JSON object inside a [`Value::String`] (see [`ordered_value`]).
const RAW: &str = "\u{0}raw-json:";

/// Pretty JSON with 4-space indents, splicing in [`ordered_value`]s.
fn pretty(v: &Value) -> String {
    match v {
        Value::String(s) if s.starts_with(RAW) => s[RAW.len()..].to_string(),
        Value::Object(m) => {
            if m.is_empty() {
                return "{}".into();
            }
            let pairs: Vec<(&str, Value)> = m.iter().map(|(k, v)| (k.as_str(), v.clone())).collect();
            ordered(&pairs)
        }
        Value::Array(a) => {
            if a.is_empty() {
                return "[]".into();
            }
            let items: Vec<String> = a.iter().map(|x| format!("    {}", pretty(x).replace('\n', "\n    "))).collect();
            format!("[\n{}\n]", items.join(",\n"))
        }
        other => other.to_string(),
    }
}
