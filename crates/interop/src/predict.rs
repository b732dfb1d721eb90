//! `diffpolicy predict`: run a policy offline on recorded observation windows.
//!
//! ```text
//! diffpolicy predict --checkpoint DIR --input IN.safetensors --output OUT.safetensors
//! ```
//! - `--checkpoint`: a LeRobot diffusion `pretrained_model/` directory (see [`super::lerobot`]),
//!   a diffusion_policy workspace `.ckpt` of a low-dim U-Net policy (see
//!   [`super::diffusion_policy`]; its input key is `obs`, (B, To, Do)) or of a hybrid image policy
//!   (see [`super::dp_hybrid`]; its input keys are its `shape_meta` ones, e.g. `image` and
//!   `agent_pos`), or one of our own training checkpoints;
//! - IN: tensors named like the policy's input features (`observation.state`,
//!   `observation.image` or `observation.images.NAME`, `observation.environment_state`), each a
//!   (B, n_obs_steps, …) window of raw (unnormalized) values, images float in [0, 1] (or uint8),
//!   plus an optional `noise`, the initial sample x_T (B, horizon, action_dim);
//! - OUT: `actions` (B, n_action_steps, action_dim), unnormalized.
//!
//! Without `noise`, x_T (and any DDPM step noise) comes from libtorch's generator seeded with
//! `seed`, so a run is reproducible; with `noise` and a DDIM checkpoint the output is fully
//! determined by the inputs.
use std::collections::BTreeMap;
use std::path::Path;

use tch::{Device, Kind, Tensor};

use super::lerobot::{CONFIG_FILE, MODEL_FILE};
use super::loaded::LoadedPolicy;
use super::InteropError;
use crate::diffusion::TorchNoise;
use crate::nn::{read_safetensors, save_safetensors_atomic};

/// The input key of the initial sample x_T.
pub const NOISE_KEY: &str = "noise";
/// The output key.
pub const ACTIONS_KEY: &str = "actions";

/// How to run [`predict_file`].
#[derive(Debug, Clone)]
pub struct PredictOptions {
    /// Where the networks run.
    pub device: Device,
    /// Seeds libtorch's generator for noise the input does not supply.
    pub seed: u64,
    /// Denoising steps (default: the checkpoint's).
    pub num_inference_steps: Option<usize>,
    /// The engine (default: tch).
    pub runtime: crate::policy::RuntimeSelection,
}

impl Default for PredictOptions {
    fn default() -> Self {
        Self {
            device: Device::Cpu,
            seed: 0,
            num_inference_steps: None,
            runtime: crate::policy::RuntimeSelection { runtime: crate::policy::Runtime::Tch, ..Default::default() },
        }
    }
}

/// What [`predict_file`] did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PredictSummary {
    /// The checkpoint's format, in words.
    pub format: &'static str,
    /// The shape of the written `actions`.
    pub actions_shape: Vec<i64>,
    /// Whether x_T came from the input's `noise`.
    pub noise_from_input: bool,
}

/// The checkpoint formats `predict` reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CheckpointFormat {
    /// A LeRobot diffusion `pretrained_model/` directory.
    LeRobot,
    /// A diffusion_policy workspace `.ckpt` (converted on the fly).
    DiffusionPolicyCkpt,
    /// A converted folder (`model.safetensors` + `config.json`, as `dp_ckpt::convert_ckpt` writes).
    DiffusionPolicyConverted,
    /// One of our own training checkpoints (`checkpoints/latest.safetensors`), any policy kind.
    Diffpolicy,
}

impl CheckpointFormat {
    /// The format, in words.
    pub fn describe(self) -> &'static str {
        match self {
            Self::LeRobot => "LeRobot diffusion pretrained_model",
            Self::DiffusionPolicyCkpt => "diffusion_policy workspace checkpoint (.ckpt)",
            Self::DiffusionPolicyConverted => "converted diffusion_policy checkpoint",
            Self::Diffpolicy => "diffpolicy training checkpoint (.safetensors)",
        }
    }

    /// Recognizes the checkpoint at `path`: a `.ckpt` file, or a folder with config.json and
    /// model.safetensors (diffusion_policy's when its config has a `policy` tree, else LeRobot's).
    pub fn detect(path: &Path) -> Result<Self, InteropError> {
        if path.is_file() && path.extension().is_some_and(|e| e == "ckpt") {
            return Ok(Self::DiffusionPolicyCkpt);
        }
        if path.is_file() && path.extension().is_some_and(|e| e == "safetensors") {
            return Ok(Self::Diffpolicy);
        }
        let cfg = path.join(CONFIG_FILE);
        if path.is_dir() && cfg.is_file() && path.join(MODEL_FILE).is_file() {
            let text = crate::atomic::read_to_string(&cfg)?;
            let v: serde_json::Value =
                serde_json::from_str(&text).map_err(|e| InteropError::Format { path: cfg.clone(), msg: format!("not valid JSON: {e}") })?;
            return Ok(if v.get("policy").is_some_and(serde_json::Value::is_object) { Self::DiffusionPolicyConverted } else { Self::LeRobot });
        }
        Err(InteropError::Format {
            path: path.to_path_buf(),
            msg: format!("not a checkpoint `predict` can read: expected a LeRobot pretrained_model/ directory (with {CONFIG_FILE} and {MODEL_FILE}), a diffusion_policy .ckpt or a diffpolicy .safetensors checkpoint"),
        })
    }
}

/// Predicts action chunks for input windows with the checkpoint at `checkpoint`.
///
/// # Shapes
/// inputs as the module docs (`obs` (B, To, Do) for a diffusion_policy low-dim policy); returns
/// (B, n_action_steps, action_dim).
pub fn predict_tensors(
    checkpoint: &Path,
    inputs: &BTreeMap<String, Tensor>,
    opts: &PredictOptions,
) -> Result<(Tensor, CheckpointFormat), InteropError> {
    let policy = LoadedPolicy::load_on(checkpoint, opts.device, opts.num_inference_steps, &opts.runtime)?;
    let obs: BTreeMap<String, Tensor> =
        inputs.iter().filter(|(k, _)| k.as_str() != NOISE_KEY).map(|(k, t)| (k.clone(), t.shallow_clone())).collect();
    if let Some(n) = inputs.get(NOISE_KEY) {
        if !n.is_floating_point() || !bool::try_from(n.f_isfinite()?.f_all()?)? {
            return Err(InteropError::Input { key: NOISE_KEY.into(), msg: "must be a float tensor of finite values".into() });
        }
    }
    let _rng = crate::torch_rng_lock();
    tch::manual_seed(opts.seed as i64);
    let mut source = FirstDraw { first: inputs.get(NOISE_KEY).map(Tensor::shallow_clone), rest: &mut TorchNoise };
    let prediction = policy.predict(&obs, &mut source)?;
    Ok((prediction.action, policy.spec().format))
}

/// Reads `input`, predicts, and writes `actions` to `output` (atomically).
pub fn predict_file(checkpoint: &Path, input: &Path, output: &Path, opts: &PredictOptions) -> Result<PredictSummary, InteropError> {
    let inputs = read_safetensors(input)?;
    let (actions, format) = predict_tensors(checkpoint, &inputs, opts)?;
    save_safetensors_atomic(output, &[(ACTIONS_KEY, &actions)])?;
    Ok(PredictSummary { format: format.describe(), actions_shape: actions.size(), noise_from_input: inputs.contains_key(NOISE_KEY) })
}

/// The given initial noise x_T for the first draw (when there is one), then `rest`.
pub(crate) struct FirstDraw<'a> {
    pub(crate) first: Option<Tensor>,
    pub(crate) rest: &'a mut dyn crate::diffusion::NoiseSource,
}

impl crate::diffusion::NoiseSource for FirstDraw<'_> {
    fn randn(&mut self, shape: &[i64], kind: Kind, device: tch::Device) -> Result<Tensor, crate::diffusion::DiffusionError> {
        match self.first.take() {
            Some(n) if n.size() == shape => Ok(n.f_to_kind(kind)?.f_to_device(device)?),
            Some(n) => Err(crate::diffusion::DiffusionError::Shape { what: "input `noise`", expected: format!("{shape:?}"), got: n.size() }),
            None => self.rest.randn(shape, kind, device),
        }
    }
}
