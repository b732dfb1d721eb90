//! Beta (noise-variance) schedules and their cumulative products.
//!
//! A forward diffusion (Ho et al., "Denoising Diffusion Probabilistic Models", 2020) adds noise
//! with variance β_t at step t, so that q(x_t | x_0) = N(√ᾱ_t·x_0, (1 − ᾱ_t)·I) with
//! α_t = 1 − β_t and ᾱ_t = ∏_{s ≤ t} α_s.
//!
//! Two schedules, with diffusers' exact numerics (`DDPMScheduler.__init__`,
//! `betas_for_alpha_bar` in `diffusers/schedulers/scheduling_ddpm.py`, v0.27):
//! - `squaredcos_cap_v2` (Nichol & Dhariwal, "Improved DDPM", 2021): with
//!   ᾱ(τ) = cos²(((τ + 0.008) / 1.008)·π/2), β_i = min(1 − ᾱ((i+1)/N) / ᾱ(i/N), 0.999).
//!   diffusers computes this in Python floats (f64) and stores the result as float32; so do we.
//!   `beta_start`/`beta_end` are ignored.
//! - `linear`: `torch.linspace(beta_start, beta_end, N, dtype=float32)` (computed by libtorch).
//!
//! α and ᾱ are then computed in float32 (`1.0 - betas`, `torch.cumprod`), as diffusers does:
//! every later scalar of the samplers is a float32 value derived from these arrays.
use serde::{Deserialize, Serialize};

use super::DiffusionError;

/// Which β schedule to build.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq)]
pub enum BetaSchedule {
    /// Cosine ᾱ schedule of Improved DDPM, β capped at 0.999 (diffusers' `squaredcos_cap_v2`).
    #[serde(rename = "squaredcos_cap_v2")]
    SquaredcosCapV2,
    /// β evenly spaced from `beta_start` to `beta_end` (diffusers' `linear`).
    #[serde(rename = "linear")]
    Linear,
}

/// The largest β that `squaredcos_cap_v2` allows (diffusers' `max_beta`).
pub const MAX_BETA: f64 = 0.999;

/// β_0..β_{N−1} as float32, exactly as diffusers builds them.
///
/// # Errors
/// `num_train_timesteps == 0`, or (for `linear`) a β outside (0, 1].
pub fn betas(
    schedule: BetaSchedule,
    num_train_timesteps: usize,
    beta_start: f64,
    beta_end: f64,
) -> Result<Vec<f32>, DiffusionError> {
    if num_train_timesteps == 0 {
        return Err(DiffusionError::config("num_train_timesteps", "must be at least 1"));
    }
    let n = num_train_timesteps;
    match schedule {
        BetaSchedule::SquaredcosCapV2 => {
            let alpha_bar = |t: f64| ((t + 0.008) / 1.008 * std::f64::consts::PI / 2.0).cos().powi(2);
            Ok((0..n)
                .map(|i| {
                    let t1 = i as f64 / n as f64;
                    let t2 = (i + 1) as f64 / n as f64;
                    (1.0 - alpha_bar(t2) / alpha_bar(t1)).min(MAX_BETA) as f32
                })
                .collect())
        }
        BetaSchedule::Linear => {
            for (field, v) in [("beta_start", beta_start), ("beta_end", beta_end)] {
                if !(v > 0.0 && v <= 1.0) {
                    return Err(DiffusionError::config(field, format!("must be in (0, 1] for the linear schedule, got {v}")));
                }
            }
            // libtorch's own linspace (its vectorized CPU kernel rounds differently from a scalar
            // formula), so the values are bit-identical to diffusers'.
            let t = tch::Tensor::f_linspace(beta_start, beta_end, n as i64, (tch::Kind::Float, tch::Device::Cpu))?;
            Ok(Vec::<f32>::try_from(&t)?)
        }
    }
}

/// α_t = 1 − β_t (float32) and ᾱ_t = ∏_{s ≤ t} α_s, stored as float32.
///
/// The product runs sequentially with a float64 accumulator, as `torch.cumprod` does on CPU
/// (`at::acc_type<float, false>` is `double`), each partial product rounded to float32 on store.
pub fn alphas_and_cumprod(betas: &[f32]) -> (Vec<f32>, Vec<f32>) {
    let alphas: Vec<f32> = betas.iter().map(|b| 1.0f32 - b).collect();
    let mut acc = 1.0f64;
    let cumprod = alphas
        .iter()
        .map(|&a| {
            acc *= a as f64;
            acc as f32
        })
        .collect();
    (alphas, cumprod)
}
