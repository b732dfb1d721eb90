//! Test fixtures shared by the consistency tests: the reference parameterizations and closed-form
//! "networks" for data that is a single point x₀, where the EDM denoiser is D(x, σ) = x₀ and the
//! exact student jump is G(x, t, s) = x₀ + (s/t)·(x − x₀) (Karras et al. 2022; Kim et al. 2024).
use tch::Tensor;

use super::edm::{Karras, KarrasConfig, Scaling, TIME_INPUT_SCALE};
use super::per_sample;
use crate::nn::ConditionalUnet1DConfig;

/// The reference parameterization (`boundary` scaling).
pub fn karras() -> Karras {
    Karras::new(&KarrasConfig::default()).unwrap()
}

/// EDM's own preconditioning (`no_boundary`).
pub fn no_boundary() -> Karras {
    Karras::new(&KarrasConfig { scaling: Scaling::NoBoundary, ..KarrasConfig::default() }).unwrap()
}

/// A data point x₀ and a starting x, both (2, 2, 1).
pub fn point_and_start() -> (Tensor, Tensor) {
    let x0 = Tensor::from_slice(&[0.25f32, -0.5, 0.9, 0.0]).reshape([2, 2, 1]);
    let x = Tensor::from_slice(&[1.0f32, -1.0, 0.5, 2.0]).reshape([2, 2, 1]);
    (x0, x)
}

/// A network F that makes D(x, σ) = x₀ exactly: σ recovered from the time input, x from
/// c_in·x, then F = (x₀ − c_skip·x)/c_out (0 where c_out = 0, at σ_min with `boundary`).
///
/// # Shapes
/// (B, T, D) and (B,) ↦ (B, T, D), with `x0` (B, T, D).
pub fn exact_net<'a>(k: &'a Karras, x0: &'a Tensor) -> impl FnMut(&Tensor, &Tensor) -> anyhow::Result<Tensor> + 'a {
    move |xin: &Tensor, tin: &Tensor| {
        let sigma = tin.f_div_scalar(TIME_INPUT_SCALE)?.f_exp()?;
        let c = k.scalings(&sigma)?;
        let x = xin.f_div(&per_sample(&c.c_in, xin)?)?;
        let c_out = per_sample(&c.c_out, xin)?;
        let safe = c_out.f_abs()?.f_clamp_min(1e-12)?;
        let f = x0.f_sub(&x.f_mul(&per_sample(&c.c_skip, xin)?)?)?.f_div(&safe)?;
        Ok(f.f_mul(&c_out.f_abs()?.f_gt(1e-12)?.f_to_kind(f.kind())?)?)
    }
}

/// A student F with g = x₀ at every t (the exact jump for single-point data), from
/// [`exact_net`]; the stop time is not needed.
///
/// # Shapes
/// (B, T, D), (B,) and (B,) ↦ (B, T, D).
pub fn exact_student<'a>(k: &'a Karras, x0: &'a Tensor) -> impl FnMut(&Tensor, &Tensor, &Tensor) -> anyhow::Result<Tensor> + 'a {
    let mut f = exact_net(k, x0);
    move |xin: &Tensor, tin: &Tensor, _sin: &Tensor| f(xin, tin)
}

/// A tiny FiLM-scale U-Net config for (B, T, 2) actions, T divisible by 2, with a `global`-wide
/// condition: step embedding 8, down_dims [8, 16].
pub fn tiny_unet(global: i64) -> ConditionalUnet1DConfig {
    ConditionalUnet1DConfig {
        diffusion_step_embed_dim: 8,
        down_dims: vec![8, 16],
        cond_predict_scale: true,
        ..ConditionalUnet1DConfig::new(2, Some(global))
    }
}
