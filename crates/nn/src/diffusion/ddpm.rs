//! One reverse step of DDPM (Ho et al., "Denoising Diffusion Probabilistic Models", 2020), with
//! the numerics of diffusers' `DDPMScheduler.step` (v0.27, `variance_type="fixed_small"`).
//!
//! With n inference steps out of N training steps, prev_t = t − N // n (current diffusers; the
//! 0.11 release that diffusion_policy pins used ᾱ[t−1] and β_t in the variance, which only
//! differs when n < N). With ᾱ_prev = ᾱ[prev_t] if prev_t ≥ 0 else 1:
//!
//! - β̄_t = 1 − ᾱ_t, β̄_prev = 1 − ᾱ_prev, α'_t = ᾱ_t / ᾱ_prev, β'_t = 1 − α'_t;
//! - x̂_0 = (x_t − √β̄_t·ε̂) / √ᾱ_t for epsilon prediction, or the model output for sample
//!   prediction; then clipped to [−r, r] when `clip_sample`;
//! - μ = (√ᾱ_prev·β'_t / β̄_t)·x̂_0 + (√α'_t·β̄_prev / β̄_t)·x_t (eq. 7 of Ho et al.);
//! - if t > 0: σ² = max(β̄_prev / β̄_t · β'_t, 1e-20) and x_prev = μ + σ·z, with z drawn from the
//!   noise source in the model output's shape and kind; at t = 0 nothing is drawn and x_prev = μ.
//!
//! Every scalar is a float32 computed from ᾱ (diffusers indexes a float32 tensor), so the
//! coefficients here are f32 arithmetic too.
use tch::Tensor;

use super::noise::NoiseSource;
use super::{DiffusionError, PredictionType, SchedulerConfig};

pub use diffpolicy_runtime::scheduler::fixed_small_variance;

/// One DDPM step x_t → x_{prev_t}.
///
/// # Shapes
/// - `model_output`, `sample`: the same shape (B, T, D) or any other; returns that shape.
pub(crate) fn step(
    cfg: &SchedulerConfig,
    alphas_cumprod: &[f32],
    model_output: &Tensor,
    t: i64,
    prev_t: i64,
    sample: &Tensor,
    noise: &mut dyn NoiseSource,
) -> Result<Tensor, DiffusionError> {
    let alpha_prod_t = alphas_cumprod[t as usize];
    let alpha_prod_t_prev = if prev_t >= 0 { alphas_cumprod[prev_t as usize] } else { 1.0f32 };
    let beta_prod_t = 1.0f32 - alpha_prod_t;
    let beta_prod_t_prev = 1.0f32 - alpha_prod_t_prev;
    let current_alpha_t = alpha_prod_t / alpha_prod_t_prev;
    let current_beta_t = 1.0f32 - current_alpha_t;

    let pred_original = match cfg.prediction_type {
        PredictionType::Epsilon => sample
            .f_sub(&model_output.f_mul_scalar(beta_prod_t.sqrt() as f64)?)?
            .f_div_scalar(alpha_prod_t.sqrt() as f64)?,
        PredictionType::Sample => model_output.shallow_clone(),
    };
    let pred_original = if cfg.clip_sample {
        pred_original.f_clamp(-cfg.clip_sample_range, cfg.clip_sample_range)?
    } else {
        pred_original
    };

    let pred_original_coeff = (alpha_prod_t_prev.sqrt() * current_beta_t) / beta_prod_t;
    let current_sample_coeff = current_alpha_t.sqrt() * beta_prod_t_prev / beta_prod_t;
    let mean = pred_original
        .f_mul_scalar(pred_original_coeff as f64)?
        .f_add(&sample.f_mul_scalar(current_sample_coeff as f64)?)?;

    if t > 0 {
        let z = noise.randn(&model_output.size(), model_output.kind(), model_output.device())?;
        let std = fixed_small_variance(alpha_prod_t, alpha_prod_t_prev).sqrt();
        Ok(mean.f_add(&z.f_mul_scalar(std as f64)?)?)
    } else {
        Ok(mean)
    }
}
