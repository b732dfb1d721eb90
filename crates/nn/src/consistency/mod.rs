//! Consistency Policy (Prasad et al., RSS 2024): an EDM teacher (Karras et al., NeurIPS 2022) and a
//! CTM-style consistency-distilled student (Kim et al., ICLR 2024) that acts in 1–3 network
//! evaluations instead of Diffusion Policy's 10–100.
//!
//! Noise is added in the variance-exploding form of EDM, x_σ = x₀ + σ·ε, with σ ∈ [σ_min, σ_max]
//! (0.02 … 80) on Karras's ρ = 7 grid of 80 bins. The pieces, one file per concept:
//! - [`edm`]: the σ grid, the c_skip/c_out/c_in preconditioning (with the reference's `boundary`
//!   variant), the network time input 250·ln σ, the log-normal σ draw, the Karras loss weights,
//!   the Heun ODE sampler and the teacher's training loss;
//! - [`loss`]: the pseudo-Huber loss of the reference, with iCT's δ rule (Song & Dhariwal 2023);
//! - [`ctm`]: the student G(x, t, s) = (s/t)·x + (1 − s/t)·g and its 1-step and chained inference;
//! - [`distill`]: the (t, s, u) bin draws, the teacher's Heun step t → u, and the distillation
//!   losses (consistency + DSM);
//! - [`warm_start`]: the student's initial weights from the teacher's (zero stop-time columns).
//!
//! The networks are closures, so the maths works with any module that can map
//! (c_in·x, time input[, stop-time input]) to an output of x's shape: a [`Network`] F for the
//! teacher, a [`StudentNetwork`] for the student (two time inputs, see [`ctm`]). Both are called
//! with per-sample time inputs of shape (B,), already in the network's scale (250·ln σ, see
//! [`edm::time_input`]).
//!
//! docs/CONSISTENCY.md records the reference's parameterization; where this port departs from the
//! reference (the consistency loss's gradient, the chaining times), the item's docs say so.
use tch::Tensor;

pub mod ctm;
pub mod distill;
pub mod edm;
pub mod loss;
/// Closed-form test networks, also used by the policy crate's tests (not a public API).
#[doc(hidden)]
pub mod testing;
pub mod warm_start;

pub use ctm::{ChainTimes, StudentSamplingConfig};
pub use distill::{CtmBins, DistillConfig, DistillLosses, DistillNets, DsmTarget};
pub use edm::{Karras, KarrasConfig, Scaling, Scalings};
pub use loss::{ict_delta, pseudo_huber};
pub use warm_start::student_state_from_teacher;

/// The teacher's raw network F: (c_in·x, time input) ↦ output, with
/// D(x, σ) = c_skip(σ)·x + c_out(σ)·F(c_in(σ)·x, 250·ln σ).
///
/// # Shapes
/// (B, T, D) and (B,) ↦ (B, T, D).
pub type Network<'a> = dyn FnMut(&Tensor, &Tensor) -> anyhow::Result<Tensor> + 'a;

/// The student's raw network F: (c_in(t)·x, time input of t, time input of s) ↦ output.
///
/// # Shapes
/// (B, T, D), (B,) and (B,) ↦ (B, T, D).
pub type StudentNetwork<'a> = dyn FnMut(&Tensor, &Tensor, &Tensor) -> anyhow::Result<Tensor> + 'a;

/// A denoiser D(x, σ) ↦ estimate of x₀ (what the ODE sampler steps with).
///
/// # Shapes
/// (B, T, D) and σ (B,) ↦ (B, T, D).
pub type Denoiser<'a> = dyn FnMut(&Tensor, &Tensor) -> anyhow::Result<Tensor> + 'a;

/// Reshapes per-sample σ to broadcast against `x`: σ of shape (B,), (1,) or () becomes
/// (B or 1, 1, …, 1) with x's rank, in x's kind and on x's device.
///
/// # Shapes
/// - `sigma`: (B,), (1,) or 0-d; `x`: (B, …);
/// - returns (B or 1, 1, …, 1).
pub(crate) fn per_sample(sigma: &Tensor, x: &Tensor) -> anyhow::Result<Tensor> {
    let xs = x.size();
    let n = match sigma.size().as_slice() {
        [] => 1,
        [n] => *n,
        other => anyhow::bail!("σ must be (B,), (1,) or 0-d, got shape {other:?}"),
    };
    if xs.is_empty() || (n != 1 && n != xs[0]) {
        anyhow::bail!("σ of shape {:?} does not match a batch of shape {xs:?}", sigma.size());
    }
    let mut shape = vec![1i64; xs.len()];
    shape[0] = n;
    Ok(sigma.f_to_device(x.device())?.f_to_kind(x.kind())?.f_reshape(shape)?)
}

/// σ of shape (B,), (1,) or () as a (B,) vector in x's kind and on x's device, B = x.size()[0].
///
/// # Shapes
/// - `sigma`: (B,), (1,) or 0-d; `x`: (B, …); returns (B,).
pub(crate) fn per_batch(sigma: &Tensor, x: &Tensor) -> anyhow::Result<Tensor> {
    let Some(&b) = x.size().first() else { anyhow::bail!("expected a batch (B, …), got a 0-d tensor") };
    let s = match sigma.dim() {
        0 => sigma.f_reshape([1])?,
        1 => sigma.shallow_clone(),
        _ => anyhow::bail!("σ must be (B,), (1,) or 0-d, got shape {:?}", sigma.size()),
    };
    let n = s.size()[0];
    if n != b && n != 1 {
        anyhow::bail!("σ of shape {:?} does not match batch size {b}", sigma.size());
    }
    Ok(s.f_to_device(x.device())?.f_to_kind(x.kind())?.f_expand([b], false)?)
}
