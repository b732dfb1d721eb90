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
//! - `linear`: `torch.linspace(beta_start, beta_end, N, dtype=float32)`, computed as libtorch's
//!   CPU kernel does (checked against it by a test below).
//!
//! α and ᾱ are then computed in float32 (`1.0 - betas`, `torch.cumprod`), as diffusers does:
//! every later scalar of the samplers is a float32 value derived from these arrays.
use super::DiffusionError;
use diffpolicy_runtime::RuntimeError;

// One definition for both engines: the tch-free runtime's (see its `scheduler` module).
pub use diffpolicy_runtime::scheduler::{alphas_and_cumprod, BetaSchedule, MAX_BETA};

/// β_0 … β_{N−1} as float32 (the runtime's [`diffpolicy_runtime::scheduler::betas`], with the
/// errors of this module).
///
/// # Errors
/// N = 0, or a `linear` endpoint outside (0, 1], naming the field.
pub fn betas(schedule: BetaSchedule, num_train_timesteps: usize, beta_start: f64, beta_end: f64) -> Result<Vec<f32>, DiffusionError> {
    diffpolicy_runtime::scheduler::betas(schedule, num_train_timesteps, beta_start, beta_end).map_err(|e| match e {
        RuntimeError::Config { key, message } => DiffusionError::config(&key, message),
        other => DiffusionError::config("beta_schedule", other.to_string()),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_linear_schedule_is_libtorchs_linspace_bit_for_bit() {
        for &(start, end, n) in &[(1e-4, 0.02, 1000usize), (1e-4, 0.02, 100), (0.0001, 0.012, 50), (0.00085, 0.012, 1000), (0.1, 0.2, 2), (0.5, 0.5, 1), (1e-4, 0.02, 17)] {
            let ours = betas(BetaSchedule::Linear, n, start, end).unwrap();
            let t = tch::Tensor::linspace(start, end, n as i64, (tch::Kind::Float, tch::Device::Cpu));
            let torch = Vec::<f32>::try_from(&t).unwrap();
            let diff: Vec<usize> = (0..n).filter(|&i| ours[i].to_bits() != torch[i].to_bits()).collect();
            assert!(diff.is_empty(), "linspace({start}, {end}, {n}) differs at {} indices, first {:?}: {} vs {}", diff.len(), diff.first(), ours[diff[0]], torch[diff[0]]);
        }
    }
}
