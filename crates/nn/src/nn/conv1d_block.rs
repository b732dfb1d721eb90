//! `Conv1dBlock` (Conv1d → GroupNorm → Mish) and the U-Net's temporal samplers.
//!
//! From Chi et al. 2023 ("Diffusion Policy", RSS), after Janner et al. 2022 (Diffuser):
//! - `Conv1dBlock(in, out, k, G)`: y = Mish(GroupNorm_G(Conv1d_k(x))), with padding ⌊k/2⌋ so odd
//!   kernels keep T. Mish(x) = x · tanh(softplus(x)) (Misra 2019). Parameters `block.0.*` (conv)
//!   and `block.1.*` (GroupNorm); `block.2` is the parameter-free Mish.
//! - `Downsample1d(d)`: Conv1d(d, d, 3, stride 2, padding 1), T → ⌈T/2⌉, parameters `conv.*`.
//! - `Upsample1d(d)`: ConvTranspose1d(d, d, 4, stride 2, padding 1), T → 2T, parameters `conv.*`.
use super::layers::{Conv1d, ConvTranspose1d, GroupNorm};
use super::NnError;
use tch::nn::Path;
use tch::Tensor;

/// Conv1d → GroupNorm → Mish, named `block.{0,1}` as in `diffusion_policy`.
#[derive(Debug)]
pub struct Conv1dBlock {
    /// `block.0`.
    pub conv: Conv1d,
    /// `block.1`.
    pub norm: GroupNorm,
}

impl Conv1dBlock {
    /// Creates the block under `p` (`p / "block" / "0"` etc.). `out` must be divisible by `n_groups`.
    pub fn new(p: &Path, in_ch: i64, out_ch: i64, kernel: i64, n_groups: i64) -> Result<Self, NnError> {
        let b = p / "block";
        Ok(Self { conv: Conv1d::new(&(&b / "0"), in_ch, out_ch, kernel, 1, kernel / 2)?, norm: GroupNorm::new(&(&b / "1"), n_groups, out_ch)? })
    }

    /// # Shapes
    /// (B, in, T) → (B, out, T) for odd kernels.
    pub fn forward(&self, xs: &Tensor) -> Result<Tensor, NnError> {
        Ok(self.norm.forward(&self.conv.forward(xs)?)?.f_mish()?)
    }
}

/// Conv1d(d, d, 3, stride 2, padding 1), stored as `conv`.
#[derive(Debug)]
pub struct Downsample1d {
    /// `conv`.
    pub conv: Conv1d,
}

impl Downsample1d {
    /// Creates the sampler under `p`.
    pub fn new(p: &Path, dim: i64) -> Result<Self, NnError> {
        Ok(Self { conv: Conv1d::new(&(p / "conv"), dim, dim, 3, 2, 1)? })
    }

    /// # Shapes
    /// (B, d, T) → (B, d, ⌈T/2⌉).
    pub fn forward(&self, xs: &Tensor) -> Result<Tensor, NnError> {
        self.conv.forward(xs)
    }
}

/// ConvTranspose1d(d, d, 4, stride 2, padding 1), stored as `conv`.
#[derive(Debug)]
pub struct Upsample1d {
    /// `conv`.
    pub conv: ConvTranspose1d,
}

impl Upsample1d {
    /// Creates the sampler under `p`.
    pub fn new(p: &Path, dim: i64) -> Result<Self, NnError> {
        Ok(Self { conv: ConvTranspose1d::new(&(p / "conv"), dim, dim, 4, 2, 1)? })
    }

    /// # Shapes
    /// (B, d, T) → (B, d, 2T).
    pub fn forward(&self, xs: &Tensor) -> Result<Tensor, NnError> {
        self.conv.forward(xs)
    }
}
