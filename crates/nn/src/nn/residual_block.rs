//! `ConditionalResidualBlock1D`: a two-conv residual block whose middle activation is modulated by
//! the conditioning vector through FiLM (Perez et al. 2018), as in Diffusion Policy (Chi et al. 2023).
//!
//! With c the conditioning vector (B, D) and e = Linear(Mish(c)) (the `cond_encoder`):
//! - h = Conv1dBlock₀(x)                               (`blocks.0`)
//! - FiLM with scale (`cond_predict_scale`): e is read as (B, 2, out, 1); γ = e[:, 0] (the first
//!   `out` outputs), β = e[:, 1]; h ← γ ⊙ h + β. Without scale: e is (B, out, 1), h ← h + e.
//! - h = Dropout_p(h) in training mode (p = 0 by default; Consistency Policy's student uses 0.2)
//! - h = Conv1dBlock₁(h)                               (`blocks.1`)
//! - y = h + R(x), where R = Conv1d(in, out, 1) (`residual_conv`) if in ≠ out, else identity.
//!
//! Parameter names: `blocks.{0,1}.block.{0,1}.*`, `cond_encoder.1.*` (index 0 is the Mish, 2 the
//! rearrange), `residual_conv.*`. Dropout has no parameters, so the names do not depend on it.
//!
//! The dropout's place (after FiLM, before the second conv block, as in the residual blocks of
//! DDPM/ADM U-Nets) is our reading of Consistency Policy's `diffusion_unet_with_dropout.py`, whose
//! source we could not consult: what is known of it is only "dropout_rate 0.2 inside the residual
//! blocks" (docs/CONSISTENCY.md).
use super::conv1d_block::Conv1dBlock;
use super::layers::{Conv1d, Linear};
use super::NnError;
use tch::nn::Path;
use tch::Tensor;

/// The FiLM-conditioned residual block.
#[derive(Debug)]
pub struct ConditionalResidualBlock1D {
    /// `blocks.0`, `blocks.1`.
    pub blocks: [Conv1dBlock; 2],
    /// `cond_encoder.1`: Linear(cond_dim, out or 2·out).
    pub cond_encoder: Linear,
    /// `residual_conv` when in ≠ out.
    pub residual_conv: Option<Conv1d>,
    out_channels: i64,
    cond_predict_scale: bool,
    /// Dropout probability before `blocks.1`, applied only in training mode.
    dropout: f64,
}

impl ConditionalResidualBlock1D {
    /// Creates the block under `p`.
    pub fn new(
        p: &Path,
        in_ch: i64,
        out_ch: i64,
        cond_dim: i64,
        kernel: i64,
        n_groups: i64,
        cond_predict_scale: bool,
    ) -> Result<Self, NnError> {
        let b = p / "blocks";
        let blocks = [
            Conv1dBlock::new(&(&b / "0"), in_ch, out_ch, kernel, n_groups)?,
            Conv1dBlock::new(&(&b / "1"), out_ch, out_ch, kernel, n_groups)?,
        ];
        let cond_channels = if cond_predict_scale { 2 * out_ch } else { out_ch };
        let cond_encoder = Linear::new(&(p / "cond_encoder" / "1"), cond_dim, cond_channels)?;
        let residual_conv = if in_ch != out_ch { Some(Conv1d::new(&(p / "residual_conv"), in_ch, out_ch, 1, 1, 0)?) } else { None };
        Ok(Self { blocks, cond_encoder, residual_conv, out_channels: out_ch, cond_predict_scale, dropout: 0.0 })
    }

    /// The block with dropout probability `p` before its second conv block (training mode only).
    pub fn with_dropout(self, p: f64) -> Self {
        Self { dropout: p, ..self }
    }

    /// The block's output channel count.
    pub fn out_channels(&self) -> i64 {
        self.out_channels
    }

    /// # Shapes
    /// x (B, in, T), cond (B, D) → (B, out, T).
    pub fn forward(&self, x: &Tensor, cond: &Tensor) -> Result<Tensor, NnError> {
        self.forward_activated(x, &cond.f_mish()?)
    }

    /// As [`forward`](Self::forward), with the `cond_encoder`'s leading Mish already applied to the
    /// conditioning vector: the U-Net computes Mish(cond) once and shares it across its blocks.
    ///
    /// # Shapes
    /// x (B, in, T), mish(cond) (B, D) → (B, out, T).
    pub fn forward_activated(&self, x: &Tensor, cond_act: &Tensor) -> Result<Tensor, NnError> {
        self.forward_activated_t(x, cond_act, false)
    }

    /// As [`forward_activated`](Self::forward_activated); with `train`, the dropout is active
    /// (PyTorch's training mode).
    ///
    /// # Shapes
    /// x (B, in, T), mish(cond) (B, D) → (B, out, T).
    pub fn forward_activated_t(&self, x: &Tensor, cond_act: &Tensor, train: bool) -> Result<Tensor, NnError> {
        let h = self.blocks[0].forward(x)?;
        // (B, C') → (B, C', 1), a view.
        let embed = self.cond_encoder.forward(cond_act)?.f_unsqueeze(-1)?;
        let h = if self.cond_predict_scale {
            // (B, 2·out, 1): rows [0, out) are the scale, [out, 2·out) the bias.
            let scale = embed.f_narrow(1, 0, self.out_channels)?;
            let bias = embed.f_narrow(1, self.out_channels, self.out_channels)?;
            // Same op order as the reference: scale·h, then + bias.
            h.f_mul(&scale)?.f_add(&bias)?
        } else {
            h.f_add(&embed)?
        };
        let h = if train && self.dropout > 0.0 { h.f_dropout(self.dropout, true)? } else { h };
        let h = self.blocks[1].forward(&h)?;
        match &self.residual_conv {
            Some(r) => Ok(h.f_add(&r.forward(x)?)?),
            None => Ok(h.f_add(x)?),
        }
    }
}
