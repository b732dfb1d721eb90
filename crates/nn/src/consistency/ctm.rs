//! The Consistency Policy student (Prasad et al., RSS 2024): a Consistency Trajectory Model
//! (Kim et al., "Consistency Trajectory Models", ICLR 2024) that jumps along the teacher's
//! probability-flow ODE from any time t to any earlier time s ≤ t (the reference's
//! `CTM_Scheduler.CTM_calc_out`; docs/CONSISTENCY.md).
//!
//! - **Output**: with the configured (by default `boundary`) scalings at t (see [`super::edm`]),
//!   g(x, t, s) = c_skip(t)·x + c_out(t)·F(c_in(t)·x, c_noise(t), c_noise(s)),
//!   G(x, t, s) = (s/t)·x + (1 − s/t)·g(x, t, s),
//!   so G(x, t, t) = x for any F, and G(x, σ_min, ·) = x (c_skip = 1, c_out = 0 there).
//!   For data that is a single point x₀, the exact jump is G(x, t, s) = x₀ + (s/t)·(x − x₀), i.e.
//!   g = x₀.
//! - **Network**: the DP U-Net conditioned on cond = [emb(t) ‖ emb(s) ‖ global], one shared step
//!   encoder applied to both time inputs (the reference's `CTMConditionalUnet1D`). Here it is a
//!   [`StudentNetwork`] closure.
//! - **1-step inference**: x ~ N(0, I) (the reference does not scale by σ_max; see
//!   [`Karras::initial_sample`]), a = G(x, σ_max, σ_min), clamped to [−1, 1].
//! - **Chaining** (multi-step, as CM's Alg. 1, Song et al. 2023): after the first jump, for each
//!   σₖ in the chain: x ← a + σₖ·ε, a ← G(x, σₖ, σ_min), clamped. `chain = { bins = [27, 54] }` is
//!   the reference's 3-step schedule read as grid indices (σ ≈ 12.0 and 0.89); the reference's
//!   own default `['D', 27, 54]` would use σ = 27 then 54 *directly* (re-noising upwards, which
//!   the reference leaves unclear), which `chain = { sigmas = [27.0, 54.0] }` reproduces.
use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};

use super::edm::{time_input, Karras};
use super::{per_batch, per_sample, StudentNetwork};
use crate::diffusion::guidance::{guidance_weight, vjp};
use crate::diffusion::{ChunkGuide, GuideMode, NoiseSource};

/// The re-noising levels of chained inference, after the first σ_max → σ_min jump.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(rename_all = "snake_case")]
pub enum ChainTimes {
    /// Grid indices i ∈ [0, N − 1], re-noised to σ(i) (the reference's 'C' prefix).
    Bins(Vec<i64>),
    /// σ values in [σ_min, σ_max], used directly (the reference's 'D' prefix).
    Sigmas(Vec<f64>),
}

impl Default for ChainTimes {
    fn default() -> Self {
        Self::Bins(Vec::new())
    }
}

/// How the student samples: 1 + len(chain) network evaluations.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq, Default)]
#[serde(deny_unknown_fields, default)]
pub struct StudentSamplingConfig {
    /// The re-noising levels after the first jump; empty (the default) is 1-step inference.
    pub chain: ChainTimes,
}

impl StudentSamplingConfig {
    /// The reference's 3-step chain, as grid indices 27 and 54 (see the [module docs](self)).
    pub fn three_step() -> Self {
        Self { chain: ChainTimes::Bins(vec![27, 54]) }
    }

    /// The number of network evaluations per sample.
    pub fn steps(&self) -> usize {
        1 + match &self.chain {
            ChainTimes::Bins(b) => b.len(),
            ChainTimes::Sigmas(s) => s.len(),
        }
    }

    /// The chain's σ values, checked against the grid of `k`.
    ///
    /// # Errors
    /// A bin outside [0, N − 1], or a σ outside [σ_min, σ_max] (or not finite).
    pub fn sigmas(&self, k: &Karras) -> anyhow::Result<Vec<f64>> {
        match &self.chain {
            ChainTimes::Bins(bins) => bins
                .iter()
                .map(|&i| {
                    if !(0..k.bins()).contains(&i) {
                        anyhow::bail!("chain bin {i} is outside the grid [0, {}]", k.bins() - 1);
                    }
                    Ok(k.sigma_at(i as f64))
                })
                .collect(),
            ChainTimes::Sigmas(sigmas) => sigmas
                .iter()
                .map(|&s| {
                    if !(s.is_finite() && s >= k.sigma_min() && s <= k.sigma_max()) {
                        anyhow::bail!("chain σ {s} is outside [{}, {}]", k.sigma_min(), k.sigma_max());
                    }
                    Ok(s)
                })
                .collect(),
        }
    }
}

/// The student's jump G(x, t, s) = (s/t)·x + (1 − s/t)·g(x, t, s) (see the [module docs](self)),
/// optionally clamped to [−1, 1] (inference only, as the reference).
///
/// # Shapes
/// - `x`: (B, T, D); `t`, `s`: (B,), (1,) or 0-d, s ≤ t; `net` is called with (B, T, D), (B,)
///   and (B,) and must return (B, T, D); returns (B, T, D).
///
/// # Errors
/// σ of the wrong size, the network failing or returning another shape, or a libtorch error.
pub fn jump(k: &Karras, net: &mut StudentNetwork, x: &Tensor, t: &Tensor, s: &Tensor, clamp: bool) -> anyhow::Result<Tensor> {
    let (tb, sb) = (per_batch(t, x)?, per_batch(s, x)?);
    let g = denoiser(k, net, x, &tb, &sb)?;
    let ratio = per_sample(&sb.f_div(&tb)?, x)?;
    let out = x.f_mul(&ratio)?.f_add(&g.f_mul(&ratio.f_neg()?.f_add_scalar(1.0)?)?)?;
    Ok(if clamp { out.f_clamp(-1.0, 1.0)? } else { out })
}

/// The student's denoiser output g(x, t, s) = c_skip(t)·x + c_out(t)·F(c_in(t)·x, c_noise(t),
/// c_noise(s)) (see the [module docs](self)); g(x, t, t) is CTM's denoiser D_θ(x, t), the
/// student's estimate of E[x₀ | x_t], which CTM's own DSM loss trains.
///
/// # Shapes
/// - `x`: (B, T, D); `t`, `s`: (B,), (1,) or 0-d; returns (B, T, D).
///
/// # Errors
/// σ of the wrong size, the network failing or returning another shape, or a libtorch error.
pub fn denoiser(k: &Karras, net: &mut StudentNetwork, x: &Tensor, t: &Tensor, s: &Tensor) -> anyhow::Result<Tensor> {
    let (tb, sb) = (per_batch(t, x)?, per_batch(s, x)?);
    let c = k.scalings(&tb)?;
    let f = net(&x.f_mul(&per_sample(&c.c_in, x)?)?, &time_input(&tb)?, &time_input(&sb)?)?;
    if f.size() != x.size() {
        anyhow::bail!("the student network returned shape {:?} for an input of shape {:?}", f.size(), x.size());
    }
    Ok(f.f_mul(&per_sample(&c.c_out, x)?)?.f_add(&x.f_mul(&per_sample(&c.c_skip, x)?)?)?)
}

/// A (1,) tensor holding σ, for the given batch's device.
fn sigma_tensor(sigma: f64, device: Device) -> anyhow::Result<Tensor> {
    Ok(Tensor::f_from_slice(&[sigma as f32])?.f_to_device(device)?)
}

/// Student inference: the jump σ_max → σ_min from `x_init`, then one re-noise-and-jump per σ in
/// `chain` (see the [module docs](self)); every jump is clamped when the config's `clamp` is set.
/// Runs without gradient tracking. Re-noising draws ε from `noise`.
///
/// # Shapes
/// - `x_init`: (B, T, D), from [`Karras::initial_sample`]; returns (B, T, D).
pub fn sample(k: &Karras, net: &mut StudentNetwork, x_init: &Tensor, chain: &[f64], noise: &mut dyn NoiseSource) -> anyhow::Result<Tensor> {
    let _no_grad = tch::no_grad_guard();
    let clamp = k.config().clamp;
    let dev = x_init.device();
    let s_min = sigma_tensor(k.sigma_min(), dev)?;
    let mut out = jump(k, net, x_init, &sigma_tensor(k.sigma_max(), dev)?, &s_min, clamp)?;
    for &sigma in chain {
        let st = sigma_tensor(sigma, dev)?;
        let eps = noise.randn(&out.size(), out.kind(), dev)?;
        let x = out.f_add(&eps.f_mul(&st.f_to_kind(out.kind())?)?)?;
        out = jump(k, net, &x, &st, &s_min, clamp)?;
    }
    Ok(out)
}

/// [`sample`] for a chunk that continues a committed one (real-time chunking, Black, Galliker &
/// Levine 2025; [`crate::diffusion::guidance`] carries it over to DDPM/DDIM the same way).
///
/// A sample at σ is the flow point A_τ = x/s with τ = 1/(1 + σ) and s = 1 + σ (x = x₀ + σ·ε
/// rescaled), and each jump a = G(x, σ, σ_min) is an Euler step of that flow to τ_min =
/// 1/(1 + σ_min). In [`GuideMode::Vjp`] the step takes the paper's velocity correction,
///
/// ```text
/// a ← a + s_min·(τ_min − τ) · λ_τ · s·(∂a/∂x)ᵀ (W ⊙ (Y − a)),
/// λ_τ = min(β, (1 − τ)/(τ·r_τ²), 1/(τ_min − τ)),
/// ```
///
/// r_τ² = (1 − τ)²/(τ² + (1 − τ)²): the paper's clipped weight, and a cap of 1 on the step's gain
/// λ_τ·(τ_min − τ), which the paper's many small steps never reach but one jump across most of the
/// flow would exceed (from σ_max, or the 3-step chain's σ ≈ 12, the gain would be ≈ β = 5: where
/// the Jacobian is near the identity the correction would overshoot the target by 4 times the
/// error; the chain's last jump, from σ ≈ 0.89, has gain 0.94 and is not capped). The
/// vector–Jacobian product is taken through the network (so
/// `net` must be differentiable); then the frozen prefix (with [`GuideMode::Inpaint`], instead
/// of the correction, the whole soft mask W) is replaced by the target Y, before re-noising, so
/// the chunk returned holds the committed actions exactly. The first jump is taken from σ_max,
/// as [`sample`]'s, whatever `x_init`'s scale.
///
/// # Shapes
/// - `x_init` as [`sample`]; `guide.target` (B, T, D), `guide.weights`, `guide.frozen` (B, T, 1).
pub fn sample_guided(k: &Karras, net: &mut StudentNetwork, x_init: &Tensor, chain: &[f64], noise: &mut dyn NoiseSource, guide: &ChunkGuide) -> anyhow::Result<Tensor> {
    let _no_grad = tch::no_grad_guard();
    anyhow::ensure!(guide.target.size() == x_init.size(), "rtc: the committed chunk is {:?}, the sample {:?}", guide.target.size(), x_init.size());
    anyhow::ensure!(guide.mode != GuideMode::Trained, "rtc-trained continues a prefix with a denoiser trained for it (policy.prefix_conditioning); the consistency student is distilled without one");
    let clamp = k.config().clamp;
    let dev = x_init.device();
    let s_min = sigma_tensor(k.sigma_min(), dev)?;
    let target = guide.target.f_to_kind(x_init.kind())?;
    let mask = match guide.mode {
        GuideMode::Vjp { .. } | GuideMode::VjpPerStep => guide.frozen.f_to_kind(x_init.kind())?,
        GuideMode::Inpaint | GuideMode::Trained => guide.weights.f_maximum(&guide.frozen)?.f_to_kind(x_init.kind())?,
    };
    let tau_min = 1.0 / (1.0 + k.sigma_min());
    let mut x = x_init.shallow_clone();
    let mut out = Tensor::zeros_like(x_init);
    for (i, sigma) in std::iter::once(k.sigma_max()).chain(chain.iter().copied()).enumerate() {
        if i > 0 {
            let eps = noise.randn(&out.size(), out.kind(), dev)?;
            x = out.f_add(&eps.f_mul_scalar(sigma)?)?;
        }
        let st = sigma_tensor(sigma, dev)?;
        out = match guide.mode {
            GuideMode::Vjp { .. } | GuideMode::VjpPerStep => {
                let xg = x.f_detach()?.f_set_requires_grad(true)?;
                let a = tch::with_grad(|| jump(k, net, &xg, &st, &s_min, clamp))?;
                let err = target.f_sub(&a.f_detach()?)?.f_mul(&guide.weights)?;
                let g = vjp(&a, &xg, &err)?;
                let (tau, s) = (1.0 / (1.0 + sigma), 1.0 + sigma);
                // A jump spans most of the flow (τ from ~0 to ~1 in one step), where β alone would
                // give the correction a gain of ~β: the step's gain λ·(τ_min − τ) is also capped
                // at 1 (at most closing the error where the Jacobian is near the identity).
                let lambda = guidance_weight(tau, guide.mode.weight_clip(tau_min - tau)).min(1.0 / (tau_min - tau).max(f64::MIN_POSITIVE));
                let guided = a.f_detach()?.f_add(&g.f_mul_scalar((1.0 + k.sigma_min()) * (tau_min - tau) * lambda * s)?)?;
                if clamp {
                    guided.f_clamp(-1.0, 1.0)?
                } else {
                    guided
                }
            }
            GuideMode::Inpaint | GuideMode::Trained => jump(k, net, &x, &st, &s_min, clamp)?,
        };
        out = out.f_add(&mask.f_mul(&target.f_sub(&out)?)?)?;
    }
    Ok(out)
}

/// The σ_min stop time as a (B,) tensor like `sigma`.
pub(crate) fn sigma_min_like(k: &Karras, sigma: &Tensor) -> anyhow::Result<Tensor> {
    Ok(sigma.f_ones_like()?.f_mul_scalar(k.sigma_min())?.f_to_kind(Kind::Float)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::consistency::testing::{exact_student, karras, point_and_start};
    use crate::diffusion::ReplayNoise;

    #[test]
    fn jump_to_the_same_time_and_from_sigma_min_is_the_identity() {
        let k = karras();
        let (_, x) = point_and_start();
        let mut any = |xin: &Tensor, _: &Tensor, _: &Tensor| -> anyhow::Result<Tensor> { Ok(xin.ones_like().f_mul_scalar(3.0)?) };
        let t = Tensor::from_slice(&[5.0f32, 0.7]);
        assert!(jump(&k, &mut any, &x, &t, &t, false).unwrap().allclose(&x, 1e-6, 1e-7, false), "G(x, t, t) = x");
        let m = Tensor::from_slice(&[0.02f32]);
        assert!(jump(&k, &mut any, &x, &m, &m, false).unwrap().equal(&x), "G(x, σ_min, σ_min) = x");
    }

    #[test]
    fn jump_combines_x_and_g_by_s_over_t_and_passes_both_times() {
        let k = karras();
        let (_, x) = point_and_start();
        let mut times = Vec::new();
        let mut net = |xin: &Tensor, tin: &Tensor, sin: &Tensor| -> anyhow::Result<Tensor> {
            times.push((tin.copy(), sin.copy()));
            Ok(xin.zeros_like())
        };
        let (t, s) = (Tensor::from_slice(&[4.0f32]), Tensor::from_slice(&[1.0f32]));
        let y = jump(&k, &mut net, &x, &t, &s, false).unwrap();
        // F ≡ 0 ⇒ g = c_skip(4)·x, G = (¼ + ¾·c_skip)·x.
        let cs = 0.25 / ((4.0f64 - 0.02).powi(2) + 0.25);
        assert!(y.allclose(&(&x * (0.25 + 0.75 * cs)), 1e-6, 1e-7, false));
        let (tin, sin) = &times[0];
        assert_eq!((tin.size(), sin.size()), (vec![2], vec![2]), "per-sample time inputs");
        assert!((tin.double_value(&[0]) - 250.0 * 4f64.ln()).abs() < 1e-3 && sin.double_value(&[1]).abs() < 1e-6);
    }

    #[test]
    fn one_step_with_an_exact_student_returns_x0() {
        let k = karras();
        let (x0, x) = point_and_start();
        let mut net = exact_student(&k, &x0);
        let mut no_noise = ReplayNoise::new(vec![]);
        let y = sample(&k, &mut net, &x, &[], &mut no_noise).unwrap();
        // Exactly x₀ + (σ_min/σ_max)(x − x₀), clamped: within 2.5e-4·|x − x₀| of x₀.
        let want = (&x0 + (&x - &x0) * (0.02 / 80.0)).clamp(-1.0, 1.0);
        assert!(y.allclose(&want, 1e-5, 1e-6, false), "{y:?} vs {want:?}");
        assert!((&y - &x0).abs().max().double_value(&[]) < 1e-3);
    }

    #[test]
    fn chaining_renoises_and_jumps_again() {
        let k = karras();
        let (x0, x) = point_and_start();
        let cfg = StudentSamplingConfig::three_step();
        let chain = cfg.sigmas(&k).unwrap();
        assert_eq!(cfg.steps(), 3);
        assert!((chain[0] - k.sigma_at(27.0)).abs() < 1e-12 && (chain[1] - k.sigma_at(54.0)).abs() < 1e-12);
        let eps: Vec<Tensor> = (0..2).map(|_| x.ones_like()).collect();
        let mut replay = ReplayNoise::new(eps);
        let mut net = exact_student(&k, &x0);
        let y = sample(&k, &mut net, &x, &chain, &mut replay).unwrap();
        assert_eq!(replay.consumed(), 2, "one ε per re-noising");
        // Each exact jump from a + σₖ·1 lands at x₀ + (σ_min/σₖ)·(a + σₖ − x₀), then is clamped.
        let mut a = (&x0 + (&x - &x0) * (0.02 / 80.0)).clamp(-1.0, 1.0);
        for s in &chain {
            a = (&x0 + (&a + *s - &x0) * (0.02 / s)).clamp(-1.0, 1.0);
        }
        assert!(y.allclose(&a, 1e-4, 1e-5, false), "{y:?} vs {a:?}");
        assert!((&y - &x0).abs().max().double_value(&[]) < 0.03, "{y:?}");
    }

    #[test]
    fn sampling_config_checks_and_parses() {
        let k = karras();
        assert_eq!(StudentSamplingConfig::default().steps(), 1);
        assert!(StudentSamplingConfig { chain: ChainTimes::Bins(vec![80]) }.sigmas(&k).is_err());
        assert!(StudentSamplingConfig { chain: ChainTimes::Sigmas(vec![100.0]) }.sigmas(&k).is_err());
        let c: StudentSamplingConfig = toml::from_str("chain = { sigmas = [27.0, 54.0] }").unwrap();
        assert_eq!(c.sigmas(&k).unwrap(), vec![27.0, 54.0]);
        let c: StudentSamplingConfig = toml::from_str("chain = { bins = [27, 54] }").unwrap();
        assert_eq!(c, StudentSamplingConfig::three_step());
        assert!(toml::from_str::<StudentSamplingConfig>("chains = { bins = [1] }").is_err());
    }
}
