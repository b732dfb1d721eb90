//! Consistency Policy's student at inference (Prasad et al., RSS 2024; a CTM, Kim et al., ICLR
//! 2024), with the numerics of `diffpolicy-nn`'s `consistency::{edm, ctm}`:
//!
//! - preconditioning at σ (EDM, Karras et al. 2022) with σ₀ = σ_min (`boundary`) or 0:
//!   c_skip = σ_d²/((σ − σ₀)² + σ_d²), c_in = 1/√(σ² + σ_d²), c_out = (σ − σ₀)·c_in·σ_d, in f32;
//! - the network's time input c_noise(σ) = 250·ln(σ + 1e−44) (f32), for both t and the stop time s;
//! - the jump G(x, t, s) = (s/t)·x + (1 − s/t)·(c_skip(t)·x + c_out(t)·F(c_in(t)·x, c_noise(t), c_noise(s))),
//!   clamped to [−1, 1] when `clamp`;
//! - sampling: x ~ N(0, I) (× σ_max with `scale_initial_noise`), a = G(x, σ_max, σ_min), then for
//!   each σₖ of the chain a ← G(a + σₖ·ε, σₖ, σ_min); the chain's grid bins i map to
//!   σ(i) = (σ_max^{1/ρ} + i/(N − 1)·(σ_min^{1/ρ} − σ_max^{1/ρ}))^ρ, clamped (f64).
use serde::Deserialize;

use crate::error::{Result, RuntimeError};

/// `boundary` (σ₀ = σ_min) or `no_boundary` (σ₀ = 0) preconditioning.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
pub enum Scaling {
    #[serde(rename = "boundary")]
    Boundary,
    #[serde(rename = "no_boundary")]
    NoBoundary,
}

/// The `[policy.consistency.karras]` fields inference reads (all required: a training
/// checkpoint stores them all); the training-only ones are accepted and ignored.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct KarrasConfig {
    pub sigma_min: f64,
    pub sigma_max: f64,
    pub rho: f64,
    pub bins: i64,
    pub sigma_data: f64,
    pub scaling: Scaling,
    pub clamp: bool,
    pub scale_initial_noise: bool,
    #[serde(default)]
    pub p_mean: Option<f64>,
    #[serde(default)]
    pub p_std: Option<f64>,
    #[serde(default)]
    pub huber_delta: Option<f64>,
}

/// The re-noising levels after the first jump.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ChainTimes {
    /// Grid indices.
    Bins(Vec<i64>),
    /// σ values used directly.
    Sigmas(Vec<f64>),
}

/// `[policy.consistency.sampling]`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SamplingConfig {
    pub chain: ChainTimes,
}

/// `[policy.consistency]`: the student's parameterization and sampling; the teacher and the
/// distillation settings (training only) are accepted and ignored.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ConsistencyConfig {
    pub karras: KarrasConfig,
    pub sampling: SamplingConfig,
    #[serde(default)]
    pub teacher_checkpoint: Option<String>,
    #[serde(default)]
    pub teacher_ema: Option<bool>,
    #[serde(default)]
    pub distill: Option<toml::Value>,
}

impl KarrasConfig {
    fn validate(&self) -> Result<()> {
        let ok = [self.sigma_min, self.sigma_max, self.rho, self.sigma_data].iter().all(|v| v.is_finite())
            && self.sigma_min > 0.0
            && self.sigma_min < self.sigma_max
            && self.rho > 0.0
            && self.bins >= 2
            && self.sigma_data > 0.0;
        if ok {
            Ok(())
        } else {
            Err(RuntimeError::Config { key: "policy.consistency.karras".into(), message: format!("{self:?} is not a valid parameterization") })
        }
    }

    /// σ(i) on the grid, clamped to [σ_min, σ_max].
    pub fn sigma_at(&self, i: f64) -> f64 {
        let r = 1.0 / self.rho;
        let a = self.sigma_max.powf(r);
        let b = (self.sigma_min.powf(r) - a) / (self.bins - 1) as f64;
        (a + i * b).max(0.0).powf(self.rho).clamp(self.sigma_min, self.sigma_max)
    }

    /// (c_skip, c_out, c_in) at σ, in f32 as the tensor code computes them.
    pub fn scalings(&self, sigma: f32) -> (f32, f32, f32) {
        let sd = self.sigma_data as f32;
        let offset = match self.scaling {
            Scaling::Boundary => self.sigma_min as f32,
            Scaling::NoBoundary => 0.0,
        };
        let shifted = sigma - offset;
        let c_skip = (1.0 / (shifted * shifted + sd * sd)) * (sd * sd);
        let c_in = 1.0 / (sigma * sigma + sd * sd).sqrt();
        let c_out = shifted * c_in * sd;
        (c_skip, c_out, c_in)
    }
}

/// c_noise(σ) = 250·ln(σ + 1e−44) in f32.
pub fn time_input(sigma: f32) -> f32 {
    (sigma + 1e-44f32).ln() * 250.0
}

/// The student network F(x_in, c_noise(t), c_noise(s)) on (B, T, D_a) row-major inputs.
pub type StudentNet<'a> = dyn FnMut(&[f32], f32, f32) -> Result<Vec<f32>> + 'a;

/// The student's sampling, validated.
#[derive(Debug, Clone)]
pub struct Student {
    pub karras: KarrasConfig,
    /// The chain's σ values (empty: 1-step).
    pub chain: Vec<f64>,
}

impl Student {
    /// From the stored `[policy.consistency]` table.
    pub fn new(cfg: &ConsistencyConfig) -> Result<Self> {
        cfg.karras.validate()?;
        let k = &cfg.karras;
        let bad = |m: String| RuntimeError::Config { key: "policy.consistency.sampling.chain".into(), message: m };
        let chain = match &cfg.sampling.chain {
            ChainTimes::Bins(b) => b
                .iter()
                .map(|&i| if (0..k.bins).contains(&i) { Ok(k.sigma_at(i as f64)) } else { Err(bad(format!("bin {i} is outside [0, {}]", k.bins - 1))) })
                .collect::<Result<_>>()?,
            ChainTimes::Sigmas(s) => s
                .iter()
                .map(|&v| if v.is_finite() && v >= k.sigma_min && v <= k.sigma_max { Ok(v) } else { Err(bad(format!("σ {v} is outside [σ_min, σ_max]"))) })
                .collect::<Result<_>>()?,
        };
        Ok(Self { karras: cfg.karras.clone(), chain })
    }

    /// The chain for a call with `steps` network evaluations (0: the configured one; 1: none;
    /// else it must be 1 + the configured chain's length).
    pub fn chain_for(&self, steps: usize) -> Result<&[f64]> {
        match steps {
            0 => Ok(&self.chain),
            1 => Ok(&[]),
            n if n == 1 + self.chain.len() => Ok(&self.chain),
            n => Err(RuntimeError::Input(format!("the consistency policy samples in 1 or {} steps, not {n}", 1 + self.chain.len()))),
        }
    }

    /// The jump G(x, t, s) in place on `x`, given the network F(x_in, c_noise(t), c_noise(s)).
    pub fn jump(&self, x: &mut [f32], t: f32, s: f32, net: &mut StudentNet) -> Result<()> {
        let (c_skip, c_out, c_in) = self.karras.scalings(t);
        let x_in: Vec<f32> = x.iter().map(|v| v * c_in).collect();
        let f = net(&x_in, time_input(t), time_input(s))?;
        let ratio = s / t;
        let keep = 1.0 - ratio;
        for (xv, fv) in x.iter_mut().zip(&f) {
            let g = fv * c_out + *xv * c_skip;
            let out = *xv * ratio + g * keep;
            *xv = if self.karras.clamp { out.clamp(-1.0, 1.0) } else { out };
        }
        Ok(())
    }
}
