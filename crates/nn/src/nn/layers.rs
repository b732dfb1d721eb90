//! The primitive layers of the U-Net, with PyTorch's parameter names, shapes and default init.
//!
//! - `Linear(in, out)`: y = x Wᵀ + b, W (out, in), b (out).
//! - `Conv1d(in, out, k, stride s, padding p)`: y[o, t] = b[o] + Σᵢ Σⱼ W[o, i, j] · x[i, s·t + j − p],
//!   W (out, in, k).
//! - `Conv2d(in, out, k, s, p)`: the same over two spatial axes, W (out, in, k, k), bias optional.
//! - `ConvTranspose1d(in, out, k, s, p)`: the adjoint of the strided conv, W (in, out, k); output
//!   length (T − 1)·s − 2p + k.
//! - `GroupNorm(G, C)` (Wu & He 2018): normalise each of G channel groups over (C/G, T), ε = 1e-5,
//!   then a per-channel affine γ (`weight`), β (`bias`).
//! - `LayerNorm(C)` (Ba et al. 2016): normalise each position over its last dimension C, ε = 1e-5,
//!   then γ (`weight`), β (`bias`).
//!
//! Initialisation follows PyTorch's `reset_parameters`: weights and biases ~ U(−1/√fan_in, 1/√fan_in)
//! (kaiming_uniform with a = √5), GroupNorm and LayerNorm γ = 1, β = 0. Loading a state dict overwrites them.
use super::NnError;
use tch::nn::{Init, Path};
use tch::Tensor;

fn uniform_bound(fan_in: i64) -> Init {
    let b = if fan_in > 0 { 1.0 / (fan_in as f64).sqrt() } else { 0.0 };
    Init::Uniform { lo: -b, up: b }
}

fn positive(name: &str, v: i64) -> Result<(), NnError> {
    if v <= 0 {
        return Err(NnError::Config(format!("{name} must be positive, got {v}")));
    }
    Ok(())
}

/// `torch.nn.Linear`: parameters `weight` (out, in) and `bias` (out).
#[derive(Debug)]
pub struct Linear {
    /// (out, in).
    pub weight: Tensor,
    /// (out,).
    pub bias: Tensor,
}

impl Linear {
    /// Creates the layer's parameters under `p`, with PyTorch's default init.
    pub fn new(p: &Path, in_dim: i64, out_dim: i64) -> Result<Self, NnError> {
        let init = uniform_bound(in_dim);
        Self::with_init(p, in_dim, out_dim, init, init)
    }

    /// Creates the layer's parameters under `p` with the given weight and bias initialisations
    /// (e.g. GPT-style N(0, 0.02) weights and zero biases).
    pub fn with_init(p: &Path, in_dim: i64, out_dim: i64, weight: Init, bias: Init) -> Result<Self, NnError> {
        positive("Linear in_features", in_dim)?;
        positive("Linear out_features", out_dim)?;
        Ok(Self { weight: p.f_var("weight", &[out_dim, in_dim], weight)?, bias: p.f_var("bias", &[out_dim], bias)? })
    }

    /// # Shapes
    /// (…, in) → (…, out).
    pub fn forward(&self, xs: &Tensor) -> Result<Tensor, NnError> {
        Ok(xs.f_linear(&self.weight, Some(&self.bias))?)
    }
}

/// `torch.nn.Conv1d` (groups 1, dilation 1, zero padding): `weight` (out, in, k), `bias` (out).
#[derive(Debug)]
pub struct Conv1d {
    /// (out, in, k).
    pub weight: Tensor,
    /// (out,).
    pub bias: Tensor,
    stride: i64,
    padding: i64,
}

impl Conv1d {
    /// Creates the layer's parameters under `p`.
    pub fn new(p: &Path, in_ch: i64, out_ch: i64, kernel: i64, stride: i64, padding: i64) -> Result<Self, NnError> {
        positive("Conv1d in_channels", in_ch)?;
        positive("Conv1d out_channels", out_ch)?;
        positive("Conv1d kernel_size", kernel)?;
        positive("Conv1d stride", stride)?;
        let init = uniform_bound(in_ch * kernel);
        Ok(Self {
            weight: p.f_var("weight", &[out_ch, in_ch, kernel], init)?,
            bias: p.f_var("bias", &[out_ch], init)?,
            stride,
            padding,
        })
    }

    /// # Shapes
    /// (B, in, T) → (B, out, ⌊(T + 2p − k)/s⌋ + 1).
    pub fn forward(&self, xs: &Tensor) -> Result<Tensor, NnError> {
        Ok(xs.f_conv1d(&self.weight, Some(&self.bias), [self.stride], [self.padding], [1], 1)?)
    }
}

/// `torch.nn.ConvTranspose1d` (groups 1, dilation 1, no output padding): `weight` (in, out, k),
/// `bias` (out).
#[derive(Debug)]
pub struct ConvTranspose1d {
    /// (in, out, k).
    pub weight: Tensor,
    /// (out,).
    pub bias: Tensor,
    stride: i64,
    padding: i64,
}

impl ConvTranspose1d {
    /// Creates the layer's parameters under `p`.
    pub fn new(p: &Path, in_ch: i64, out_ch: i64, kernel: i64, stride: i64, padding: i64) -> Result<Self, NnError> {
        positive("ConvTranspose1d in_channels", in_ch)?;
        positive("ConvTranspose1d out_channels", out_ch)?;
        positive("ConvTranspose1d kernel_size", kernel)?;
        positive("ConvTranspose1d stride", stride)?;
        // PyTorch computes fan_in from weight.size(1) · k = out · k for transposed convs.
        let init = uniform_bound(out_ch * kernel);
        Ok(Self {
            weight: p.f_var("weight", &[in_ch, out_ch, kernel], init)?,
            bias: p.f_var("bias", &[out_ch], init)?,
            stride,
            padding,
        })
    }

    /// # Shapes
    /// (B, in, T) → (B, out, (T − 1)·s − 2p + k).
    pub fn forward(&self, xs: &Tensor) -> Result<Tensor, NnError> {
        Ok(xs.f_conv_transpose1d(&self.weight, Some(&self.bias), [self.stride], [self.padding], [0], 1, [1])?)
    }
}

/// `torch.nn.GroupNorm(num_groups, num_channels)` with ε = 1e-5: `weight` (C) = 1, `bias` (C) = 0.
#[derive(Debug)]
pub struct GroupNorm {
    /// γ, (C,).
    pub weight: Tensor,
    /// β, (C,).
    pub bias: Tensor,
    num_groups: i64,
}

impl GroupNorm {
    /// Creates the layer's parameters under `p`; `channels` must be divisible by `num_groups`.
    pub fn new(p: &Path, num_groups: i64, channels: i64) -> Result<Self, NnError> {
        positive("GroupNorm num_groups", num_groups)?;
        positive("GroupNorm num_channels", channels)?;
        if channels % num_groups != 0 {
            return Err(NnError::Config(format!(
                "GroupNorm at `{}`: num_channels {channels} is not divisible by num_groups {num_groups}",
                p.components().collect::<Vec<_>>().join(".")
            )));
        }
        Ok(Self { weight: p.f_ones("weight", &[channels])?, bias: p.f_zeros("bias", &[channels])?, num_groups })
    }

    /// # Shapes
    /// (B, C, T) → (B, C, T).
    pub fn forward(&self, xs: &Tensor) -> Result<Tensor, NnError> {
        Ok(xs.f_group_norm(self.num_groups, Some(&self.weight), Some(&self.bias), 1e-5, true)?)
    }
}

/// `torch.nn.LayerNorm(C)` over the last dimension with ε = 1e-5: `weight` (C) = 1, `bias` (C) = 0.
#[derive(Debug)]
pub struct LayerNorm {
    /// γ, (C,).
    pub weight: Tensor,
    /// β, (C,).
    pub bias: Tensor,
    dim: i64,
}

impl LayerNorm {
    /// Creates the layer's parameters under `p`.
    pub fn new(p: &Path, dim: i64) -> Result<Self, NnError> {
        positive("LayerNorm normalized_shape", dim)?;
        Ok(Self { weight: p.f_ones("weight", &[dim])?, bias: p.f_zeros("bias", &[dim])?, dim })
    }

    /// # Shapes
    /// (…, C) → (…, C).
    pub fn forward(&self, xs: &Tensor) -> Result<Tensor, NnError> {
        Ok(xs.f_layer_norm([self.dim], Some(&self.weight), Some(&self.bias), 1e-5, true)?)
    }
}

/// `torch.nn.Conv2d` (groups 1, dilation 1, zero padding, square kernel): `weight`
/// (out, in, k, k) and, when built with a bias, `bias` (out).
///
/// y[o, i, j] = b[o] + Σ_c Σ_{u,v} W[o, c, u, v] · x[c, s·i + u − p, s·j + v − p].
#[derive(Debug)]
pub struct Conv2d {
    /// (out, in, k, k).
    pub weight: Tensor,
    /// (out,), absent for `bias=False` convolutions (as in torchvision's ResNets).
    pub bias: Option<Tensor>,
    stride: i64,
    padding: i64,
}

impl Conv2d {
    /// Creates the layer's parameters under `p` with PyTorch's default init (weight and bias
    /// ~ U(−1/√fan_in, 1/√fan_in), fan_in = in·k²).
    pub fn new(p: &Path, in_ch: i64, out_ch: i64, kernel: i64, stride: i64, padding: i64, bias: bool) -> Result<Self, NnError> {
        Self::with_init(p, in_ch, out_ch, kernel, stride, padding, bias, uniform_bound(in_ch * kernel * kernel))
    }

    /// As [`Conv2d::new`] with another weight init (e.g. torchvision's kaiming-normal fan-out for
    /// ResNets); the bias, if any, keeps PyTorch's default.
    #[allow(clippy::too_many_arguments)]
    pub fn with_init(p: &Path, in_ch: i64, out_ch: i64, kernel: i64, stride: i64, padding: i64, bias: bool, weight_init: Init) -> Result<Self, NnError> {
        positive("Conv2d in_channels", in_ch)?;
        positive("Conv2d out_channels", out_ch)?;
        positive("Conv2d kernel_size", kernel)?;
        positive("Conv2d stride", stride)?;
        let bias = if bias { Some(p.f_var("bias", &[out_ch], uniform_bound(in_ch * kernel * kernel))?) } else { None };
        Ok(Self { weight: p.f_var("weight", &[out_ch, in_ch, kernel, kernel], weight_init)?, bias, stride, padding })
    }

    /// # Shapes
    /// (B, in, H, W) → (B, out, ⌊(H + 2p − k)/s⌋ + 1, ⌊(W + 2p − k)/s⌋ + 1).
    pub fn forward(&self, xs: &Tensor) -> Result<Tensor, NnError> {
        Ok(xs.f_conv2d(&self.weight, self.bias.as_ref(), [self.stride, self.stride], [self.padding, self.padding], [1, 1], 1)?)
    }
}
