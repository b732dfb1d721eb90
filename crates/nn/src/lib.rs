//! diffpolicy-nn: the bottom layer of diffpolicy (Diffusion Policy, Chi et al., RSS 2023) —
//! tensors and networks, and the maths of diffusion and consistency models, on libtorch (`tch`).
//! Nothing here knows about policies, data or training.
//!
//! - [`nn`]: the noise-prediction networks (ConditionalUnet1D, TransformerForDiffusion), the
//!   image and point-cloud encoders, AdamW, and state-dict loading by reference key names;
//! - [`diffusion`]: noise schedules, DDPM and DDIM sampling (diffusers' numerics);
//! - [`consistency`]: the Consistency Policy's maths (EDM schedule and scalings, CTM student,
//!   distillation losses);
//! - [`atomic`]: files written whole or not at all (checkpoints, outputs, reports);
//! - [`progress`]: progress bars on a terminal, plain progress lines in logs;
//! - [`fixtures`]: where the golden fixtures are, and the parity checks' tolerances.
pub mod atomic;
pub mod consistency;
pub mod diffusion;
pub mod fixtures;
pub mod nn;
pub mod progress;

pub use tch;

/// Serializes users of libtorch's process-global random generator (training and seeded
/// evaluation), so that two runs in one process cannot interleave their draws and lose their
/// determinism. A panic in a previous holder does not poison it for the next.
pub fn torch_rng_lock() -> std::sync::MutexGuard<'static, ()> {
    static LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());
    LOCK.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}
