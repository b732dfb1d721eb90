//! Sampling a chunk that continues actions already committed: real-time chunking (RTC; Black,
//! Galliker & Levine, "Real-Time Execution of Action Chunking Flow Policies", 2025) for DDPM and
//! DDIM.
//!
//! While a robot executes the last d actions of its current chunk, the next chunk is being
//! sampled; those d actions are committed. RTC samples the next chunk so that it agrees with them
//! and, with decaying weight, with the rest of the current chunk where the two overlap, so the
//! switch between chunks has no jump. The target `Y` is the current chunk re-indexed onto the new
//! one (normalized, (B, T, D)); `W` (B, T, 1) holds the paper's soft mask (eq. 5): 1 on the
//! committed prefix, `c·(e^c − 1)/(e − 1)` with `c = (H − s − i)/(H − s − d + 1)` over the rest of
//! the overlap, 0 beyond it ([`rtc_weights`]).
//!
//! # The guidance (mode [`GuideMode::Vjp`])
//! RTC is stated for flow matching: A_τ = τ·A_1 + (1 − τ)·ε, Â_1 = A_τ + (1 − τ)·v, and the
//! guided velocity is
//!
//!   v' = v + min(β, (1 − τ)/(τ·r_τ²)) · (Y − Â_1)ᵀ diag(W) ∂Â_1/∂A_τ,  r_τ² = (1 − τ)²/(τ² + (1 − τ)²),
//!
//! with the vector–Jacobian product taken through the network, and β = 5. A diffusion sample
//! x_t = √ᾱ_t·x_0 + √(1 − ᾱ_t)·ε is that interpolation rescaled: with s_t = √ᾱ_t + √(1 − ᾱ_t),
//! A = x_t / s_t and τ = √ᾱ_t / s_t, the denoiser's x̂_0 is exactly Â_1 and v = x̂_0 − ε̂; DDIM
//! (η = 0) is then exactly an Euler step of this flow, A_prev = A + (τ_prev − τ)·v. So the
//! guidance is applied as the paper writes it: Δv = λ_τ·s_t·(∂x̂_0/∂x_t)ᵀ W (Y − x̂_0) (the VJP
//! is taken with respect to x_t, and ∂/∂A = s_t·∂/∂x_t), and the step moves the sample by the
//! Euler increment of the correction, x_prev += s_prev·(τ_prev − τ)·Δv, on top of the sampler's
//! own step. The correction is added after the step rather than folded into x̂_0, because
//! `clip_sample` clamps x̂_0 to [−1, 1], and a clamped corrected x̂_0 would no longer be the
//! flow's Euler step. For DDPM the same increment is added to the stochastic step.
//!
//! The denoiser Â_1 is the x̂_0 the sampler steps with: clipped when `clip_sample`, so the error
//! and its VJP go through the clamp (zero gradient where x̂_0 is clipped). This matters for an
//! epsilon model at DDPM's first timesteps: with the squared-cosine schedule ᾱ_99 ≈ 2·10⁻⁷, and
//! the unclipped x̂_0 = (x_t − √(1 − ᾱ)·ε̂)/√ᾱ and its Jacobian are thousands of times the sample;
//! guided through them, DDPM-100's correction diverged and its chunks came out as noise (a flow
//! policy's Â_1 = A + (1 − τ)·v has no such factor, which is why the paper needs none).
//!
//! # The clip per step (mode [`GuideMode::VjpPerStep`], strategy `rtc-step`)
//! The paper clips the weight at β = 5 for a flow sampled in 5 Euler steps (Δτ = 0.2), which
//! bounds one step's gain λ·Δτ by 1: the correction at most closes the error where the Jacobian
//! is the identity. With DDIM-10's and DDPM-100's smaller steps the same β bounds the gain far
//! lower (0.12 at DDIM-10's last step, Δτ ≈ 0.025), and on a trained Push-T policy, whose
//! denoiser answers its input along the error with a gain of only 0.05–0.2 before the last step
//! (`RUST_LOG=diffpolicy_nn=debug`), the guided chunk barely moves towards the committed one.
//! This mode keeps the paper's weight but clips it at 1/Δτ instead of β, the paper's own bound
//! on the step's gain (equal to its β = 5 at 5 uniform steps, and the bound the consistency
//! student's one-jump guidance uses).
//!
//! # Inpainting
//! In both modes the committed prefix is frozen: after every step its entries are replaced by the
//! target noised to the next timestep with the chunk's own initial noise (√ᾱ_prev·Y +
//! √(1 − ᾱ_prev)·x_T, no extra draws), and by Y itself after the last step, so the returned chunk
//! holds the committed actions exactly. The cheaper mode [`GuideMode::Inpaint`] skips the VJP
//! and blends the whole overlap the same way with the soft weights W (the paper's "soft masking"
//! without guidance): one network evaluation per step instead of a forward and a backward.
//!
//! # Training-time conditioning (mode [`GuideMode::Trained`], strategy `rtc-trained`)
//! The follow-up to RTC ("Training-Time Action Conditioning for Efficient Real-Time Chunking",
//! Black et al., 2025) moves the work into training: the denoiser is trained on windows whose
//! committed prefix enters clean (not noised) and is left out of the loss, so it learns to
//! continue a prefix it is given. Sampling then needs no guidance and no extra network pass: the
//! frozen prefix is the clean target Y at every step, from x_T on, and the rest of the chunk is
//! denoised as usual. On a denoiser trained without it this is hard inpainting of clean values
//! the network never saw among noisy ones; `policy.prefix_conditioning` trains for it.
use tch::{Kind, Tensor};

use super::noise::NoiseSource;
use super::{DiffusionError, PredictionType, Scheduler};

/// How the overlap with the committed chunk is imposed.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum GuideMode {
    /// The paper's guidance through the denoiser's vector–Jacobian product, clipped at `beta`.
    Vjp { beta: f64 },
    /// The same guidance with its weight clipped per step instead: λ ≤ 1/Δτ, so one step's gain
    /// λ·Δτ is at most 1 (module docs, "The clip per step").
    VjpPerStep,
    /// Inpainting only: the overlap replaced by the noised target with the soft weights.
    Inpaint,
    /// For a denoiser trained with its committed prefix clean (training-time action
    /// conditioning, module docs): the prefix is the clean target at every step, the rest is
    /// sampled freely.
    Trained,
}

impl GuideMode {
    /// The clip of the guidance weight for a step from τ to τ + `dtau`: β ([`GuideMode::Vjp`]),
    /// 1/Δτ ([`GuideMode::VjpPerStep`]), or 0 when inpainting (no guidance).
    pub fn weight_clip(self, dtau: f64) -> f64 {
        match self {
            Self::Vjp { beta } => beta,
            Self::VjpPerStep => 1.0 / dtau.max(f64::MIN_POSITIVE),
            Self::Inpaint | Self::Trained => 0.0,
        }
    }
}

/// The target and weights of one guided sampling call.
pub struct ChunkGuide {
    /// The committed chunk on the new chunk's indices, normalized: (B, T, D).
    pub target: Tensor,
    /// The soft mask W: (B, T, 1), in [0, 1].
    pub weights: Tensor,
    /// 1 on the committed prefix (frozen exactly), 0 elsewhere: (B, T, 1).
    pub frozen: Tensor,
    pub mode: GuideMode,
}

/// The paper's soft mask over a horizon of `horizon` indices, for a chunk whose step `start` is
/// the present (T_o − 1 in diffusion policy's chunks), with `delay` committed actions from there
/// and `exec` actions executed per chunk: indices before `start` 0 (past, never executed), then
/// `delay` ones, then the decaying overlap up to `horizon − exec` (exclusive), then 0.
pub fn rtc_weights(horizon: usize, start: usize, delay: usize, exec: usize) -> Vec<f32> {
    let h = horizon.saturating_sub(start) as f64; // the paper's H, counted from the present
    let (d, s) = (delay as f64, exec as f64);
    (0..horizon)
        .map(|j| {
            if j < start {
                return 0.0;
            }
            let i = (j - start) as f64;
            if i < d {
                1.0
            } else if i < h - s {
                let c = (h - s - i) / (h - s - d + 1.0);
                (c * (c.exp() - 1.0) / (std::f64::consts::E - 1.0)) as f32
            } else {
                0.0
            }
        })
        .collect()
}

impl Scheduler {
    /// [`Scheduler::sample`] with the chunk guided towards `guide`'s committed chunk (module
    /// docs). The model is called with gradient tracking on its input in [`GuideMode::Vjp`], so
    /// it must be differentiable (a tch network, not under `no_grad` inside the closure).
    ///
    /// # Shapes
    /// - `x_t`: (B, T, D); `guide.target` (B, T, D), `guide.weights` and `guide.frozen`
    ///   (B, T, 1); returns x_0, (B, T, D).
    pub fn sample_guided(
        &self,
        x_t: Tensor,
        num_inference_steps: usize,
        model: &mut dyn FnMut(&Tensor, i64) -> anyhow::Result<Tensor>,
        noise: &mut dyn NoiseSource,
        guide: &ChunkGuide,
    ) -> anyhow::Result<Tensor> {
        let size = x_t.size();
        anyhow::ensure!(guide.target.size() == size, "rtc: the committed chunk is {:?}, the sample {size:?}", guide.target.size());
        let x_init = x_t.shallow_clone();
        // Where the sample is replaced: the frozen prefix, or the whole soft mask when inpainting.
        let mask = match guide.mode {
            GuideMode::Vjp { .. } | GuideMode::VjpPerStep | GuideMode::Trained => guide.frozen.f_to_kind(x_t.kind())?,
            GuideMode::Inpaint => guide.weights.f_maximum(&guide.frozen)?.f_to_kind(x_t.kind())?,
        };
        let target = guide.target.f_to_kind(x_t.kind())?;
        // A prefix-trained denoiser sees its prefix clean from the first step on.
        let clean = guide.mode == GuideMode::Trained;
        // x·(1 − m) + y·m puts y where m = 1 exactly (x + m·(y − x) does to round-off).
        let keep = mask.f_neg()?.f_add_scalar(1.0)?;
        let put = |x: &Tensor, y: &Tensor| -> Result<Tensor, tch::TchError> { x.f_mul(&keep)?.f_add(&y.f_mul(&mask)?) };
        let mut x = if clean { put(&x_t, &target)? } else { x_t };
        for t in self.f_timesteps(num_inference_steps)? {
            let a_t = f64::from(self.alphas_cumprod()[t as usize]);
            let prev_t = self.prev_timestep(t, num_inference_steps);
            let ((tau, _), (tau_prev, s_prev)) = (flow(a_t), flow(f64::from(self.alpha_prod_prev(prev_t))));
            let (out, dv) = match guide.mode {
                GuideMode::Vjp { .. } | GuideMode::VjpPerStep => {
                    let (out, dv) = self.guided_velocity(&x, t, a_t, guide.mode.weight_clip(tau_prev - tau), model, guide)?;
                    (out, Some(dv))
                }
                GuideMode::Inpaint | GuideMode::Trained => (model(&x, t)?, None),
            };
            x = self.f_step(&out, t, &x, num_inference_steps, noise)?;
            if let Some(dv) = dv {
                let inc = dv.f_mul_scalar(s_prev * (tau_prev - tau))?;
                trace_step(t, tau, tau_prev, &inc, guide)?;
                x = x.f_add(&inc)?;
            }
            let y = if prev_t >= 0 && !clean {
                let a_prev = f64::from(self.alphas_cumprod()[prev_t as usize]);
                target.f_mul_scalar(a_prev.sqrt())?.f_add(&x_init.f_mul_scalar((1.0 - a_prev).sqrt())?)?
            } else {
                target.shallow_clone()
            };
            x = if clean { put(&x, &y)? } else { x.f_add(&mask.f_mul(&y.f_sub(&x)?)?)? };
        }
        Ok(x)
    }

    /// The model output at (x, t) and the RTC velocity correction Δv (module docs).
    fn guided_velocity(
        &self,
        x: &Tensor,
        t: i64,
        a_t: f64,
        beta: f64,
        model: &mut dyn FnMut(&Tensor, i64) -> anyhow::Result<Tensor>,
        guide: &ChunkGuide,
    ) -> anyhow::Result<(Tensor, Tensor)> {
        let (sa, sb) = (a_t.sqrt(), (1.0 - a_t).max(0.0).sqrt());
        let (tau, s) = flow(a_t);
        let xg = x.f_detach()?.f_set_requires_grad(true)?;
        let (out, x0) = tch::with_grad(|| -> anyhow::Result<(Tensor, Tensor)> {
            let out = model(&xg, t)?;
            let x0 = match self.config().prediction_type {
                PredictionType::Epsilon => xg.f_sub(&out.f_mul_scalar(sb)?)?.f_div_scalar(sa)?,
                PredictionType::Sample => out.shallow_clone(),
            };
            // The denoiser the sampler steps with: x̂_0 clipped when `clip_sample` (module docs).
            let cfg = self.config();
            let x0 = if cfg.clip_sample { x0.f_clamp(-cfg.clip_sample_range, cfg.clip_sample_range)? } else { x0 };
            Ok((out, x0))
        })?;
        let err = guide.target.f_sub(&x0.f_detach()?)?.f_mul(&guide.weights)?;
        let g = vjp(&x0, &xg, &err)?;
        if tracing::enabled!(tracing::Level::DEBUG) {
            // How much the denoiser's output answers its input along the error: |Jᵀe| / |e|.
            let (e, je) = (f64::try_from(err.f_norm()?)?, f64::try_from(g.f_norm()?)?);
            tracing::debug!(t, tau, error = e, vjp = je, gain = je / e.max(f64::MIN_POSITIVE), "rtc guidance: weighted error and its vector-Jacobian product");
        }
        Ok((out.f_detach()?, g.f_mul_scalar(guidance_weight(tau, beta) * s)?))
    }
}

/// A debug event with the size of one step's guidance increment (`RUST_LOG=diffpolicy_nn=debug`).
fn trace_step(t: i64, tau: f64, tau_prev: f64, inc: &Tensor, guide: &ChunkGuide) -> anyhow::Result<()> {
    if tracing::enabled!(tracing::Level::DEBUG) {
        let overlap = guide.weights.f_gt(0.0)?.f_to_kind(inc.kind())?;
        let on = f64::try_from(inc.f_mul(&overlap)?.f_abs()?.f_max()?)?;
        tracing::debug!(t, tau, tau_prev, increment_max = on, "rtc guidance: the step's increment on the overlap (normalized actions)");
    }
    Ok(())
}

/// (∂y/∂x)ᵀ · err, as the gradient of <y, err> with err held constant; `y` was computed from `x`
/// (which requires grad) with gradients on.
pub(crate) fn vjp(y: &Tensor, x: &Tensor, err: &Tensor) -> anyhow::Result<Tensor> {
    let inner = tch::with_grad(|| y.f_mul(err).and_then(|p| p.f_sum(Kind::Float)))?;
    let grads = Tensor::f_run_backward(&[inner], &[x], false, false)?;
    Ok(grads.into_iter().next().ok_or_else(|| DiffusionError::Shape { what: "rtc vjp", expected: "one gradient".into(), got: vec![] })?)
}

/// The paper's clipped guidance weight at flow time τ: min(β, (1 − τ)/(τ·r_τ²)), with
/// r_τ² = (1 − τ)²/(τ² + (1 − τ)²).
pub(crate) fn guidance_weight(tau: f64, beta: f64) -> f64 {
    let r2 = (1.0 - tau).powi(2) / (tau * tau + (1.0 - tau).powi(2));
    beta.min((1.0 - tau) / (tau * r2).max(f64::MIN_POSITIVE))
}

/// τ = √ᾱ / s and s = √ᾱ + √(1 − ᾱ): the time and scale of the flow that a diffusion sample at
/// ᾱ rescales (module docs).
fn flow(alpha_prod: f64) -> (f64, f64) {
    let (sa, sb) = (alpha_prod.sqrt(), (1.0 - alpha_prod).max(0.0).sqrt());
    (sa / (sa + sb), sa + sb)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::diffusion::{SamplerKind, SchedulerConfig, TorchNoise};

    /// `rtc-trained` hands the model its committed prefix clean at every step, from x_T on, and
    /// returns it exactly; elsewhere the sample is the model's.
    #[test]
    fn a_prefix_trained_denoiser_sees_its_prefix_clean_at_every_step() {
        let _rng = crate::torch_rng_lock(); // seeds and draws from the global generator
        for sampler in [SamplerKind::Ddpm, SamplerKind::Ddim] {
            let s = Scheduler::new(&SchedulerConfig { sampler, ..SchedulerConfig::default() }).unwrap();
            let (b, h, d) = (2i64, 16i64, 3i64);
            let target = Tensor::arange(b * h * 2, (Kind::Float, tch::Device::Cpu)).reshape([b, h, 2]).f_div_scalar(100.0).unwrap();
            let frozen: Vec<f32> = (0..h).map(|j| f32::from(u8::from((1..1 + d).contains(&j)))).collect();
            let frozen = Tensor::from_slice(&frozen).reshape([1, h, 1]).repeat([b, 1, 1]);
            let guide = ChunkGuide { target: target.shallow_clone(), weights: frozen.shallow_clone(), frozen: frozen.shallow_clone(), mode: GuideMode::Trained };
            let mut calls = 0;
            let mut model = |x: &Tensor, _t: i64| -> anyhow::Result<Tensor> {
                calls += 1;
                let seen = x.f_mul(&frozen)?;
                let want = target.f_mul(&frozen)?;
                anyhow::ensure!(seen.allclose(&want, 0.0, 0.0, false), "call {calls}: the prefix is not the clean target");
                Ok(x.f_mul_scalar(0.1)?)
            };
            tch::manual_seed(5);
            let x_t = Tensor::randn([b, h, 2], (Kind::Float, tch::Device::Cpu));
            let out = s.sample_guided(x_t, 10, &mut model, &mut TorchNoise, &guide).unwrap();
            assert_eq!(calls, 10, "{sampler:?}: one network call per step, no guidance pass");
            assert!(out.f_mul(&frozen).unwrap().allclose(&target.f_mul(&frozen).unwrap(), 0.0, 0.0, false), "{sampler:?}: the returned prefix is the committed one exactly");
            let rest = frozen.f_neg().unwrap().f_add_scalar(1.0).unwrap();
            assert!(!out.f_mul(&rest).unwrap().allclose(&target.f_mul(&rest).unwrap(), 1e-3, 1e-3, false), "{sampler:?}: past the prefix the sample is free");
        }
    }

    #[test]
    fn the_soft_mask_is_the_papers() {
        // H = 16, present at index 1, d = 3, s = 8: past 0, three committed ones, decay to index 7.
        let w = rtc_weights(16, 1, 3, 8);
        assert_eq!(w[0], 0.0);
        assert_eq!(&w[1..4], &[1.0, 1.0, 1.0]);
        assert!(w[4] < 1.0 && w[4] > w[5] && w[5] > w[6] && w[6] > 0.0, "{w:?}");
        assert!(w[7] > 0.0 && w[8..].iter().all(|&v| v == 0.0), "{w:?}");
        // c = (H − s − i)/(H − s − d + 1) with the paper's H = 15 counted from the present.
        let c = (15.0 - 8.0 - 3.0) / (15.0 - 8.0 - 3.0 + 1.0);
        let want = c * (f64::exp(c) - 1.0) / (std::f64::consts::E - 1.0);
        assert!((f64::from(w[4]) - want).abs() < 1e-6, "{} vs {want}", w[4]);
        assert!(rtc_weights(16, 1, 0, 8)[1] < 1.0, "no committed prefix without a delay");
    }
}
