//! EDM (Karras et al., "Elucidating the Design Space of Diffusion-Based Generative Models",
//! NeurIPS 2022) as the Consistency Policy teacher uses it (Prasad et al., RSS 2024,
//! `diffusion.py::Karras_Scheduler`; docs/CONSISTENCY.md).
//!
//! - **Noising** (variance exploding): x_σ = x₀ + σ·ε, ε ~ N(0, I).
//! - **σ grid** (EDM eq. 5), bins N = 80, ρ = 7, σ_min = 0.02, σ_max = 80: for a bin index i,
//!   σ(i) = (σ_max^{1/ρ} + i/(N−1)·(σ_min^{1/ρ} − σ_max^{1/ρ}))^ρ, clamped to [σ_min, σ_max].
//!   Index 0 is σ_max and index N−1 is σ_min (noise decreases with the index); index N, which
//!   the student's stop-time draw can reach, clamps to σ_min.
//! - **Preconditioning** (EDM Table 1, σ_data = 0.5), with σ₀ = σ_min for the reference's
//!   `boundary` scaling and σ₀ = 0 for `no_boundary`:
//!   c_skip = σ_d² / ((σ − σ₀)² + σ_d²), c_out = (σ − σ₀)·σ_d / √(σ² + σ_d²),
//!   c_in = 1 / √(σ² + σ_d²). With `boundary`, c_skip(σ_min) = 1 and c_out(σ_min) = 0, so
//!   D(x, σ_min) = x: the consistency models' boundary condition (Song et al., ICML 2023).
//! - **Denoiser**: D(x, σ) = c_skip·x + c_out·F(c_in·x, c_noise(σ)), with the network time input
//!   c_noise(σ) = 1000 · ¼·ln(σ + 1e−44) = 250·ln(σ + 1e−44): EDM's ¼·ln σ, scaled by 1000 as the
//!   reference does, so that it spans the DDPM-like range the sinusoidal step embedding expects.
//! - **Training** (EDM §5): ln σ ~ N(P_mean = −1.2, P_std = 1.2); the loss is the weighted
//!   λ(σ)·ℓ(D(x₀ + σε, σ), x₀) with Karras's λ(σ) = (σ² + σ_d²)/(σ·σ_d)² and ℓ the reference's
//!   pseudo-Huber ([`super::loss`]; δ = 0.00054·√(T·D) by default, as its configs).
//! - **Sampling**: the probability-flow ODE dx/dσ = (x − D(x, σ))/σ, solved with Heun's second
//!   order method (EDM Alg. 1, without stochastic churn) over the N − 1 intervals of the grid,
//!   from σ_max to σ_min. As the reference, every D is clamped to [−1, 1] at inference, and the
//!   final sample is clamped too. Also as the reference (a quirk, docs/CONSISTENCY.md), the initial
//!   sample is N(0, I), **not** N(0, σ_max²·I), unless `scale_initial_noise` is set.
use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};

use super::loss::{ict_delta, pseudo_huber};
use super::{per_batch, per_sample, Denoiser, Network};
use crate::diffusion::NoiseSource;

/// The network time input c_noise(σ) = TIME_INPUT_SCALE·ln(σ + 1e−44): the reference's
/// 1000 · 0.25.
pub const TIME_INPUT_SCALE: f64 = 250.0;

/// Which preconditioning `c_skip`/`c_out` use (the reference's `scaling`).
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Scaling {
    /// σ₀ = σ_min: D(x, σ_min) = x exactly (the reference's default, and the student's).
    #[default]
    #[serde(rename = "boundary")]
    Boundary,
    /// σ₀ = 0: EDM's own preconditioning.
    #[serde(rename = "no_boundary")]
    NoBoundary,
}

/// The EDM parameterization. Defaults are the reference's (`configs/edm_square.yaml`).
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct KarrasConfig {
    /// σ_min (`time_min`), the grid's last σ (default 0.02).
    pub sigma_min: f64,
    /// σ_max (`time_max`), the grid's first σ (default 80).
    pub sigma_max: f64,
    /// ρ, the grid's curvature (default 7).
    pub rho: f64,
    /// N, the number of grid points (default 80).
    pub bins: i64,
    /// σ_data (`data_std`) of the preconditioning (default 0.5).
    pub sigma_data: f64,
    /// `boundary` (default) or `no_boundary` preconditioning.
    pub scaling: Scaling,
    /// Mean of ln σ in the training draw (default −1.2).
    pub p_mean: f64,
    /// Standard deviation of ln σ in the training draw (default 1.2).
    pub p_std: f64,
    /// The pseudo-Huber δ of every loss computed with this parameterization: −1 (the default, as
    /// the reference's configs) means iCT's 0.00054·√(T·D); 0 is the weighted MSE.
    pub huber_delta: f64,
    /// Clamp D and the samples to [−1, 1] at inference (default true).
    pub clamp: bool,
    /// Start sampling from N(0, σ_max²·I) as EDM does, instead of the reference's N(0, I)
    /// (default false).
    pub scale_initial_noise: bool,
}

impl Default for KarrasConfig {
    fn default() -> Self {
        Self {
            sigma_min: 0.02,
            sigma_max: 80.0,
            rho: 7.0,
            bins: 80,
            sigma_data: 0.5,
            scaling: Scaling::Boundary,
            p_mean: -1.2,
            p_std: 1.2,
            huber_delta: -1.0,
            clamp: true,
            scale_initial_noise: false,
        }
    }
}

impl KarrasConfig {
    /// Checks the ranges: 0 < σ_min < σ_max, ρ > 0, N ≥ 2, σ_data > 0, P_std ≥ 0, δ = −1 or ≥ 0,
    /// all finite.
    pub fn validate(&self) -> anyhow::Result<()> {
        let finite = [self.sigma_min, self.sigma_max, self.rho, self.sigma_data, self.p_mean, self.p_std, self.huber_delta];
        if finite.iter().any(|v| !v.is_finite()) {
            anyhow::bail!("karras config: every number must be finite, got {self:?}");
        }
        if !(self.sigma_min > 0.0 && self.sigma_min < self.sigma_max) {
            anyhow::bail!("karras config: need 0 < sigma_min < sigma_max, got {} and {}", self.sigma_min, self.sigma_max);
        }
        if self.rho <= 0.0 {
            anyhow::bail!("karras config: rho must be > 0, got {}", self.rho);
        }
        if self.bins < 2 {
            anyhow::bail!("karras config: bins must be >= 2, got {}", self.bins);
        }
        if self.sigma_data <= 0.0 {
            anyhow::bail!("karras config: sigma_data must be > 0, got {}", self.sigma_data);
        }
        if self.p_std < 0.0 {
            anyhow::bail!("karras config: p_std must be >= 0, got {}", self.p_std);
        }
        if !(self.huber_delta == -1.0 || self.huber_delta >= 0.0) {
            anyhow::bail!("karras config: huber_delta must be -1 (iCT's rule) or >= 0, got {}", self.huber_delta);
        }
        Ok(())
    }
}

/// The preconditioning coefficients at per-sample σ.
#[derive(Debug)]
pub struct Scalings {
    /// c_skip, (B,).
    pub c_skip: Tensor,
    /// c_out, (B,).
    pub c_out: Tensor,
    /// c_in, (B,).
    pub c_in: Tensor,
}

/// c_noise(σ) = 250·ln(σ + 1e−44), the network's time input (see the [module docs](self)).
///
/// # Shapes
/// Any shape ↦ the same shape.
pub fn time_input(sigma: &Tensor) -> anyhow::Result<Tensor> {
    Ok(sigma.f_add_scalar(1e-44)?.f_log()?.f_mul_scalar(TIME_INPUT_SCALE)?)
}

/// Forward noising x_σ = x₀ + σ·ε.
///
/// # Shapes
/// - `x0`, `noise`: (B, …); `sigma`: (B,), (1,) or 0-d; returns (B, …).
pub fn add_noise(x0: &Tensor, sigma: &Tensor, noise: &Tensor) -> anyhow::Result<Tensor> {
    if x0.size() != noise.size() {
        anyhow::bail!("add_noise: x0 {:?} and noise {:?} differ in shape", x0.size(), noise.size());
    }
    Ok(x0.f_add(&noise.f_mul(&per_sample(sigma, x0)?)?)?)
}

/// One Heun step of the probability-flow ODE dx/dσ = (x − D(x, σ))/σ from σ to σ′ (the
/// reference's `heun_solver`): d = (x − D(x, σ))/σ, x̃ = x + (σ′ − σ)·d,
/// d′ = (x̃ − D(x̃, σ′))/σ′, x′ = x + (σ′ − σ)·(d + d′)/2. Runs without gradient tracking, as the
/// reference's `@torch.no_grad`.
///
/// A zero step (σ′ = σ, which the student's u = t draw produces) returns x unchanged: every
/// update is multiplied by σ′ − σ = 0. Both σ and σ′ must be > 0.
///
/// # Shapes
/// - `x`: (B, T, D); `sigma`, `next_sigma`: (B,), (1,) or 0-d; `denoiser` is called with
///   (B, T, D) and σ (B,) and must return (B, T, D); returns (B, T, D).
pub fn heun_step(denoiser: &mut Denoiser, x: &Tensor, sigma: &Tensor, next_sigma: &Tensor) -> anyhow::Result<Tensor> {
    let _no_grad = tch::no_grad_guard();
    let (s, ns) = (per_batch(sigma, x)?, per_batch(next_sigma, x)?);
    let (sx, nsx) = (per_sample(&s, x)?, per_sample(&ns, x)?);
    let h = nsx.f_sub(&sx)?;
    let d = x.f_sub(&denoiser(x, &s)?)?.f_div(&sx)?;
    let x_euler = x.f_add(&h.f_mul(&d)?)?;
    let d_next = x_euler.f_sub(&denoiser(&x_euler, &ns)?)?.f_div(&nsx)?;
    Ok(x.f_add(&h.f_mul(&d.f_add(&d_next)?.f_mul_scalar(0.5)?)?)?)
}

/// A validated [`KarrasConfig`]: the σ grid, preconditioning, training draw and loss, and the
/// Heun sampler.
#[derive(Debug, Clone)]
pub struct Karras {
    cfg: KarrasConfig,
}

impl Karras {
    /// Validates `cfg` (see [`KarrasConfig::validate`]).
    pub fn new(cfg: &KarrasConfig) -> anyhow::Result<Self> {
        cfg.validate()?;
        Ok(Self { cfg: cfg.clone() })
    }

    /// The configuration.
    pub fn config(&self) -> &KarrasConfig {
        &self.cfg
    }

    /// σ_min.
    pub fn sigma_min(&self) -> f64 {
        self.cfg.sigma_min
    }

    /// σ_max.
    pub fn sigma_max(&self) -> f64 {
        self.cfg.sigma_max
    }

    /// N, the number of grid points.
    pub fn bins(&self) -> i64 {
        self.cfg.bins
    }

    /// (σ_max^{1/ρ}, σ_min^{1/ρ} − σ_max^{1/ρ}) / (N − 1): σ(i) = (a + i·b)^ρ.
    fn grid_line(&self) -> (f64, f64) {
        let r = 1.0 / self.cfg.rho;
        let a = self.cfg.sigma_max.powf(r);
        (a, (self.cfg.sigma_min.powf(r) - a) / (self.cfg.bins - 1) as f64)
    }

    /// σ(i) at a (real) bin index, clamped to [σ_min, σ_max] (so i ≥ N − 1 gives σ_min).
    pub fn sigma_at(&self, i: f64) -> f64 {
        let (a, b) = self.grid_line();
        (a + i * b).max(0.0).powf(self.cfg.rho).clamp(self.cfg.sigma_min, self.cfg.sigma_max)
    }

    /// The N grid σ's, from σ_max (index 0) down to σ_min (index N − 1).
    pub fn sigmas(&self) -> Vec<f64> {
        (0..self.cfg.bins).map(|i| self.sigma_at(i as f64)).collect()
    }

    /// The nearest bin index of σ (the reference's `times_to_timesteps`, rounded).
    pub fn bin_of_sigma(&self, sigma: f64) -> i64 {
        let (a, b) = self.grid_line();
        ((sigma.max(0.0).powf(1.0 / self.cfg.rho) - a) / b).round() as i64
    }

    /// σ of each bin index (the reference's `timesteps_to_times`), computed in f64.
    ///
    /// # Shapes
    /// - `bins`: any shape, integer or floating; returns the same shape, float32.
    pub fn bin_sigmas(&self, bins: &Tensor) -> anyhow::Result<Tensor> {
        let (a, b) = self.grid_line();
        let base = bins.f_to_kind(Kind::Double)?.f_mul_scalar(b)?.f_add_scalar(a)?.f_clamp_min(0.0)?;
        let sigma = base.f_pow_tensor_scalar(self.cfg.rho)?.f_clamp(self.cfg.sigma_min, self.cfg.sigma_max)?;
        Ok(sigma.f_to_kind(Kind::Float)?)
    }

    /// c_skip, c_out, c_in at σ for the configured [`Scaling`] (see the [module docs](self)).
    ///
    /// # Shapes
    /// - `sigma`: any shape; each coefficient has the same shape.
    pub fn scalings(&self, sigma: &Tensor) -> anyhow::Result<Scalings> {
        let sd = self.cfg.sigma_data;
        let offset = match self.cfg.scaling {
            Scaling::Boundary => self.cfg.sigma_min,
            Scaling::NoBoundary => 0.0,
        };
        let shifted = sigma.f_sub_scalar(offset)?;
        let c_skip = shifted.f_square()?.f_add_scalar(sd * sd)?.f_reciprocal()?.f_mul_scalar(sd * sd)?;
        let c_in = sigma.f_square()?.f_add_scalar(sd * sd)?.f_rsqrt()?;
        let c_out = shifted.f_mul(&c_in)?.f_mul_scalar(sd)?;
        Ok(Scalings { c_skip, c_out, c_in })
    }

    /// The denoiser D(x, σ) = c_skip·x + c_out·F(c_in·x, c_noise(σ)), optionally clamped to
    /// [−1, 1] (the reference's `calc_out`). F is called with per-sample time inputs (B,).
    ///
    /// # Shapes
    /// - `x`: (B, T, D); `sigma`: (B,), (1,) or 0-d; returns (B, T, D).
    ///
    /// # Errors
    /// σ of the wrong size, F failing or returning another shape, or a libtorch error.
    pub fn denoise(&self, net: &mut Network, x: &Tensor, sigma: &Tensor, clamp: bool) -> anyhow::Result<Tensor> {
        let s = per_batch(sigma, x)?;
        let c = self.scalings(&s)?;
        let f = net(&x.f_mul(&per_sample(&c.c_in, x)?)?, &time_input(&s)?)?;
        if f.size() != x.size() {
            anyhow::bail!("the network returned shape {:?} for an input of shape {:?}", f.size(), x.size());
        }
        let out = f.f_mul(&per_sample(&c.c_out, x)?)?.f_add(&x.f_mul(&per_sample(&c.c_skip, x)?)?)?;
        Ok(if clamp { out.f_clamp(-1.0, 1.0)? } else { out })
    }

    /// Karras's loss weights λ(σ) = (σ² + σ_d²)/(σ·σ_d)² (= 1/c_out² of EDM's own scaling).
    ///
    /// # Shapes
    /// Any shape ↦ the same shape.
    pub fn karras_weights(&self, sigma: &Tensor) -> anyhow::Result<Tensor> {
        let sd2 = self.cfg.sigma_data * self.cfg.sigma_data;
        Ok(sigma.f_square()?.f_add_scalar(sd2)?.f_div(&sigma.f_square()?.f_mul_scalar(sd2)?)?)
    }

    /// The training draw ln σ ~ N(P_mean, P_std²), from libtorch's global generator (hold
    /// [`crate::torch_rng_lock`] for reproducible draws).
    ///
    /// # Shapes
    /// Returns (batch,), float32.
    pub fn sample_log_normal(&self, batch: i64, device: Device) -> anyhow::Result<Tensor> {
        let z = crate::nn::batch_shard::rows(batch, |g| Tensor::f_randn([g], (Kind::Float, device)))?;
        Ok(z.f_mul_scalar(self.cfg.p_std)?.f_add_scalar(self.cfg.p_mean)?.f_exp()?)
    }

    /// The pseudo-Huber δ for samples shaped like `x`: the configured δ, or iCT's
    /// 0.00054·√(T·D) when it is −1.
    ///
    /// # Shapes
    /// - `x`: (B, …).
    pub fn huber_delta(&self, x: &Tensor) -> f64 {
        if self.cfg.huber_delta < 0.0 {
            ict_delta(x)
        } else {
            self.cfg.huber_delta
        }
    }

    /// The teacher's loss at given σ and ε: mean λ(σ)·ℓ(D(x₀ + σε, σ), x₀) with ℓ the
    /// pseudo-Huber loss (the reference's `compute_loss`; D is not clamped).
    ///
    /// # Shapes
    /// - `x0`, `noise`: (B, T, D); `sigma`: (B,); returns a 0-d tensor.
    pub fn loss_at(&self, net: &mut Network, x0: &Tensor, sigma: &Tensor, noise: &Tensor) -> anyhow::Result<Tensor> {
        let s = per_batch(sigma, x0)?;
        let pred = self.denoise(net, &add_noise(x0, &s, noise)?, &s, false)?;
        pseudo_huber(&pred, x0, self.huber_delta(x0), Some(&self.karras_weights(&s)?))
    }

    /// The teacher's training loss with σ from [`sample_log_normal`](Self::sample_log_normal)
    /// and ε ~ N(0, I), both from libtorch's global generator (σ first, as the reference).
    ///
    /// # Shapes
    /// - `x0`: (B, T, D), normalized to [−1, 1]; returns a 0-d tensor.
    pub fn training_loss(&self, net: &mut Network, x0: &Tensor) -> anyhow::Result<Tensor> {
        let Some(&b) = x0.size().first() else { anyhow::bail!("training_loss: x0 must be (B, T, D)") };
        let sigma = self.sample_log_normal(b, x0.device())?;
        let shape = x0.size();
        let noise = crate::nn::batch_shard::rows(b, |g| Tensor::f_randn([&[g], &shape[1..]].concat().as_slice(), (x0.kind(), x0.device())))?;
        self.loss_at(net, x0, &sigma, &noise)
    }

    /// The sampler's initial x at σ_max: ε ~ N(0, I), times σ_max only when
    /// `scale_initial_noise` is set (the reference does not scale, see the [module docs](self)).
    ///
    /// # Shapes
    /// Returns `shape`, float32.
    pub fn initial_sample(&self, shape: &[i64], device: Device, noise: &mut dyn NoiseSource) -> anyhow::Result<Tensor> {
        let eps = noise.randn(shape, Kind::Float, device)?;
        Ok(if self.cfg.scale_initial_noise { eps.f_mul_scalar(self.cfg.sigma_max)? } else { eps })
    }

    /// Heun sampling over the whole grid, σ(0) = σ_max → σ(N − 1) = σ_min (N − 1 steps, 2 network
    /// calls each), with D and the result clamped to [−1, 1] when `clamp` is set (the reference's
    /// `conditional_sample`). Runs without gradient tracking.
    ///
    /// # Shapes
    /// - `x_init`: (B, T, D), from [`initial_sample`](Self::initial_sample); returns (B, T, D).
    pub fn sample(&self, net: &mut Network, x_init: &Tensor) -> anyhow::Result<Tensor> {
        let _no_grad = tch::no_grad_guard();
        let clamp = self.cfg.clamp;
        let mut denoiser = |x: &Tensor, s: &Tensor| self.denoise(&mut *net, x, s, clamp);
        let mut x = x_init.shallow_clone();
        for w in self.sigmas().windows(2) {
            let s = Tensor::f_from_slice(&[w[0] as f32])?;
            let ns = Tensor::f_from_slice(&[w[1] as f32])?;
            x = heun_step(&mut denoiser, &x, &s, &ns)?;
        }
        Ok(if clamp { x.f_clamp(-1.0, 1.0)? } else { x })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::consistency::testing::{exact_net, karras, no_boundary, point_and_start};

    fn scalar(sigma: f64) -> Tensor {
        Tensor::from_slice(&[sigma])
    }

    fn v(t: &Tensor) -> f64 {
        t.double_value(&[0])
    }

    #[test]
    fn defaults_are_the_reference_and_toml_round_trips() {
        let c = KarrasConfig::default();
        assert_eq!((c.sigma_min, c.sigma_max, c.rho, c.bins, c.sigma_data), (0.02, 80.0, 7.0, 80, 0.5));
        assert_eq!((c.p_mean, c.p_std, c.scaling, c.huber_delta), (-1.2, 1.2, Scaling::Boundary, -1.0));
        let back: KarrasConfig = toml::from_str(&toml::to_string(&c).unwrap()).unwrap();
        assert_eq!(back, c);
        let partial: KarrasConfig = toml::from_str("bins = 40\nscaling = \"no_boundary\"").unwrap();
        assert_eq!((partial.bins, partial.scaling, partial.sigma_max), (40, Scaling::NoBoundary, 80.0));
        assert!(toml::from_str::<KarrasConfig>("sigma_mn = 0.1").is_err());
        for bad in [
            KarrasConfig { sigma_min: 0.0, ..c.clone() },
            KarrasConfig { sigma_min: 90.0, ..c.clone() },
            KarrasConfig { bins: 1, ..c.clone() },
            KarrasConfig { rho: f64::NAN, ..c.clone() },
            KarrasConfig { huber_delta: -0.5, ..c.clone() },
        ] {
            assert!(Karras::new(&bad).is_err(), "{bad:?}");
        }
    }

    #[test]
    fn sigma_grid_endpoints_order_and_tensor_form() {
        let k = karras();
        let s = k.sigmas();
        assert_eq!(s.len(), 80);
        assert!((s[0] - 80.0).abs() < 1e-9 && (s[79] - 0.02).abs() < 1e-12, "{} {}", s[0], s[79]);
        assert!(s.windows(2).all(|w| w[1] < w[0]), "strictly decreasing");
        assert_eq!(k.sigma_at(80.0), 0.02, "index N clamps to σ_min");
        // σ(i) = (a + i·b)^ρ at a midpoint, by hand.
        let (a, b) = (80f64.powf(1.0 / 7.0), 0.02f64.powf(1.0 / 7.0));
        assert!((k.sigma_at(27.0) - (a + 27.0 / 79.0 * (b - a)).powi(7)).abs() < 1e-12);
        for i in [0, 1, 27, 54, 78, 79] {
            assert_eq!(k.bin_of_sigma(s[i as usize]), i);
        }
        let t = k.bin_sigmas(&Tensor::from_slice(&[0i64, 27, 79, 80])).unwrap();
        assert_eq!(t.kind(), Kind::Float);
        for (j, i) in [0usize, 27, 79, 79].iter().enumerate() {
            assert!((t.double_value(&[j as i64]) - s[*i]).abs() < 1e-5 * s[*i], "bin {i}");
        }
    }

    #[test]
    fn scalings_meet_their_boundary_conditions() {
        let k = karras();
        let c = k.scalings(&scalar(0.02)).unwrap();
        assert_eq!((v(&c.c_skip), v(&c.c_out)), (1.0, 0.0), "boundary: D(x, σ_min) = x");
        assert!((v(&c.c_in) - 1.0 / (0.02f64.powi(2) + 0.25).sqrt()).abs() < 1e-12);
        // Large σ: c_skip → 0, c_out → σ_d.
        let c = k.scalings(&scalar(80.0)).unwrap();
        assert!(v(&c.c_skip) < 1e-4 && (v(&c.c_out) - 0.5).abs() < 1e-3);
        // Without boundary: c_skip(0) = 1, c_out(0) = 0, c_skip(σ_min) < 1, and EDM's unit-variance
        // identity c_skip + c_out²/σ_d² = 1 at every σ.
        let nb = no_boundary();
        let c = nb.scalings(&scalar(0.0)).unwrap();
        assert_eq!((v(&c.c_skip), v(&c.c_out)), (1.0, 0.0));
        assert!(v(&nb.scalings(&scalar(0.02)).unwrap().c_skip) < 1.0);
        for sigma in [0.02, 0.5, 3.0, 80.0] {
            let c = nb.scalings(&scalar(sigma)).unwrap();
            assert!((v(&c.c_skip) + v(&c.c_out).powi(2) / 0.25 - 1.0).abs() < 1e-12, "σ = {sigma}");
            // Karras weights are 1/c_out² of EDM's own scaling.
            assert!((v(&nb.karras_weights(&scalar(sigma)).unwrap()) * v(&c.c_out).powi(2) - 1.0).abs() < 1e-9);
        }
        assert!((v(&k.karras_weights(&scalar(0.5)).unwrap()) - 8.0).abs() < 1e-12, "λ(σ_d) = 2/σ_d²");
    }

    #[test]
    fn time_input_is_250_ln_sigma() {
        let t = time_input(&Tensor::from_slice(&[1.0f32, std::f32::consts::E, 0.02, 80.0, 0.0])).unwrap();
        let want = [0.0, 250.0, 250.0 * 0.02f64.ln(), 250.0 * 80f64.ln()];
        for (i, w) in want.iter().enumerate() {
            assert!((t.double_value(&[i as i64]) - w).abs() < 1e-3, "{i}: {} vs {w}", t.double_value(&[i as i64]));
        }
        assert!(t.double_value(&[4]).is_finite(), "σ = 0 stays finite through the 1e−44 guard");
    }

    #[test]
    fn denoiser_composes_the_scalings_and_is_the_identity_at_sigma_min() {
        let k = karras();
        let x = Tensor::from_slice(&[0.3f64, -0.7, 1.5, 0.1]).reshape([2, 2, 1]);
        let mut seen = Vec::new();
        let mut net = |xin: &Tensor, tin: &Tensor| -> anyhow::Result<Tensor> {
            seen.push((xin.copy(), tin.copy()));
            Ok(xin.ones_like().f_mul_scalar(2.0)?)
        };
        let sigma = Tensor::from_slice(&[1.0f64, 0.02]);
        let d = k.denoise(&mut net, &x, &sigma, false).unwrap();
        let c = k.scalings(&Tensor::from_slice(&[1.0f64])).unwrap();
        let (cs, co, ci) = (v(&c.c_skip), v(&c.c_out), v(&c.c_in));
        for (i, xv) in [0.3, -0.7].iter().enumerate() {
            assert!((d.double_value(&[0, i as i64, 0]) - (cs * xv + co * 2.0)).abs() < 1e-12);
        }
        assert!(d.get(1).allclose(&x.get(1), 0.0, 0.0, false), "σ_min, boundary: D = x whatever F says");
        let big = Tensor::full([1, 1, 1], 5.0, (Kind::Double, Device::Cpu));
        assert_eq!(k.denoise(&mut net, &big, &scalar(1.0), true).unwrap().double_value(&[0, 0, 0]), 1.0, "clamped");
        let mut wrong = |xin: &Tensor, _: &Tensor| -> anyhow::Result<Tensor> { Ok(xin.narrow(1, 0, 1)) };
        assert!(k.denoise(&mut wrong, &x, &sigma, false).is_err(), "shape mismatch is an error");
        assert!(k.denoise(&mut net, &x, &Tensor::ones([3], (Kind::Double, Device::Cpu)), false).is_err());
        let (xin, tin) = &seen[0];
        assert!((xin.double_value(&[0, 0, 0]) - 0.3 * ci).abs() < 1e-12);
        assert_eq!(tin.size(), vec![2]);
        assert!((tin.double_value(&[1]) - 250.0 * 0.02f64.ln()).abs() < 1e-9);
    }

    #[test]
    fn heun_is_exact_for_a_single_data_point() {
        // D(x, σ) = x₀ ⇒ the ODE solution is x(σ) = x₀ + (σ/σ_a)·(x(σ_a) − x₀), linear in σ, which
        // Heun (and Euler) integrate exactly.
        let x0 = Tensor::from_slice(&[0.25f64, -0.5]).reshape([1, 2, 1]);
        let x = Tensor::from_slice(&[3.0f64, 1.0]).reshape([1, 2, 1]);
        let mut d = |_: &Tensor, _: &Tensor| -> anyhow::Result<Tensor> { Ok(x0.copy()) };
        let sig = karras().sigmas();
        let mut y = x.copy();
        for w in sig[60..].windows(2) {
            y = heun_step(&mut d, &y, &scalar(w[0]), &scalar(w[1])).unwrap();
        }
        let want = &x0 + (&x - &x0) * (0.02 / sig[60]);
        assert!(y.allclose(&want, 1e-10, 1e-10, false), "{y:?} vs {want:?}");
        // A zero step returns x bit for bit.
        let same = heun_step(&mut d, &x, &scalar(1.0), &scalar(1.0)).unwrap();
        assert!(same.equal(&x));
    }

    #[test]
    fn heun_is_second_order_on_gaussian_data() {
        // Data N(0, σ_d²): D(x, σ) = x·σ_d²/(σ² + σ_d²), ODE solution x(σ) = x(σ_a)·√((σ²+σ_d²)/(σ_a²+σ_d²)).
        let sd2 = 0.25;
        let mut d = |x: &Tensor, s: &Tensor| -> anyhow::Result<Tensor> {
            let s = per_sample(s, x)?;
            Ok(x.f_mul(&s.f_square()?.f_add_scalar(sd2)?.f_reciprocal()?.f_mul_scalar(sd2)?)?)
        };
        let x = Tensor::from_slice(&[1.0f64, -2.0]).reshape([2, 1, 1]);
        let (sa, sb) = (2.0f64, 0.1f64);
        let exact = &x * ((sb * sb + sd2) / (sa * sa + sd2)).sqrt();
        let mut err = Vec::new();
        for n in [8, 16, 32] {
            let mut y = x.copy();
            for i in 0..n {
                let (s, ns) = (sa + (sb - sa) * i as f64 / n as f64, sa + (sb - sa) * (i + 1) as f64 / n as f64);
                y = heun_step(&mut d, &y, &scalar(s), &scalar(ns)).unwrap();
            }
            err.push((&y - &exact).abs().max().double_value(&[]));
        }
        assert!(err[2] < 1e-3, "{err:?}");
        for w in err.windows(2) {
            let ratio = w[0] / w[1];
            assert!((3.3..4.7).contains(&ratio), "halving the step must quarter the error: {err:?}");
        }
    }

    #[test]
    fn sampler_with_an_exact_denoiser_lands_on_the_ode_solution() {
        // EDM scaling (D at σ_min is then the network's x₀, not the boundary's identity).
        let k = no_boundary();
        let (x0, x_init) = point_and_start();
        let mut net = exact_net(&k, &x0);
        let y = k.sample(&mut net, &x_init).unwrap();
        let want = (&x0 + (&x_init - &x0) * (0.02 / 80.0)).clamp(-1.0, 1.0);
        assert!(y.allclose(&want, 1e-4, 1e-5, false), "{y:?} vs {want:?}");
        assert!((&y - &x0).abs().max().double_value(&[]) < 1e-3);
    }

    #[test]
    fn log_normal_draw_and_training_loss() {
        let _rng = crate::torch_rng_lock();
        tch::manual_seed(7);
        let k = karras();
        let ln = k.sample_log_normal(20_000, Device::Cpu).unwrap().log();
        let (mean, std) = (ln.mean(Kind::Double).double_value(&[]), ln.std(true).double_value(&[]));
        assert!((mean + 1.2).abs() < 0.03 && (std - 1.2).abs() < 0.03, "{mean} {std}");

        let nb = no_boundary();
        let x0 = Tensor::rand([4, 8, 2], (Kind::Float, Device::Cpu)).f_mul_scalar(2.0).unwrap().f_sub_scalar(1.0).unwrap();
        let mut exact = exact_net(&nb, &x0);
        let l = nb.training_loss(&mut exact, &x0).unwrap().double_value(&[]);
        assert!(l.abs() < 1e-6, "an exact denoiser has ~zero loss, got {l}");
        let mut zero = |xin: &Tensor, _: &Tensor| -> anyhow::Result<Tensor> { Ok(xin.zeros_like()) };
        assert!(nb.training_loss(&mut zero, &x0).unwrap().double_value(&[]) > 1e-3);
        // loss_at by hand: F ≡ 0 ⇒ D = c_skip·x_σ, loss = mean λ·(√(e⁴+δ²) − δ).
        let sigma = Tensor::from_slice(&[0.5f32, 0.5, 0.5, 0.5]);
        let noise = x0.zeros_like();
        let l = nb.loss_at(&mut zero, &x0, &sigma, &noise).unwrap().double_value(&[]);
        let (cs, lam, delta) = (0.5, 8.0, 0.00054 * 16f64.sqrt());
        let e2 = x0.f_mul_scalar(cs - 1.0).unwrap().square();
        let want = (e2.square() + delta * delta).sqrt().f_sub_scalar(delta).unwrap().mean(Kind::Double).double_value(&[]) * lam;
        assert!((l - want).abs() < 1e-6 * want.max(1.0), "{l} vs {want}");
    }

    #[test]
    fn initial_sample_scales_only_when_asked() {
        let mut replay = crate::diffusion::ReplayNoise::new((0..2).map(|_| Tensor::ones([1, 2, 1], (Kind::Float, Device::Cpu))).collect());
        let x = karras().initial_sample(&[1, 2, 1], Device::Cpu, &mut replay).unwrap();
        assert_eq!(x.double_value(&[0, 0, 0]), 1.0, "the reference's N(0, I)");
        let scaled = Karras::new(&KarrasConfig { scale_initial_noise: true, ..KarrasConfig::default() }).unwrap();
        assert_eq!(scaled.initial_sample(&[1, 2, 1], Device::Cpu, &mut replay).unwrap().double_value(&[0, 0, 0]), 80.0);
    }

    #[test]
    fn the_dp_unet_takes_the_float_time_input() {
        // ConditionalUnet1D's sinusoidal embedding casts any timestep dtype to float32, so the
        // teacher's 250·ln σ ∈ [−978, 1096] goes in as is (no rounding to integer steps).
        use crate::nn::{ConditionalUnet1D, ConditionalUnet1DConfig};
        let _rng = crate::torch_rng_lock();
        tch::manual_seed(1);
        let mut cfg = ConditionalUnet1DConfig::new(2, Some(6));
        cfg.diffusion_step_embed_dim = 16;
        cfg.down_dims = vec![16, 32];
        let vs = tch::nn::VarStore::new(Device::Cpu);
        let unet = ConditionalUnet1D::new(&vs.root(), &cfg).unwrap();
        let obs = Tensor::randn([3, 6], (Kind::Float, Device::Cpu));
        let mut net = |xin: &Tensor, tin: &Tensor| -> anyhow::Result<Tensor> {
            assert_eq!(tin.kind(), Kind::Float);
            Ok(unet.forward(xin, tin, Some(&obs))?)
        };
        let k = karras();
        let x0 = Tensor::rand([3, 8, 2], (Kind::Float, Device::Cpu)).f_mul_scalar(2.0).unwrap().f_sub_scalar(1.0).unwrap();
        let loss = k.training_loss(&mut net, &x0).unwrap();
        loss.backward();
        let grads: f64 = vs.trainable_variables().iter().map(|v| v.grad().abs().sum(Kind::Double).double_value(&[])).sum();
        assert!(loss.double_value(&[]).is_finite() && grads > 0.0);
        // A fractional time input changes the output: no rounding to integer steps.
        let x = Tensor::randn([1, 8, 2], (Kind::Float, Device::Cpu));
        let obs1 = obs.narrow(0, 0, 1);
        let a = unet.forward(&x, &Tensor::from_slice(&[-200.0f32]), Some(&obs1)).unwrap();
        let b = unet.forward(&x, &Tensor::from_slice(&[-200.4f32]), Some(&obs1)).unwrap();
        assert!(!a.allclose(&b, 0.0, 1e-9, false));
        let mut net1 = |xin: &Tensor, tin: &Tensor| -> anyhow::Result<Tensor> { Ok(unet.forward(xin, tin, Some(&obs1))?) };
        let y = k.sample(&mut net1, &x).unwrap();
        assert!(y.abs().max().double_value(&[]) <= 1.0, "clamped");
    }
}
