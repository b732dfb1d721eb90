//! [`Scheduler`]: a validated [`SchedulerConfig`] with its precomputed β, α and ᾱ (float32), and
//! the operations a diffusion policy needs:
//!
//! - [`Scheduler::add_noise`]: x_t = √ᾱ_t·x_0 + √(1−ᾱ_t)·ε (forward process, Ho et al. 2020 eq. 4);
//! - [`Scheduler::timesteps`]: diffusers' "leading" spacing, [0, r, …, (n−1)·r] reversed plus
//!   `steps_offset`, with r = N // n;
//! - [`Scheduler::step`]: one DDPM or DDIM reverse step (see [`super::ddpm`], [`super::ddim`]);
//! - [`Scheduler::sample`]: the whole reverse loop from x_T;
//! - [`Scheduler::training_target`]: ε for epsilon prediction, x_0 for sample prediction.
//!
//! Following tch's convention, `f_*` methods return errors and their plain counterparts panic
//! with the same message.
use tch::{Kind, Tensor};

use super::config::{PredictionType, SamplerKind, SchedulerConfig};
use super::noise::NoiseSource;
use super::schedule::{alphas_and_cumprod, betas};
use super::{ddim, ddpm, DiffusionError};

/// A noise scheduler (DDPM or DDIM) with diffusers' numerics.
#[derive(Debug, Clone)]
pub struct Scheduler {
    cfg: SchedulerConfig,
    betas: Vec<f32>,
    alphas: Vec<f32>,
    alphas_cumprod: Vec<f32>,
    final_alpha_cumprod: f32,
}

impl Scheduler {
    /// Builds and validates a scheduler.
    ///
    /// # Errors
    /// An [`DiffusionError::InvalidConfig`] naming the field: zero training steps, a `linear` β
    /// outside (0, 1), a non-positive `clip_sample_range`, a negative or non-finite `eta` (or a
    /// non-zero one with DDPM), or a default `num_inference_steps` that is 0, exceeds
    /// `num_train_timesteps`, or with `steps_offset` reaches past the last training step.
    pub fn new(cfg: &SchedulerConfig) -> Result<Self, DiffusionError> {
        let betas = betas(cfg.beta_schedule, cfg.num_train_timesteps, cfg.beta_start, cfg.beta_end)?;
        if let Some((i, b)) = betas.iter().enumerate().find(|(_, b)| !(**b > 0.0 && **b < 1.0)) {
            return Err(DiffusionError::config("beta_end", format!("beta[{i}] = {b} is outside (0, 1)")));
        }
        if !(cfg.clip_sample_range.is_finite() && cfg.clip_sample_range > 0.0) {
            return Err(DiffusionError::config("clip_sample_range", format!("must be > 0, got {}", cfg.clip_sample_range)));
        }
        if !(cfg.eta.is_finite() && cfg.eta >= 0.0) {
            return Err(DiffusionError::config("eta", format!("must be finite and >= 0, got {}", cfg.eta)));
        }
        if cfg.sampler == SamplerKind::Ddpm && cfg.eta != 0.0 {
            return Err(DiffusionError::config("eta", format!("applies to the ddim sampler only; got {} with ddpm", cfg.eta)));
        }
        let (alphas, alphas_cumprod) = alphas_and_cumprod(&betas);
        let final_alpha_cumprod = if cfg.set_alpha_to_one { 1.0 } else { alphas_cumprod[0] };
        let s = Self { cfg: cfg.clone(), betas, alphas, alphas_cumprod, final_alpha_cumprod };
        if let Some(n) = cfg.num_inference_steps {
            s.check_inference_steps(n).map_err(|e| DiffusionError::config("num_inference_steps", e.to_string()))?;
        }
        Ok(s)
    }

    /// The configuration this scheduler was built from.
    pub fn config(&self) -> &SchedulerConfig {
        &self.cfg
    }

    /// N, the number of training timesteps.
    pub fn num_train_timesteps(&self) -> usize {
        self.cfg.num_train_timesteps
    }

    /// β_0..β_{N−1} (float32).
    pub fn betas(&self) -> &[f32] {
        &self.betas
    }

    /// α_t = 1 − β_t (float32).
    pub fn alphas(&self) -> &[f32] {
        &self.alphas
    }

    /// ᾱ_t = ∏_{s ≤ t} α_s (float32).
    pub fn alphas_cumprod(&self) -> &[f32] {
        &self.alphas_cumprod
    }

    /// DDIM's ᾱ_prev at the last step: 1 with `set_alpha_to_one`, else ᾱ_0.
    pub fn final_alpha_cumprod(&self) -> f32 {
        self.final_alpha_cumprod
    }

    fn check_inference_steps(&self, n: usize) -> Result<(), DiffusionError> {
        let big_n = self.cfg.num_train_timesteps;
        let err = |extra: String| DiffusionError::InferenceSteps { n, num_train_timesteps: big_n, extra };
        if n == 0 || n > big_n {
            return Err(err(String::new()));
        }
        let last = self.cfg.steps_offset + (n - 1) * (big_n / n);
        if last >= big_n {
            return Err(err(format!(
                "; with steps_offset {} the first timestep would be {last}, past the last training step {}",
                self.cfg.steps_offset,
                big_n - 1
            )));
        }
        Ok(())
    }

    /// The timesteps visited by an n-step reverse loop, in order ("leading" spacing).
    ///
    /// # Errors
    /// n = 0, n > N, or a first timestep ≥ N once `steps_offset` is added.
    pub fn f_timesteps(&self, num_inference_steps: usize) -> Result<Vec<i64>, DiffusionError> {
        self.check_inference_steps(num_inference_steps)?;
        let ratio = self.cfg.num_train_timesteps / num_inference_steps;
        Ok((0..num_inference_steps)
            .rev()
            .map(|i| (i * ratio + self.cfg.steps_offset) as i64)
            .collect())
    }

    /// [`Scheduler::f_timesteps`], panicking on an invalid step count.
    pub fn timesteps(&self, num_inference_steps: usize) -> Vec<i64> {
        self.f_timesteps(num_inference_steps).unwrap_or_else(|e| panic!("{e}"))
    }

    /// The timestep after t in an n-step loop: t − N // n (negative after the last step).
    pub fn prev_timestep(&self, t: i64, num_inference_steps: usize) -> i64 {
        t - (self.cfg.num_train_timesteps / num_inference_steps.max(1)) as i64
    }

    pub(super) fn alpha_prod_prev(&self, prev_t: i64) -> f32 {
        if prev_t >= 0 {
            self.alphas_cumprod[prev_t as usize]
        } else {
            match self.cfg.sampler {
                SamplerKind::Ddpm => 1.0,
                SamplerKind::Ddim => self.final_alpha_cumprod,
            }
        }
    }

    /// The per-step variance of the configured sampler at timestep t of an n-step loop
    /// (float32): DDPM's `fixed_small` σ² (floored at 1e-20), or DDIM's
    /// v = (1−ᾱ_prev)/(1−ᾱ_t)·(1 − ᾱ_t/ᾱ_prev) (so that σ_t = η·√v).
    ///
    /// # Errors
    /// t outside [0, N) or an invalid n.
    pub fn f_variance(&self, t: i64, num_inference_steps: usize) -> Result<f32, DiffusionError> {
        self.check_inference_steps(num_inference_steps)?;
        self.check_timestep(t)?;
        let a_t = self.alphas_cumprod[t as usize];
        let a_prev = self.alpha_prod_prev(self.prev_timestep(t, num_inference_steps));
        Ok(match self.cfg.sampler {
            SamplerKind::Ddpm => ddpm::fixed_small_variance(a_t, a_prev),
            SamplerKind::Ddim => ddim::ddim_variance(a_t, a_prev),
        })
    }

    fn check_timestep(&self, t: i64) -> Result<(), DiffusionError> {
        if t < 0 || t as u64 >= self.cfg.num_train_timesteps as u64 {
            return Err(DiffusionError::TimestepOutOfRange { t, num_train_timesteps: self.cfg.num_train_timesteps });
        }
        Ok(())
    }

    /// Forward diffusion: x_t = √ᾱ_t·x_0 + √(1−ᾱ_t)·ε, one timestep per leading index.
    ///
    /// ᾱ is cast to x_0's kind and device before √ (as diffusers' `add_noise` does).
    ///
    /// # Shapes
    /// - `x0`, `noise`: (B, ...), the same shape;
    /// - `timesteps`: (B,) integer (or a single timestep, 0-d or (1,)), each in [0, N);
    /// - returns: (B, ...).
    ///
    /// ```
    /// use diffpolicy_nn::diffusion::{Scheduler, SchedulerConfig};
    /// use tch::{Kind, Tensor};
    /// let s = Scheduler::new(&SchedulerConfig::default()).unwrap();
    /// let x0 = Tensor::ones([4, 16, 2], (Kind::Float, tch::Device::Cpu));
    /// let eps = Tensor::zeros([4, 16, 2], (Kind::Float, tch::Device::Cpu));
    /// let t = Tensor::from_slice(&[0i64, 10, 50, 99]);
    /// let xt = s.add_noise(&x0, &eps, &t);
    /// assert_eq!(xt.size(), vec![4, 16, 2]);
    /// ```
    pub fn f_add_noise(&self, x0: &Tensor, noise: &Tensor, timesteps: &Tensor) -> Result<Tensor, DiffusionError> {
        if x0.size() != noise.size() {
            return Err(DiffusionError::Shape { what: "add_noise noise", expected: format!("{:?} (as x0)", x0.size()), got: noise.size() });
        }
        if !matches!(timesteps.kind(), Kind::Int64 | Kind::Int | Kind::Int16 | Kind::Int8 | Kind::Uint8) {
            return Err(DiffusionError::Shape {
                what: "add_noise timesteps",
                expected: format!("an integer tensor (got kind {:?})", timesteps.kind()),
                got: timesteps.size(),
            });
        }
        let t = timesteps.f_flatten(0, -1)?.f_to_kind(Kind::Int64)?.f_to_device(tch::Device::Cpu)?;
        let n_t = t.size()[0];
        let batch = x0.size().first().copied().unwrap_or(1);
        if x0.dim() == 0 || !(n_t == batch || n_t == 1) {
            return Err(DiffusionError::Shape {
                what: "add_noise timesteps",
                expected: format!("({batch},) or a single timestep for x0 of shape {:?}", x0.size()),
                got: timesteps.size(),
            });
        }
        let ts = Vec::<i64>::try_from(&t)?;
        for &ti in &ts {
            self.check_timestep(ti)?;
        }
        let ac = Tensor::f_from_slice(&self.alphas_cumprod)?.f_to_kind(x0.kind())?.f_to_device(x0.device())?;
        let idx = t.f_to_device(x0.device())?;
        let ac_t = ac.f_index_select(0, &idx)?;
        let mut view = vec![n_t];
        view.extend(std::iter::repeat(1).take(x0.dim() - 1));
        let sqrt_alpha = ac_t.f_sqrt()?.f_reshape(&view)?;
        let sqrt_one_minus = ac_t.f_neg()?.f_add_scalar(1.0)?.f_sqrt()?.f_reshape(&view)?;
        Ok(sqrt_alpha.f_mul(x0)?.f_add(&sqrt_one_minus.f_mul(noise)?)?)
    }

    /// [`Scheduler::f_add_noise`], panicking on bad shapes or timesteps.
    pub fn add_noise(&self, x0: &Tensor, noise: &Tensor, timesteps: &Tensor) -> Tensor {
        self.f_add_noise(x0, noise, timesteps).unwrap_or_else(|e| panic!("{e}"))
    }

    /// One reverse step x_t → x_{t − N//n} of the configured sampler (`cfg.sampler`); noise is
    /// drawn from `noise` only where the sampler is stochastic (DDPM with t > 0; DDIM with η > 0).
    ///
    /// # Shapes
    /// - `model_output`, `sample`: the same shape, e.g. (B, T, D); returns that shape.
    ///
    /// # Errors
    /// Mismatched shapes, t outside [0, N), an invalid n, or a failing noise source.
    pub fn f_step(
        &self,
        model_output: &Tensor,
        t: i64,
        sample: &Tensor,
        num_inference_steps: usize,
        noise: &mut dyn NoiseSource,
    ) -> Result<Tensor, DiffusionError> {
        self.check_inference_steps(num_inference_steps)?;
        self.check_timestep(t)?;
        if model_output.size() != sample.size() {
            return Err(DiffusionError::Shape {
                what: "step model_output",
                expected: format!("{:?} (as sample)", sample.size()),
                got: model_output.size(),
            });
        }
        let prev_t = self.prev_timestep(t, num_inference_steps);
        match self.cfg.sampler {
            SamplerKind::Ddpm => ddpm::step(&self.cfg, &self.alphas_cumprod, model_output, t, prev_t, sample, noise),
            SamplerKind::Ddim => ddim::step(
                &self.cfg,
                &self.alphas_cumprod,
                self.final_alpha_cumprod,
                model_output,
                t,
                prev_t,
                sample,
                noise,
            ),
        }
    }

    /// [`Scheduler::f_step`], panicking on errors.
    pub fn step(
        &self,
        model_output: &Tensor,
        t: i64,
        sample: &Tensor,
        num_inference_steps: usize,
        noise: &mut dyn NoiseSource,
    ) -> Tensor {
        self.f_step(model_output, t, sample, num_inference_steps, noise).unwrap_or_else(|e| panic!("{e}"))
    }

    /// The full reverse loop from x_T over [`Scheduler::timesteps`]: at each t,
    /// `model(x_t, t)` returns ε̂ or x̂_0 (per `prediction_type`) and [`Scheduler::f_step`]
    /// moves to the next timestep. Gradient tracking is left to the caller (wrap in
    /// `tch::no_grad` for inference).
    ///
    /// # Shapes
    /// - `x_t`: (B, T, D) (any shape the model accepts); the model must return the same shape;
    /// - returns: x_0, the shape of `x_t`.
    pub fn sample(
        &self,
        x_t: Tensor,
        num_inference_steps: usize,
        model: &mut dyn FnMut(&Tensor, i64) -> anyhow::Result<Tensor>,
        noise: &mut dyn NoiseSource,
    ) -> anyhow::Result<Tensor> {
        let mut x = x_t;
        for t in self.f_timesteps(num_inference_steps)? {
            let out = model(&x, t)?;
            x = self.f_step(&out, t, &x, num_inference_steps, noise)?;
        }
        Ok(x)
    }

    /// What the network is trained to predict: the noise ε for epsilon prediction, x_0 for
    /// sample prediction.
    ///
    /// # Shapes
    /// - `x0`, `noise`: (B, T, D); returns one of them.
    pub fn training_target<'a>(&self, x0: &'a Tensor, noise: &'a Tensor) -> &'a Tensor {
        match self.cfg.prediction_type {
            PredictionType::Epsilon => noise,
            PredictionType::Sample => x0,
        }
    }
}
