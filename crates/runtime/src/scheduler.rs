//! The noise schedules and the reverse steps of DDPM (Ho et al. 2020) and DDIM (Song et al.,
//! ICLR 2021) with the numerics of diffusers' `DDPMScheduler` / `DDIMScheduler` (v0.27), on plain
//! f32 slices. `diffpolicy-nn` builds its tensor scheduler on the same config and schedule code
//! (it re-exports [`SchedulerConfig`] and uses [`betas`]), so the two engines cannot drift apart.
//!
//! - `squaredcos_cap_v2` (Nichol & Dhariwal 2021): β_i = min(1 − ᾱ(t_{i+1})/ᾱ(t_i), 0.999) with
//!   ᾱ(t) = cos²((t + 0.008)/1.008 · π/2), t_i = i/N, in f64, then cast to f32;
//!   `linear`: torch.linspace(β_start, β_end, N) in f32, bit for bit ([`linspace_f32`]);
//! - α_i = 1 − β_i (f32), ᾱ_i = ∏ α (accumulated in f64, stored as f32);
//! - timesteps: "leading" spacing, [(n−1)·r, …, r, 0] + `steps_offset`, r = N // n; prev = t − r;
//! - DDPM (`fixed_small`): x̂₀ from ε̂ (or the output for sample prediction), clipped to ±r when
//!   `clip_sample`; μ = (√ᾱ_prev·β'_t/β̄_t)·x̂₀ + (√α'_t·β̄_prev/β̄_t)·x_t with α'_t = ᾱ_t/ᾱ_prev,
//!   β'_t = 1 − α'_t, β̄ = 1 − ᾱ; plus σ·z for t > 0, σ² = max(β̄_prev/β̄_t·β'_t, 1e-20); ᾱ_prev = 1
//!   past the end;
//! - DDIM: x̂₀ and ε̂ as above (ε̂ not recomputed from the clipped x̂₀), σ_t = η·√v with
//!   v = (1−ᾱ_prev)/(1−ᾱ_t)·(1 − ᾱ_t/ᾱ_prev), x_prev = √ᾱ_prev·x̂₀ + √(1 − ᾱ_prev − σ_t²)·ε̂ (+ σ_t·z
//!   when η > 0); ᾱ_prev past the end is 1 with `set_alpha_to_one`, else ᾱ₀.
use serde::{Deserialize, Serialize};

use crate::error::{Result, RuntimeError};

/// The β schedule.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq)]
pub enum BetaSchedule {
    /// Nichol & Dhariwal's cosine schedule, capped at β = 0.999 (diffusion_policy's default).
    #[serde(rename = "squaredcos_cap_v2")]
    SquaredcosCapV2,
    /// Evenly spaced β from `beta_start` to `beta_end`.
    #[serde(rename = "linear")]
    Linear,
}

/// What the network predicts.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq)]
pub enum PredictionType {
    /// The noise ε.
    #[serde(rename = "epsilon")]
    Epsilon,
    /// The clean sample x₀.
    #[serde(rename = "sample")]
    Sample,
}

/// The reverse process.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq)]
pub enum SamplerKind {
    /// Ancestral DDPM sampling (stochastic).
    #[serde(rename = "ddpm")]
    Ddpm,
    /// DDIM (deterministic for η = 0).
    #[serde(rename = "ddim")]
    Ddim,
}

/// A noise scheduler's settings (`[policy.scheduler]`), with diffusers' names and
/// diffusion_policy's defaults (cosine schedule, 100 steps, epsilon, clipping at ±1).
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct SchedulerConfig {
    /// N, the number of training timesteps.
    pub num_train_timesteps: usize,
    pub beta_schedule: BetaSchedule,
    /// First β of the `linear` schedule.
    pub beta_start: f64,
    /// Last β of the `linear` schedule.
    pub beta_end: f64,
    pub prediction_type: PredictionType,
    /// Clip x̂₀ to ±`clip_sample_range` at every step.
    pub clip_sample: bool,
    pub clip_sample_range: f64,
    /// DDIM's ᾱ past the last step: 1 (true) or ᾱ₀.
    pub set_alpha_to_one: bool,
    /// Added to every inference timestep.
    pub steps_offset: usize,
    pub sampler: SamplerKind,
    /// The default number of inference steps (None: N).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub num_inference_steps: Option<usize>,
    /// DDIM's η (0: deterministic).
    pub eta: f64,
}

impl Default for SchedulerConfig {
    fn default() -> Self {
        Self {
            num_train_timesteps: 100,
            beta_schedule: BetaSchedule::SquaredcosCapV2,
            beta_start: 1e-4,
            beta_end: 0.02,
            prediction_type: PredictionType::Epsilon,
            clip_sample: true,
            clip_sample_range: 1.0,
            set_alpha_to_one: true,
            steps_offset: 0,
            sampler: SamplerKind::Ddpm,
            num_inference_steps: None,
            eta: 0.0,
        }
    }
}

impl SchedulerConfig {
    /// The inference steps used when none are asked for: `num_inference_steps`, else N.
    pub fn default_inference_steps(&self) -> usize {
        self.num_inference_steps.unwrap_or(self.num_train_timesteps)
    }
}

/// The largest β of the cosine schedule.
pub const MAX_BETA: f64 = 0.999;

fn config_err(key: &str, message: String) -> RuntimeError {
    RuntimeError::Config { key: key.to_string(), message }
}

/// torch.linspace(start, end, n) in f32, as libtorch's CPU kernel computes it: step = (end −
/// start)/(n − 1), then start + step·i for the first half and end − step·(n − 1 − i) for the
/// second, each a fused multiply-add (the kernel's AVX2 / AVX-512 builds contract them; a test in
/// `diffpolicy-nn` checks the values bit for bit against libtorch).
pub fn linspace_f32(start: f32, end: f32, n: usize) -> Vec<f32> {
    if n == 1 {
        return vec![start];
    }
    let step = (end - start) / (n - 1) as f32;
    let half = n / 2;
    (0..n).map(|i| if i < half { step.mul_add(i as f32, start) } else { (-step).mul_add((n - i - 1) as f32, end) }).collect()
}

/// β_0 … β_{N−1} (f32).
///
/// # Errors
/// N = 0, or a `linear` endpoint outside (0, 1], naming the field.
pub fn betas(schedule: BetaSchedule, num_train_timesteps: usize, beta_start: f64, beta_end: f64) -> Result<Vec<f32>> {
    let n = num_train_timesteps;
    if n == 0 {
        return Err(config_err("num_train_timesteps", "must be at least 1".into()));
    }
    match schedule {
        BetaSchedule::SquaredcosCapV2 => {
            let alpha_bar = |t: f64| ((t + 0.008) / 1.008 * std::f64::consts::PI / 2.0).cos().powi(2);
            Ok((0..n)
                .map(|i| {
                    let (t1, t2) = (i as f64 / n as f64, (i + 1) as f64 / n as f64);
                    (1.0 - alpha_bar(t2) / alpha_bar(t1)).min(MAX_BETA) as f32
                })
                .collect())
        }
        BetaSchedule::Linear => {
            for (field, v) in [("beta_start", beta_start), ("beta_end", beta_end)] {
                if !(v > 0.0 && v <= 1.0) {
                    return Err(config_err(field, format!("must be in (0, 1] for the linear schedule, got {v}")));
                }
            }
            Ok(linspace_f32(beta_start as f32, beta_end as f32, n))
        }
    }
}

/// α = 1 − β (f32) and ᾱ = cumulative product (accumulated in f64, as f32).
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

/// DDPM's `fixed_small` variance max((1 − ᾱ_prev)/(1 − ᾱ_t)·(1 − ᾱ_t/ᾱ_prev), 1e-20), f32.
pub fn fixed_small_variance(alpha_prod_t: f32, alpha_prod_t_prev: f32) -> f32 {
    let current_beta_t = 1.0f32 - alpha_prod_t / alpha_prod_t_prev;
    ((1.0f32 - alpha_prod_t_prev) / (1.0f32 - alpha_prod_t) * current_beta_t).max(1e-20f32)
}

/// DDIM's v = (1 − ᾱ_prev)/(1 − ᾱ_t)·(1 − ᾱ_t/ᾱ_prev), f32.
pub fn ddim_variance(alpha_prod_t: f32, alpha_prod_t_prev: f32) -> f32 {
    ((1.0f32 - alpha_prod_t_prev) / (1.0f32 - alpha_prod_t)) * (1.0f32 - alpha_prod_t / alpha_prod_t_prev)
}

/// A validated scheduler with its ᾱ, stepping f32 slices.
#[derive(Debug, Clone)]
pub struct Scheduler {
    cfg: SchedulerConfig,
    alphas_cumprod: Vec<f32>,
    final_alpha_cumprod: f32,
}

impl Scheduler {
    /// Builds the schedule; refuses what the tensor scheduler refuses (naming the field).
    pub fn new(cfg: &SchedulerConfig) -> Result<Self> {
        let betas = betas(cfg.beta_schedule, cfg.num_train_timesteps, cfg.beta_start, cfg.beta_end)?;
        if let Some((i, b)) = betas.iter().enumerate().find(|(_, b)| !(**b > 0.0 && **b < 1.0)) {
            return Err(config_err("beta_end", format!("beta[{i}] = {b} is outside (0, 1)")));
        }
        if !(cfg.clip_sample_range.is_finite() && cfg.clip_sample_range > 0.0) {
            return Err(config_err("clip_sample_range", format!("must be > 0, got {}", cfg.clip_sample_range)));
        }
        if !(cfg.eta.is_finite() && cfg.eta >= 0.0) || (cfg.sampler == SamplerKind::Ddpm && cfg.eta != 0.0) {
            return Err(config_err("eta", format!("must be finite, >= 0, and 0 for ddpm; got {}", cfg.eta)));
        }
        let (_, alphas_cumprod) = alphas_and_cumprod(&betas);
        let final_alpha_cumprod = if cfg.set_alpha_to_one { 1.0 } else { alphas_cumprod[0] };
        Ok(Self { cfg: cfg.clone(), alphas_cumprod, final_alpha_cumprod })
    }

    /// The settings.
    pub fn config(&self) -> &SchedulerConfig {
        &self.cfg
    }

    /// ᾱ_t.
    pub fn alphas_cumprod(&self) -> &[f32] {
        &self.alphas_cumprod
    }

    /// The timesteps of an n-step loop ("leading" spacing), checked.
    pub fn timesteps(&self, n: usize) -> Result<Vec<i64>> {
        let big_n = self.cfg.num_train_timesteps;
        if n == 0 || n > big_n || self.cfg.steps_offset + (n - 1) * (big_n / n) >= big_n {
            return Err(config_err(
                "num_inference_steps",
                format!("{n} steps do not fit {big_n} training steps with steps_offset {}", self.cfg.steps_offset),
            ));
        }
        let r = big_n / n;
        Ok((0..n).rev().map(|i| (i * r + self.cfg.steps_offset) as i64).collect())
    }

    /// One reverse step x_t → x_prev in place on `sample`, from the model output. `noise` gives
    /// z (the sample's length) when the step draws one (DDPM for t > 0, DDIM with η > 0).
    pub fn step(&self, model_output: &[f32], t: i64, n: usize, sample: &mut [f32], noise: &mut dyn FnMut(&mut [f32])) {
        let r = (self.cfg.num_train_timesteps / n.max(1)) as i64;
        let prev = t - r;
        let a_t = self.alphas_cumprod[t as usize];
        let ddpm = self.cfg.sampler == SamplerKind::Ddpm;
        let a_prev = if prev >= 0 {
            self.alphas_cumprod[prev as usize]
        } else if ddpm {
            1.0
        } else {
            self.final_alpha_cumprod
        };
        let b_t = 1.0f32 - a_t;
        let (sa, sb) = (a_t.sqrt(), b_t.sqrt());
        let clip = self.cfg.clip_sample.then_some(self.cfg.clip_sample_range as f32);
        let eps_pred = self.cfg.prediction_type == PredictionType::Epsilon;
        // x̂₀ and ε̂ with the tensor code's operation order: (x − c·o) / d.
        let x0_eps = |x: f32, o: f32| -> (f32, f32) {
            let (x0, eps) = if eps_pred { ((x - o * sb) / sa, o) } else { (o, (x - o * sa) / sb) };
            (clip.map_or(x0, |c| x0.clamp(-c, c)), eps)
        };
        if ddpm {
            let b_prev = 1.0f32 - a_prev;
            let cur_a = a_t / a_prev;
            let cur_b = 1.0f32 - cur_a;
            let c0 = (a_prev.sqrt() * cur_b) / b_t;
            let cx = cur_a.sqrt() * b_prev / b_t;
            for (x, &o) in sample.iter_mut().zip(model_output) {
                let (x0, _) = x0_eps(*x, o);
                *x = x0 * c0 + *x * cx;
            }
            if t > 0 {
                let std = fixed_small_variance(a_t, a_prev).sqrt();
                self.add_noise(sample, std, noise);
            }
        } else {
            let std = self.cfg.eta as f32 * ddim_variance(a_t, a_prev).sqrt();
            let dir = (1.0f32 - a_prev - std * std).max(0.0).sqrt();
            let sp = a_prev.sqrt();
            for (x, &o) in sample.iter_mut().zip(model_output) {
                let (x0, eps) = x0_eps(*x, o);
                *x = x0 * sp + eps * dir;
            }
            if self.cfg.eta > 0.0 {
                self.add_noise(sample, std, noise);
            }
        }
    }

    fn add_noise(&self, sample: &mut [f32], std: f32, noise: &mut dyn FnMut(&mut [f32])) {
        let mut z = vec![0.0f32; sample.len()];
        noise(&mut z);
        sample.iter_mut().zip(&z).for_each(|(x, z)| *x += z * std);
    }
}
