//! A training checkpoint read for inference: the run's windows, network and scheduler settings,
//! and its tensors, validated before any layer is built (by [`crate::policy::NativePolicy`], or by
//! an exporter that writes the same network in another format).
//!
//! The file is the one safetensors file training writes: the weights (`model.*`, and
//! `ema.model.*` when the run kept an EMA, which is then the one run), the normalizer
//! (`normalizer.params_dict.{obs,action}.*`), and in its metadata `format`
//! (`diffpolicy-checkpoint-v1`), the run `config` (TOML) and the loop `state` (JSON: `obs_dim`,
//! `action_dim`). From the config it reads `[policy]` (kind, windows, `network`, `[policy.unet]`
//! or `[policy.transformer]`, `[policy.scheduler]`, `[policy.consistency]`), `train.use_ema` and
//! `eval.num_inference_steps`; `[policy.image]` (the cameras of a visuomotor policy) and
//! `[policy.point_cloud]` (DP3's point clouds); any other `[policy]` field (another kind's table)
//! is refused by name.
use std::path::Path;

use serde::Deserialize;

use crate::consistency::ConsistencyConfig;
use crate::error::{Result, RuntimeError};
use crate::point_cloud::PointCloudConfig;
use crate::rgb_encoder::ImageConfig;
use crate::scheduler::SchedulerConfig;
use crate::transformer::TransformerConfig;
use crate::unet1d::UnetConfig;
use crate::weights::Weights;

/// The `format` metadata value of the checkpoints the runtime reads.
pub const FORMAT: &str = "diffpolicy-checkpoint-v1";

/// The policy kinds the runtime runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    Diffusion,
    BcMse,
    /// Consistency Policy's student ([`crate::consistency`]).
    Consistency,
}

impl Kind {
    /// The config's name of the kind.
    pub fn name(self) -> &'static str {
        match self {
            Kind::Diffusion => "diffusion",
            Kind::BcMse => "bc_mse",
            Kind::Consistency => "consistency",
        }
    }
}

/// The `[policy]` fields the runtime reads; the others must be absent (they would change what runs).
#[derive(Debug, Deserialize)]
struct PolicyTable {
    kind: String,
    horizon: usize,
    n_obs_steps: usize,
    n_action_steps: usize,
    #[serde(default)]
    network: Option<String>,
    unet: UnetConfig,
    #[serde(default)]
    scheduler: SchedulerConfig,
    #[serde(default)]
    consistency: Option<ConsistencyConfig>,
    #[serde(default)]
    transformer: Option<TransformerConfig>,
    #[serde(default)]
    image: Option<ImageConfig>,
    #[serde(default)]
    point_cloud: Option<PointCloudConfig>,
    #[serde(flatten)]
    rest: toml::Table,
}

#[derive(Debug, Deserialize)]
struct StateFields {
    obs_dim: usize,
    action_dim: usize,
}

/// A checkpoint's settings and tensors, validated.
#[derive(Debug)]
pub struct Checkpoint {
    pub kind: Kind,
    pub horizon: usize,
    pub n_obs_steps: usize,
    pub n_action_steps: usize,
    pub obs_dim: usize,
    pub action_dim: usize,
    /// The U-Net's arguments with the data-dependent widths filled in (`input_dim` = D_a,
    /// `global_cond_dim` = T_o·D_o, `stop_time_cond` for the consistency student). The network
    /// run unless [`Self::transformer`] is set (the stored config always holds a U-Net table).
    pub unet: UnetConfig,
    /// The transformer of `policy.network = "transformer"`, its widths filled in (tokens of D_a,
    /// T_o observation tokens of D_o): the network run instead of the U-Net.
    pub transformer: Option<TransformerConfig>,
    pub scheduler: SchedulerConfig,
    /// The consistency student's table (that kind only).
    pub consistency: Option<ConsistencyConfig>,
    /// The cameras of a visuomotor policy (`[policy.image]`); `obs_dim` is then the state's width.
    pub image: Option<ImageConfig>,
    /// DP3's point clouds (`[policy.point_cloud]`); `obs_dim` is then D_s + N·C.
    pub point_cloud: Option<PointCloudConfig>,
    /// `eval.num_inference_steps` of the run (0: the scheduler's own default).
    pub num_inference_steps: usize,
    /// Whether [`Self::model`] holds the EMA weights.
    pub ema: bool,
    /// The network's weights, named as the reference names them (no prefix).
    pub model: Weights,
    /// The observation encoders' weights (cameras or point clouds: `obs_encoder.*`, or
    /// `ema.obs_encoder.*`), without the prefix.
    pub obs_encoder: Weights,
    /// Every tensor of the file but the optimizer's (the normalizer's are read from here).
    pub tensors: Weights,
    /// The run's `[policy]` table as stored.
    pub policy_table: toml::Value,
}

impl Checkpoint {
    /// Reads and validates a checkpoint written by training; `prefer_ema` takes the EMA weights
    /// when the run kept them.
    pub fn read(path: &Path, prefer_ema: bool) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|source| RuntimeError::Io { path: path.display().to_string(), source })?;
        Self::from_bytes(&bytes, path, prefer_ema)
    }

    /// [`Self::read`] on the file's bytes (`path` names it in errors).
    pub fn from_bytes(bytes: &[u8], path: &Path, prefer_ema: bool) -> Result<Self> {
        let p = path.display().to_string();
        let (tensors, meta) = Weights::from_safetensors_where(bytes, path, |name| !name.starts_with("optim."))?;
        let fmt = |message: String| RuntimeError::Format { path: p.clone(), message };
        let get = |key: &str| meta.get(key).ok_or_else(|| fmt(format!("missing metadata key `{key}`")));
        if get("format")? != FORMAT {
            return Err(fmt(format!("metadata `format` is `{}`, not `{FORMAT}`", get("format")?)));
        }
        let config: toml::Table = toml::from_str(get("config")?).map_err(|e| fmt(format!("metadata `config` is not TOML: {e}")))?;
        let state: StateFields = serde_json::from_str(get("state")?).map_err(|e| fmt(format!("metadata `state`: {e}")))?;
        let policy_table = config.get("policy").cloned().ok_or_else(|| fmt("the stored config has no [policy] table".into()))?;
        let policy: PolicyTable = policy_table
            .clone()
            .try_into()
            .map_err(|e: toml::de::Error| fmt(format!("the stored [policy] table: {e}")))?;
        let flag = |table: &str, key: &str| config.get(table).and_then(|t| t.get(key)).cloned();
        let use_ema = flag("train", "use_ema").and_then(|v| v.as_bool()).unwrap_or(false);
        let steps = flag("eval", "num_inference_steps").and_then(|v| v.as_integer()).unwrap_or(0).max(0) as usize;
        let ema = prefer_ema && use_ema;
        // The network's weights: `ema.model.*` (the EMA copy) or the live `model.*`.
        let model = tensors.subset(if ema { "ema.model" } else { "model" });
        let obs_encoder = tensors.subset(if ema { "ema.obs_encoder" } else { "obs_encoder" });
        let mut ck = Self::validate(policy, state, model, tensors, steps, ema)?;
        ck.obs_encoder = obs_encoder;
        ck.policy_table = policy_table;
        Ok(ck)
    }

    fn validate(policy: PolicyTable, state: StateFields, model: Weights, tensors: Weights, num_inference_steps: usize, ema: bool) -> Result<Self> {
        let unsupported = |what: String| Err(RuntimeError::Unsupported(what));
        let kind = match policy.kind.as_str() {
            "diffusion" => Kind::Diffusion,
            "bc_mse" => Kind::BcMse,
            "consistency" => Kind::Consistency,
            other => return unsupported(format!("policy.kind = \"{other}\" (it runs `diffusion`, `bc_mse` and `consistency`; use --runtime tch)")),
        };
        match (kind, &policy.consistency) {
            (Kind::Consistency, None) => return Err(RuntimeError::Config { key: "policy.consistency".into(), message: "a consistency checkpoint without its table".into() }),
            (Kind::Diffusion | Kind::BcMse, Some(_)) => return unsupported("a [policy.consistency] table on another kind".into()),
            _ => {}
        }
        let transformer = match policy.network.as_deref() {
            None | Some("unet") => false,
            Some("transformer") => true,
            Some(n) => return unsupported(format!("policy.network = \"{n}\" (it runs `unet` and `transformer`; use --runtime tch)")),
        };
        if let Some(key) = policy.rest.keys().next() {
            return unsupported(format!("policy.{key} (another kind's table; use --runtime tch)"));
        }
        let simple_kind = kind == Kind::Diffusion || kind == Kind::BcMse;
        if let Some(img) = &policy.image {
            img.validate()?;
            if !simple_kind || transformer {
                return unsupported(format!("cameras on the {} kind with policy.network = {}", kind.name(), if transformer { "transformer" } else { "unet" }));
            }
        }
        if let Some(pc) = &policy.point_cloud {
            pc.validate()?;
            if !simple_kind || transformer || policy.image.is_some() {
                return unsupported("point clouds (policy.point_cloud) with another kind, the transformer or cameras".into());
            }
        }
        if transformer && !simple_kind {
            return unsupported(format!("policy.network = \"transformer\" on the {} kind", kind.name()));
        }
        let (h, to, te) = (policy.horizon, policy.n_obs_steps, policy.n_action_steps);
        if to == 0 || te == 0 || to - 1 + te > h {
            return Err(RuntimeError::Config { key: "policy.n_action_steps".into(), message: format!("windows T={h}, T_o={to}, T_e={te} do not fit") });
        }
        let mut unet = policy.unet.clone();
        // The data-dependent widths, as the tensor policy fills them in for low-dim observations.
        unet.input_dim = state.action_dim;
        let image_features = policy.image.as_ref().map_or(0, |i| i.feature_dim());
        let step_features = match &policy.point_cloud {
            Some(pc) => {
                pc.state_dim(state.obs_dim)?;
                pc.feature_dim()
            }
            None => state.obs_dim + image_features,
        };
        unet.global_cond_dim = Some(step_features * to);
        // The transformer's tokens, as the tensor policy fills them in.
        let transformer = match (transformer, policy.transformer) {
            (false, _) => None,
            (true, t) => {
                let mut t = t.ok_or_else(|| RuntimeError::Config { key: "policy.transformer".into(), message: "network = \"transformer\" without its table".into() })?;
                (t.input_dim, t.output_dim, t.horizon, t.n_obs_steps, t.cond_dim) = (state.action_dim, state.action_dim, h, Some(to), state.obs_dim);
                t.validate()?;
                Some(t)
            }
        };
        // The student's U-Net conditions on the stop time too (set by the policy, not stored).
        unet.stop_time_cond |= kind == Kind::Consistency;
        if transformer.is_none() && h % unet.horizon_factor() != 0 {
            return Err(RuntimeError::Config { key: "policy.horizon".into(), message: format!("must be divisible by {}", unet.horizon_factor()) });
        }
        Ok(Self {
            kind,
            horizon: h,
            n_obs_steps: to,
            n_action_steps: te,
            obs_dim: state.obs_dim,
            action_dim: state.action_dim,
            unet,
            transformer,
            scheduler: policy.scheduler,
            consistency: policy.consistency,
            image: policy.image,
            point_cloud: policy.point_cloud,
            num_inference_steps,
            ema,
            model,
            obs_encoder: Weights::default(),
            tensors,
            policy_table: toml::Value::Table(Default::default()),
        })
    }
}
