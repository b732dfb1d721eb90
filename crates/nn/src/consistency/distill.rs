//! Consistency distillation of the EDM teacher into the CTM student, as Consistency Policy does it
//! (Prasad et al., RSS 2024, `ctm_policy.py::compute_loss`; Kim et al., ICLR 2024, CTM;
//! docs/CONSISTENCY.md). With x₀ a normalized action chunk, σ(i) the grid of [`super::edm`] and G the student's
//! jump of [`super::ctm`]:
//!
//! - **Time draw** (`ctm` sampler), per sample, as grid indices: t ~ U{0, …, N−1},
//!   s ~ U{t, …, N} (N clamps to σ_min), u ~ U{t, …, s}, then u ← min(u, t + K) with
//!   K = `ode_steps_max` = 1. So σ(t) ≥ σ(u) ≥ σ(s).
//! - **Teacher**: x_t = x₀ + σ(t)·ε, then K Heun steps of the teacher's ODE over the bins
//!   t → min(t+1, u) → …, ending at x_u ≈ x at σ(u) on the trajectory through x_t (a zero step
//!   where u = t). No gradient.
//! - **Consistency (CTM) loss**: pred = G_θ(x_t, t, s), target = G_θ⁻(x_u, u, s) (θ⁻ the target
//!   EMA; no gradient), both mapped on to σ_min by the target network:
//!   L_ctm = ℓ(G_θ⁻(pred, s, σ_min), sg[G_θ⁻(target, s, σ_min)]), ℓ the pseudo-Huber loss of
//!   [`super::loss`] with iCT's δ (Song & Dhariwal 2023). The gradient reaches θ through pred,
//!   *through the input* of the frozen target network, as in CTM (whose distance is measured
//!   after mapping both to time 0 with the stop-gradient network).
//!   **Departure:** the reference computes both mappings inside `torch.no_grad()`, which cuts
//!   that path: its L_ctm is a constant and only L_dsm trains the student. This port keeps the
//!   gradient, as the method describes; `ctm_gradient = false` restores the reference's
//!   behaviour. The target network's parameters must not require gradients (the reference's
//!   `model_ema.requires_grad_(False)`); with the reference's `initial_ema_decay` 0 the target
//!   is a frozen copy of the current student.
//! - **DSM loss**: σ drawn half (⌈B/2⌉) from the `ctm_dsm` sampler, ξ ~ U[0, 0.7) read as the
//!   fractional grid position σ = (σ_max^{1/ρ} + ξ·(σ_min^{1/ρ} − σ_max^{1/ρ}))^ρ (σ ∈ [≈0.76, 80]),
//!   and half (⌊B/2⌋) log-normal; L_dsm = mean λ(σ)·ℓ(G_θ(x₀ + σε, σ, σ_min), x₀) with Karras
//!   weights λ.
//!   **Option** (`dsm_target = "denoiser"`): CTM's own DSM (Kim et al. 2024, §4), which trains the
//!   student's denoiser at s = t instead, L_dsm = mean λ(σ)·ℓ(g_θ(x₀ + σε, σ, σ), x₀), and leaves
//!   the jumps to σ_min to L_ctm. The reference's DSM (`"jump"`, the default) pulls the one-step
//!   jump G(x, σ_max, σ_min) towards E[x₀ | x], the mean of the action modes.
//! - **Total**: L = α·L_ctm + β·L_dsm, α = β = 1.
use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};

use super::ctm::{denoiser, jump, sigma_min_like};
use super::edm::{add_noise, heun_step, Karras};
use super::loss::pseudo_huber;
use super::{Network, StudentNetwork};

/// The distillation settings. Defaults are the reference's (`configs/ctmp_square.yaml`), except
/// `ctm_gradient` (see the [module docs](self)).
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct DistillConfig {
    /// K, the most teacher Heun steps from t to u (default 1).
    pub ode_steps_max: i64,
    /// α, the weight of the consistency loss (default 1).
    pub ctm_weight: f64,
    /// β, the weight of the DSM loss (default 1).
    pub dsm_weight: f64,
    /// The upper end of ξ in the DSM half of the σ draw (default 0.7).
    pub dsm_xi_max: f64,
    /// Back-propagate L_ctm into the student through the target network's σ_min mapping
    /// (default true, as CTM). false reproduces the reference, whose `torch.no_grad()` around
    /// that mapping makes L_ctm a constant (see the [module docs](self)).
    pub ctm_gradient: bool,
    /// What L_dsm trains: the jump to σ_min (`"jump"`, the reference's, default) or the denoiser
    /// at s = t (`"denoiser"`, CTM's); see the [module docs](self).
    pub dsm_target: DsmTarget,
}

/// The output the DSM loss compares with x₀ (see the [module docs](self)).
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum DsmTarget {
    /// G_θ(x_σ, σ, σ_min), as the reference's `compute_loss`.
    #[default]
    Jump,
    /// g_θ(x_σ, σ, σ), CTM's denoiser.
    Denoiser,
}

impl Default for DistillConfig {
    fn default() -> Self {
        Self { ode_steps_max: 1, ctm_weight: 1.0, dsm_weight: 1.0, dsm_xi_max: 0.7, ctm_gradient: true, dsm_target: DsmTarget::Jump }
    }
}

impl DistillConfig {
    /// Checks the ranges: K ≥ 1, weights finite and ≥ 0, ξ_max in (0, 1].
    pub fn validate(&self) -> anyhow::Result<()> {
        if self.ode_steps_max < 1 {
            anyhow::bail!("distill config: ode_steps_max must be >= 1, got {}", self.ode_steps_max);
        }
        for (name, w) in [("ctm_weight", self.ctm_weight), ("dsm_weight", self.dsm_weight)] {
            if !(w.is_finite() && w >= 0.0) {
                anyhow::bail!("distill config: {name} must be finite and >= 0, got {w}");
            }
        }
        if !(self.dsm_xi_max > 0.0 && self.dsm_xi_max <= 1.0) {
            anyhow::bail!("distill config: dsm_xi_max must be in (0, 1], got {}", self.dsm_xi_max);
        }
        Ok(())
    }
}

/// The three networks of a distillation step: the trained student θ, the frozen target θ⁻ (its
/// parameters must not require gradients), and the teacher.
pub struct DistillNets<'a, 'f> {
    /// G_θ's network, trained.
    pub student: &'a mut StudentNetwork<'f>,
    /// G_θ⁻'s network (the target EMA; a frozen copy of the student when the EMA decay is 0).
    pub target: &'a mut StudentNetwork<'f>,
    /// The EDM teacher's network.
    pub teacher: &'a mut Network<'f>,
}

/// Per-sample grid indices t ≤ u ≤ s of one distillation batch (Int64, (B,) each).
#[derive(Debug)]
pub struct CtmBins {
    /// The start bin, in [0, N − 1].
    pub t: Tensor,
    /// The stop bin, in [t, N].
    pub s: Tensor,
    /// The teacher's end bin, in [t, min(s, t + K)].
    pub u: Tensor,
}

impl CtmBins {
    /// Draws the bins as the reference's `ctm` sampler (see the [module docs](self)), from
    /// libtorch's global generator (hold [`crate::torch_rng_lock`] for reproducible draws).
    ///
    /// # Shapes
    /// Each of t, s, u is (batch,), Int64.
    pub fn sample(k: &Karras, ode_steps_max: i64, batch: i64, device: Device) -> anyhow::Result<Self> {
        let n = k.bins();
        let t = Tensor::f_randint(n, [batch], (Kind::Int64, device))?;
        let td = t.f_to_kind(Kind::Double)?;
        // s = t + ⌊U·(N − t + 1)⌋ ∈ [t, N]; the min guards U·span rounding up to span.
        let span_s = td.f_neg()?.f_add_scalar((n + 1) as f64)?;
        let s = td.f_add(&Tensor::f_rand([batch], (Kind::Double, device))?.f_mul(&span_s)?.f_floor()?)?.f_clamp_max(n as f64)?;
        // u = t + ⌊U·(s − t + 1)⌋ ∈ [t, s], capped at t + K.
        let span_u = s.f_sub(&td)?.f_add_scalar(1.0)?;
        let u = td.f_add(&Tensor::f_rand([batch], (Kind::Double, device))?.f_mul(&span_u)?.f_floor()?)?;
        let u = u.f_minimum(&s)?.f_minimum(&td.f_add_scalar(ode_steps_max as f64)?)?;
        Ok(Self { t, s: s.f_to_kind(Kind::Int64)?, u: u.f_to_kind(Kind::Int64)? })
    }

    /// Checks that t, s, u are (B,) and ordered 0 ≤ t ≤ u ≤ s ≤ N.
    pub fn check(&self, k: &Karras, b: i64) -> anyhow::Result<()> {
        for (name, v) in [("t", &self.t), ("s", &self.s), ("u", &self.u)] {
            if v.size() != [b] {
                anyhow::bail!("ctm bins: {name} must be (B,) = ({b},), got {:?}", v.size());
            }
        }
        let bad = self.t.f_lt(0)?.f_logical_or(&self.u.f_lt_tensor(&self.t)?)?;
        let bad = bad.f_logical_or(&self.s.f_lt_tensor(&self.u)?)?.f_logical_or(&self.s.f_gt(k.bins())?)?;
        if bad.f_any()?.f_int64_value(&[])? != 0 {
            anyhow::bail!("ctm bins must satisfy 0 <= t <= u <= s <= {}", k.bins());
        }
        Ok(())
    }
}

/// The teacher's Heun steps from bin t to bin u (at most `ode_steps_max`, one bin each; zero
/// steps where u = t), with the unclamped teacher denoiser. No gradient.
///
/// # Shapes
/// - `x_t`: (B, T, D) at σ(t); returns (B, T, D) at σ(u).
pub fn teacher_solve(k: &Karras, teacher: &mut Network, x_t: &Tensor, bins: &CtmBins, ode_steps_max: i64) -> anyhow::Result<Tensor> {
    let mut denoiser = |x: &Tensor, s: &Tensor| k.denoise(&mut *teacher, x, s, false);
    let mut x = x_t.shallow_clone();
    for step in 0..ode_steps_max {
        let from = bins.t.f_add_scalar(step)?.f_minimum(&bins.u)?;
        let to = bins.t.f_add_scalar(step + 1)?.f_minimum(&bins.u)?;
        x = heun_step(&mut denoiser, &x, &k.bin_sigmas(&from)?, &k.bin_sigmas(&to)?)?;
    }
    Ok(x)
}

/// The consistency loss at given bins and ε (see the [module docs](self) for the maths and the
/// departure from the reference's gradient), with `cfg.ode_steps_max` teacher steps.
///
/// # Shapes
/// - `x0`, `noise`: (B, T, D); `bins`: (B,) each; returns a 0-d tensor.
pub fn ctm_loss_at(
    k: &Karras,
    cfg: &DistillConfig,
    nets: &mut DistillNets,
    x0: &Tensor,
    bins: &CtmBins,
    noise: &Tensor,
) -> anyhow::Result<Tensor> {
    let Some(&b) = x0.size().first() else { anyhow::bail!("ctm loss: x0 must be (B, T, D)") };
    bins.check(k, b)?;
    let (t, s, u) = (k.bin_sigmas(&bins.t)?, k.bin_sigmas(&bins.s)?, k.bin_sigmas(&bins.u)?);
    let s_min = sigma_min_like(k, &s)?;
    let x_t = add_noise(x0, &t, noise)?;
    let x_u = teacher_solve(k, &mut *nets.teacher, &x_t, bins, cfg.ode_steps_max)?;
    let pred = jump(k, &mut *nets.student, &x_t, &t, &s, false)?;
    let target = &mut *nets.target;
    let pred0 = if cfg.ctm_gradient {
        jump(k, &mut *target, &pred, &s, &s_min, false)?
    } else {
        tch::no_grad(|| jump(k, &mut *target, &pred, &s, &s_min, false))?
    };
    let target0 = tch::no_grad(|| -> anyhow::Result<Tensor> {
        let tgt = jump(k, &mut *target, &x_u, &u, &s, false)?;
        jump(k, &mut *target, &tgt, &s, &s_min, false)
    })?;
    pseudo_huber(&pred0, &target0, k.huber_delta(x0), None)
}

/// The DSM half of the σ draw: ⌈B/2⌉ σ's from ξ ~ U[0, ξ_max) on the ρ grid, then ⌊B/2⌋
/// log-normal ones, from libtorch's global generator.
///
/// # Shapes
/// Returns (batch,), float32.
pub fn sample_dsm_sigmas(k: &Karras, xi_max: f64, batch: i64, device: Device) -> anyhow::Result<Tensor> {
    let n_grid = (batch + 1) / 2;
    let xi = Tensor::f_rand([n_grid], (Kind::Double, device))?.f_mul_scalar(xi_max * (k.bins() - 1) as f64)?;
    let grid = k.bin_sigmas(&xi)?;
    let log_normal = k.sample_log_normal(batch / 2, device)?;
    Ok(Tensor::f_cat(&[grid, log_normal], 0)?)
}

/// The DSM loss at given σ and ε: mean λ(σ)·ℓ(G(x₀ + σε, σ, σ_min), x₀), or with
/// [`DsmTarget::Denoiser`] mean λ(σ)·ℓ(g(x₀ + σε, σ, σ), x₀).
///
/// # Shapes
/// - `x0`, `noise`: (B, T, D); `sigma`: (B,); returns a 0-d tensor.
pub fn dsm_loss_at(
    k: &Karras,
    target: DsmTarget,
    student: &mut StudentNetwork,
    x0: &Tensor,
    sigma: &Tensor,
    noise: &Tensor,
) -> anyhow::Result<Tensor> {
    let x = add_noise(x0, sigma, noise)?;
    let pred = match target {
        DsmTarget::Jump => jump(k, student, &x, sigma, &sigma_min_like(k, sigma)?, false)?,
        DsmTarget::Denoiser => denoiser(k, student, &x, sigma, sigma)?,
    };
    let weights = k.karras_weights(&sigma.f_to_kind(Kind::Float)?)?;
    pseudo_huber(&pred, x0, k.huber_delta(x0), Some(&weights))
}

/// The distillation losses of one batch.
#[derive(Debug)]
pub struct DistillLosses {
    /// L_ctm (0-d; zero, not computed, when its weight is 0).
    pub ctm: Tensor,
    /// L_dsm (0-d; zero, not computed, when its weight is 0).
    pub dsm: Tensor,
    /// α·L_ctm + β·L_dsm, what to back-propagate.
    pub total: Tensor,
}

/// One batch's distillation losses with every draw from libtorch's global generator, in the
/// reference's order: bins, ε for x_t, DSM σ's, ε for the DSM input.
///
/// # Shapes
/// - `x0`: (B, T, D), normalized actions.
pub fn distill_losses(k: &Karras, cfg: &DistillConfig, nets: &mut DistillNets, x0: &Tensor) -> anyhow::Result<DistillLosses> {
    cfg.validate()?;
    let Some(&b) = x0.size().first() else { anyhow::bail!("distill losses: x0 must be (B, T, D)") };
    let zero = || Tensor::f_zeros(&[] as &[i64], (Kind::Float, x0.device()));
    let ctm = if cfg.ctm_weight > 0.0 {
        let bins = CtmBins::sample(k, cfg.ode_steps_max, b, x0.device())?;
        let noise = x0.f_randn_like()?;
        ctm_loss_at(k, cfg, nets, x0, &bins, &noise)?
    } else {
        zero()?
    };
    let dsm = if cfg.dsm_weight > 0.0 {
        let sigma = sample_dsm_sigmas(k, cfg.dsm_xi_max, b, x0.device())?;
        let noise = x0.f_randn_like()?;
        dsm_loss_at(k, cfg.dsm_target, &mut *nets.student, x0, &sigma, &noise)?
    } else {
        zero()?
    };
    let total = ctm.f_mul_scalar(cfg.ctm_weight)?.f_add(&dsm.f_mul_scalar(cfg.dsm_weight)?)?;
    Ok(DistillLosses { ctm, dsm, total })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::consistency::testing::{exact_net, exact_student, karras, point_and_start};

    fn bins(t: &[i64], s: &[i64], u: &[i64]) -> CtmBins {
        CtmBins { t: Tensor::from_slice(t), s: Tensor::from_slice(s), u: Tensor::from_slice(u) }
    }

    fn x0() -> Tensor {
        Tensor::from_slice(&[0.25f32, -0.5, 0.9, 0.0, -0.1, 0.3]).reshape([3, 2, 1])
    }

    #[test]
    fn bin_draws_follow_the_ctm_sampler() {
        let _rng = crate::torch_rng_lock();
        tch::manual_seed(3);
        let k = karras();
        let b = CtmBins::sample(&k, 1, 20_000, Device::Cpu).unwrap();
        b.check(&k, 20_000).unwrap();
        let (t, s, u) = (Vec::<i64>::try_from(&b.t).unwrap(), Vec::<i64>::try_from(&b.s).unwrap(), Vec::<i64>::try_from(&b.u).unwrap());
        assert!(t.iter().all(|&v| (0..80).contains(&v)) && t.contains(&0) && t.contains(&79));
        assert!(s.contains(&80), "s reaches N (σ_min)");
        assert!(t.iter().zip(&u).all(|(t, u)| u - t <= 1), "u ≤ t + 1");
        assert!(t.iter().zip(&u).any(|(t, u)| u == t) && t.iter().zip(&u).any(|(t, u)| u - t == 1));
        assert!(bins(&[3], &[2], &[3]).check(&k, 1).is_err() && bins(&[3], &[81], &[3]).check(&k, 1).is_err());
        assert!(bins(&[3, 4], &[5, 5], &[3, 4]).check(&k, 3).is_err(), "wrong batch");
    }

    #[test]
    fn teacher_steps_one_bin_and_stays_where_u_equals_t() {
        let k = karras();
        let (x0, x_t) = point_and_start();
        let mut teacher = exact_net(&k, &x0);
        let bb = bins(&[10, 30], &[40, 30], &[11, 30]);
        let x_u = teacher_solve(&k, &mut teacher, &x_t, &bb, 1).unwrap();
        let r = k.sigma_at(11.0) / k.sigma_at(10.0);
        let want0 = &x0.get(0) + (&x_t.get(0) - &x0.get(0)) * r;
        assert!(x_u.get(0).allclose(&want0, 1e-5, 1e-6, false), "exact single-point ODE step");
        assert!(x_u.get(1).equal(&x_t.get(1)), "u = t: a zero step");
    }

    #[test]
    fn an_exact_student_has_zero_consistency_loss_and_only_the_sigma_min_dsm_residual() {
        let _rng = crate::torch_rng_lock();
        tch::manual_seed(5);
        let k = karras();
        let x0 = x0();
        let (mut student, mut target, mut teacher) = (exact_student(&k, &x0), exact_student(&k, &x0), exact_net(&k, &x0));
        let bb = bins(&[0, 20, 79], &[40, 20, 80], &[1, 20, 79]);
        let noise = x0.randn_like();
        let mut nets = DistillNets { student: &mut student, target: &mut target, teacher: &mut teacher };
        let l = ctm_loss_at(&k, &DistillConfig::default(), &mut nets, &x0, &bb, &noise).unwrap();
        assert!(l.double_value(&[]) < 1e-9, "{l:?}");
        // The exact jump to σ_min keeps σ_min·ε of the noise, which DSM's target x₀ does not:
        // pred − x₀ = σ_min·ε, so L_dsm = mean λ(σ)·(√((σ_min ε)⁴ + δ²) − δ).
        let sigma = Tensor::from_slice(&[0.05f32, 1.0, 60.0]);
        let l = dsm_loss_at(&k, DsmTarget::Jump, &mut student, &x0, &sigma, &noise).unwrap().double_value(&[]);
        let want = pseudo_huber(&(&noise * 0.02), &noise.zeros_like(), k.huber_delta(&x0), Some(&k.karras_weights(&sigma).unwrap()));
        let want = want.unwrap().double_value(&[]);
        assert!((l - want).abs() < 1e-4 * want, "{l} vs {want}");
        // CTM's DSM compares the exact denoiser g = x₀ itself: no residual at all.
        let l = dsm_loss_at(&k, DsmTarget::Denoiser, &mut student, &x0, &sigma, &noise).unwrap().double_value(&[]);
        assert!(l < 1e-9, "{l}");
    }

    #[test]
    fn the_consistency_gradient_reaches_the_student_through_the_target_network() {
        let _rng = crate::torch_rng_lock();
        tch::manual_seed(11);
        let k = karras();
        let x0 = x0();
        let w = Tensor::from_slice(&[0.3f32]).set_requires_grad(true);
        let mut student = |xin: &Tensor, _: &Tensor, _: &Tensor| -> anyhow::Result<Tensor> { Ok(xin.f_mul(&w)?) };
        let mut target = |xin: &Tensor, _: &Tensor, _: &Tensor| -> anyhow::Result<Tensor> { Ok(xin.f_mul_scalar(0.7)?) };
        let mut teacher = |xin: &Tensor, _: &Tensor| -> anyhow::Result<Tensor> { Ok(xin.f_mul_scalar(-0.2)?) };
        let bb = bins(&[5, 10, 30], &[40, 50, 60], &[6, 11, 31]);
        let noise = x0.randn_like();
        let cfg = DistillConfig::default();
        let mut nets = DistillNets { student: &mut student, target: &mut target, teacher: &mut teacher };
        let l = ctm_loss_at(&k, &cfg, &mut nets, &x0, &bb, &noise).unwrap();
        assert!(l.requires_grad());
        l.backward();
        let g = w.grad().double_value(&[0]);
        assert!(g.is_finite() && g.abs() > 0.0, "gradient {g}");
        // The reference's no_grad mapping: the same value, but a constant.
        let reference = DistillConfig { ctm_gradient: false, ..cfg };
        let l_ref = ctm_loss_at(&k, &reference, &mut nets, &x0, &bb, &noise).unwrap();
        assert!(!l_ref.requires_grad());
        assert!((l_ref.double_value(&[]) - l.double_value(&[])).abs() < 1e-9);
    }

    #[test]
    fn dsm_sigmas_are_half_grid_half_log_normal() {
        let _rng = crate::torch_rng_lock();
        tch::manual_seed(2);
        let k = karras();
        let s = sample_dsm_sigmas(&k, 0.7, 2001, Device::Cpu).unwrap();
        assert_eq!(s.size(), vec![2001]);
        let grid = s.narrow(0, 0, 1001);
        let lo = k.sigma_at(0.7 * 79.0);
        assert!(grid.min().double_value(&[]) >= lo * 0.999 && grid.max().double_value(&[]) <= 80.0);
        let ln = s.narrow(0, 1001, 1000).log().mean(Kind::Double).double_value(&[]);
        assert!((ln + 1.2).abs() < 0.15, "log-normal half, mean ln σ = {ln}");
    }

    #[test]
    fn distill_losses_sum_with_their_weights() {
        let _rng = crate::torch_rng_lock();
        tch::manual_seed(13);
        let k = karras();
        let x0 = x0();
        let mut student = |xin: &Tensor, _: &Tensor, _: &Tensor| -> anyhow::Result<Tensor> { Ok(xin.f_mul_scalar(0.3)?) };
        let mut target = |xin: &Tensor, _: &Tensor, _: &Tensor| -> anyhow::Result<Tensor> { Ok(xin.f_mul_scalar(0.3)?) };
        let mut teacher = |xin: &Tensor, _: &Tensor| -> anyhow::Result<Tensor> { Ok(xin.zeros_like()) };
        let cfg = DistillConfig { dsm_weight: 2.0, ..DistillConfig::default() };
        let mut nets = DistillNets { student: &mut student, target: &mut target, teacher: &mut teacher };
        let l = distill_losses(&k, &cfg, &mut nets, &x0).unwrap();
        let (c, d, t) = (l.ctm.double_value(&[]), l.dsm.double_value(&[]), l.total.double_value(&[]));
        assert!(c.is_finite() && d > 0.0 && (t - (c + 2.0 * d)).abs() < 1e-6 * t.max(1.0), "{c} {d} {t}");
        let only_dsm = DistillConfig { ctm_weight: 0.0, ..DistillConfig::default() };
        let l = distill_losses(&k, &only_dsm, &mut nets, &x0).unwrap();
        assert_eq!(l.ctm.double_value(&[]), 0.0);
        assert!(distill_losses(&k, &DistillConfig { ode_steps_max: 0, ..cfg }, &mut nets, &x0).is_err());
        let back: DistillConfig = toml::from_str("dsm_xi_max = 0.5").unwrap();
        assert_eq!((back.ode_steps_max, back.dsm_xi_max, back.dsm_target), (1, 0.5, DsmTarget::Jump));
        let ctm: DistillConfig = toml::from_str("dsm_target = \"denoiser\"").unwrap();
        assert_eq!(ctm.dsm_target, DsmTarget::Denoiser);
        assert!(toml::from_str::<DistillConfig>("dsm_target = \"x0\"").is_err());
        assert!(toml::from_str::<DistillConfig>("ode_steps = 2").is_err());
    }
}
