//! Noise-prediction networks and state-dict loading by the reference implementation's key names.
//!
//! The building blocks of Diffusion Policy's 1-D temporal U-Net (Chi et al., "Diffusion Policy:
//! Visuomotor Policy Learning via Action Diffusion", RSS 2023), one file per concept:
//! - [`embedding`]: the sinusoidal diffusion-step embedding (Vaswani et al. 2017 / Ho et al. 2020);
//! - [`layers`]: Linear, Conv1d, ConvTranspose1d and GroupNorm with PyTorch names and init;
//! - [`conv1d_block`]: Conv1d → GroupNorm → Mish, plus the strided down/up samplers;
//! - [`residual_block`]: the FiLM-conditioned residual block (Perez et al. 2018);
//! - [`unet1d`]: the `ConditionalUnet1D` (a U-Net, Ronneberger et al. 2015, over time);
//! - [`resnet`], [`spatial_softmax`], [`rgb_encoder`]: the image encoder (ResNet-18, keypoints, LeRobot's
//!   `DiffusionRgbEncoder`);
//! - [`pointnet`]: DP3's point-cloud encoder (a PointNet with a state MLP, `DP3Encoder`);
//! - [`state_dict`]: safetensors reading/writing and name-checked loading into a `VarStore`;
//! - [`optim`]: AdamW with its moments in tensors we own (so a resumed run is exact);
//! - [`batch_shard`]: per-row random draws of a data-parallel rank's share of a batch;
//! - [`ema`], [`lr_schedule`]: diffusion_policy's EMA of the weights, and diffusers' LR schedules.
//!
//! And those of its transformer variant:
//! - [`attention`]: multi-head attention and pre-norm Transformer layers (Vaswani et al. 2017);
//! - [`transformer`]: the `TransformerForDiffusion` (time-series diffusion transformer).
//!
//! Every parameter is created through a [`tch::nn::Path`] whose components mirror PyTorch's module
//! tree, so the `VarStore` keys equal `diffusion_policy`'s `state_dict()` keys exactly
//! (`down_modules.0.0.blocks.0.block.0.weight`, …) and checkpoints load by name.
pub mod attention;
pub mod batch_shard;
pub mod conv1d_block;
pub mod ema;
pub mod layers;
pub mod lr_schedule;
pub mod optim;
pub mod embedding;
pub mod pointnet;
pub mod residual_block;
pub mod resnet;
pub mod rgb_encoder;
pub mod spatial_softmax;
pub mod state_dict;
pub mod transformer;
pub mod unet1d;

pub use conv1d_block::{Conv1dBlock, Downsample1d, Upsample1d};
pub use layers::{Conv1d, ConvTranspose1d, GroupNorm, Linear};
pub use layers::LayerNorm;
pub use layers::Conv2d;
pub use embedding::SinusoidalPosEmb;
pub use pointnet::{Dp3Encoder, FinalNorm, PointNetConfig, PointNetEncoder};
pub use residual_block::ConditionalResidualBlock1D;
pub use resnet::{ResNet18, ResNetNorm};
pub use rgb_encoder::{RgbEncoder, RgbEncoderConfig};
pub use spatial_softmax::SpatialSoftmax;
pub use state_dict::{load_into, read_safetensors, save_safetensors_atomic, LoadReport, StateDictError};
pub use transformer::{causal_mask, memory_mask, transformer_param_decays, TransformerForDiffusion, TransformerForDiffusionConfig};
pub use unet1d::{count_parameters, ConditionalUnet1D, ConditionalUnet1DConfig};

/// Errors raised while building or running the networks in this module.
#[derive(Debug, thiserror::Error)]
pub enum NnError {
    /// A configuration value is out of range (e.g. channels not divisible by the group count).
    #[error("invalid network configuration: {0}")]
    Config(String),
    /// An input tensor has the wrong rank, size or dtype.
    #[error("bad input `{name}`: expected {expected}, got shape {got:?}")]
    Shape {
        /// The argument's name.
        name: &'static str,
        /// What was expected, in words.
        expected: String,
        /// The shape actually passed.
        got: Vec<i64>,
    },
    /// The horizon is not divisible by the U-Net's total downsampling factor.
    #[error(
        "horizon T={horizon} must be divisible by 2^(len(down_dims)-1) = {factor} \
         (the U-Net halves T at each of its {levels} downsampling levels)"
    )]
    Horizon {
        /// The sequence length passed.
        horizon: i64,
        /// The required divisor.
        factor: i64,
        /// The number of downsampling levels.
        levels: usize,
    },
    /// An error from libtorch.
    #[error("libtorch: {0}")]
    Torch(#[from] tch::TchError),
}

/// Checks that `t` has exactly the given rank and returns its size.
pub(crate) fn check_rank(t: &tch::Tensor, name: &'static str, rank: usize, layout: &str) -> Result<Vec<i64>, NnError> {
    let size = t.size();
    if size.len() != rank {
        return Err(NnError::Shape { name, expected: format!("a rank-{rank} tensor {layout}"), got: size });
    }
    Ok(size)
}
