//! diffpolicy-interop: the reference implementations' formats — running policies trained by the
//! Python reference implementations, and exporting ours to them — on [`diffpolicy_policy`].
//!
//! The layers below are re-exported under their own names (`diffpolicy_interop::policy`, …), so
//! the code here names them as `crate::policy`, `crate::nn`.
//!
//! - [`lerobot`]: LeRobot's diffusion policy `pretrained_model/` directory (config.json,
//!   model.safetensors, the normalizer processors; also the older layout with the statistics
//!   inside model.safetensors) on our [`ConditionalUnet1D`](crate::nn::ConditionalUnet1D) and
//!   [`RgbEncoder`](crate::nn::RgbEncoder);
//! - [`diffusion_policy`]: diffusion_policy's workspace `.ckpt` (low-dim U-Net policy), read by
//!   [`dp_ckpt`] on a restricted unpickler that runs no code (`diffpolicy-torch-ckpt`);
//! - [`dp_hybrid`]: its hybrid image policy (robomimic's image encoder), on our visuomotor
//!   policy;
//! - [`predict`]: `diffpolicy predict`, one offline action chunk per recorded observation window,
//!   from safetensors in to safetensors out.
use std::path::PathBuf;

pub use diffpolicy_policy::{atomic, consistency, data, diffusion, fixtures, nn, policy, progress, tch, torch_rng_lock};

pub mod diffusion_policy;
pub mod dp_ckpt;
pub mod dp_hybrid;
pub mod json_fields;
pub mod lerobot;
pub mod lerobot_export;
pub mod loaded;
pub mod predict;

pub use diffusion_policy::{DpLowdimConfig, DpLowdimPolicy};
pub use dp_hybrid::{DpHybridConfig, DpHybridPolicy};
pub use lerobot::{LeRobotConfig, LeRobotDiffusion, LeRobotNormalizer};
pub use lerobot_export::{export_lerobot, ExportOptions, ExportSummary};
pub use loaded::{FeatureDtype, FeatureSpec, LoadedPolicy, PolicySpec, Prediction};
pub use predict::{predict_file, predict_tensors, CheckpointFormat, PredictOptions, PredictSummary};

/// Errors from reading a foreign checkpoint or running it.
#[derive(Debug, thiserror::Error)]
pub enum InteropError {
    /// A file could not be read or written.
    #[error(transparent)]
    Io(#[from] crate::atomic::FileError),
    /// A file is not what it should be (bad JSON, a missing processor step, …).
    #[error("{path}: {msg}")]
    Format {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        msg: String,
    },
    /// A config field holds a value this port does not implement (or does not know the field).
    #[error("{path}: unsupported `{field}`: {reason}")]
    Unsupported {
        /// The config file.
        path: PathBuf,
        /// The field, as named in the file.
        field: String,
        /// The value and what is supported.
        reason: String,
    },
    /// An input tensor is missing or has the wrong shape.
    #[error("input `{key}`: {msg}")]
    Input {
        /// The input key (`observation.state`, `noise`, …).
        key: String,
        /// What is wrong.
        msg: String,
    },
    /// The weights do not match the network the config describes.
    #[error("{path}")]
    Weights {
        /// The weights file.
        path: PathBuf,
        /// Missing, unexpected or mis-shaped keys (in the file's own names).
        #[source]
        source: crate::nn::StateDictError,
    },
    /// Reading or writing a safetensors file.
    #[error(transparent)]
    StateDict(#[from] crate::nn::StateDictError),
    /// Building or running the networks.
    #[error(transparent)]
    Nn(#[from] crate::nn::NnError),
    /// Building or running the scheduler.
    #[error(transparent)]
    Diffusion(#[from] crate::diffusion::DiffusionError),
    /// libtorch.
    #[error("libtorch: {0}")]
    Torch(#[from] tch::TchError),
}

/// The reverse diffusion loop shared by the imported policies: from x_T (`noise`, or drawn from
/// `step_noise`), `num_inference_steps` scheduler steps with the U-Net conditioned on
/// `global_cond`, the timestep broadcast over the batch.
///
/// # Shapes
/// - `global_cond`: (B, G); `noise`: (B, horizon, Da) = `shape`; returns x₀ of `shape`.
pub(crate) fn sample_chunk(
    scheduler: &crate::diffusion::Scheduler,
    unet: &crate::nn::ConditionalUnet1D,
    global_cond: &tch::Tensor,
    noise: Option<&tch::Tensor>,
    shape: [i64; 3],
    num_inference_steps: usize,
    step_noise: &mut dyn crate::diffusion::NoiseSource,
) -> Result<tch::Tensor, InteropError> {
    use tch::{Kind, Tensor};
    let device = global_cond.device();
    let mut x = match noise {
        Some(n) if n.size() == shape => n.f_to_kind(Kind::Float)?.f_to_device(device)?,
        Some(n) => {
            return Err(InteropError::Input {
                key: "noise".into(),
                msg: format!("expected (B, horizon, action_dim) = {shape:?}, got {:?}", n.size()),
            })
        }
        None => step_noise.randn(&shape, Kind::Float, device)?,
    };
    for t in scheduler.f_timesteps(num_inference_steps)? {
        let ts = Tensor::f_full([shape[0]], t, (Kind::Int64, device))?;
        let out = unet.forward(&x, &ts, Some(global_cond))?;
        x = scheduler.f_step(&out, t, &x, num_inference_steps, step_noise)?;
    }
    Ok(x)
}
