//! One reverse step of DDIM (Song, Meng & Ermon, "Denoising Diffusion Implicit Models", ICLR
//! 2021, eq. 12), with the numerics of diffusers' `DDIMScheduler.step` (v0.27).
//!
//! With prev = t − N // n and ᾱ_prev = ᾱ[prev] if prev ≥ 0 else `final_alpha_cumprod`
//! (1 when `set_alpha_to_one`, else ᾱ_0):
//!
//! - epsilon prediction: x̂_0 = (x_t − √(1−ᾱ_t)·ε̂) / √ᾱ_t, ε̂ = model output;
//!   sample prediction:  x̂_0 = model output, ε̂ = (x_t − √ᾱ_t·x̂_0) / √(1−ᾱ_t);
//! - x̂_0 is clipped to [−r, r] when `clip_sample`; ε̂ is **not** recomputed from the clipped x̂_0
//!   (diffusers' default `use_clipped_model_output=False`);
//! - σ_t = η·√v with v = (1−ᾱ_prev)/(1−ᾱ_t)·(1 − ᾱ_t/ᾱ_prev) (eq. 16);
//! - x_prev = √ᾱ_prev·x̂_0 + √(1 − ᾱ_prev − σ_t²)·ε̂, plus σ_t·z when η > 0 (z drawn in the model
//!   output's shape and kind, at every step including the last one, as diffusers does).
//!
//! One deviation: where rounding makes 1 − ᾱ_prev − σ_t² slightly negative (only possible for
//! η ≥ 1), it is taken as 0 instead of giving NaN.
use tch::Tensor;

use super::noise::NoiseSource;
use super::{DiffusionError, PredictionType, SchedulerConfig};

pub use diffpolicy_runtime::scheduler::ddim_variance;

/// One DDIM step x_t → x_prev.
///
/// # Shapes
/// - `model_output`, `sample`: the same shape (B, T, D) or any other; returns that shape.
#[allow(clippy::too_many_arguments)]
pub(crate) fn step(
    cfg: &SchedulerConfig,
    alphas_cumprod: &[f32],
    final_alpha_cumprod: f32,
    model_output: &Tensor,
    t: i64,
    prev_t: i64,
    sample: &Tensor,
    noise: &mut dyn NoiseSource,
) -> Result<Tensor, DiffusionError> {
    let alpha_prod_t = alphas_cumprod[t as usize];
    let alpha_prod_t_prev = if prev_t >= 0 { alphas_cumprod[prev_t as usize] } else { final_alpha_cumprod };
    let beta_prod_t = 1.0f32 - alpha_prod_t;

    let (pred_original, pred_epsilon) = match cfg.prediction_type {
        PredictionType::Epsilon => {
            let x0 = sample
                .f_sub(&model_output.f_mul_scalar(beta_prod_t.sqrt() as f64)?)?
                .f_div_scalar(alpha_prod_t.sqrt() as f64)?;
            (x0, model_output.shallow_clone())
        }
        PredictionType::Sample => {
            let eps = sample
                .f_sub(&model_output.f_mul_scalar(alpha_prod_t.sqrt() as f64)?)?
                .f_div_scalar(beta_prod_t.sqrt() as f64)?;
            (model_output.shallow_clone(), eps)
        }
    };
    let pred_original = if cfg.clip_sample {
        pred_original.f_clamp(-cfg.clip_sample_range, cfg.clip_sample_range)?
    } else {
        pred_original
    };

    let variance = ddim_variance(alpha_prod_t, alpha_prod_t_prev);
    let std_dev_t = cfg.eta as f32 * variance.sqrt();
    let direction_coeff = (1.0f32 - alpha_prod_t_prev - std_dev_t * std_dev_t).max(0.0).sqrt();
    let prev_sample = pred_original
        .f_mul_scalar(alpha_prod_t_prev.sqrt() as f64)?
        .f_add(&pred_epsilon.f_mul_scalar(direction_coeff as f64)?)?;

    if cfg.eta > 0.0 {
        let z = noise.randn(&model_output.size(), model_output.kind(), model_output.device())?;
        Ok(prev_sample.f_add(&z.f_mul_scalar(std_dev_t as f64)?)?)
    } else {
        Ok(prev_sample)
    }
}
