//! diffpolicy: Diffusion Policy (Chi et al., RSS 2023) for robot learning, on libtorch (`tch`).
//!
//! Folders name the concepts:
//! - [`diffusion`]: noise schedules, DDPM and DDIM sampling (diffusers' numerics);
//! - [`nn`]: the noise-prediction networks and state-dict loading by reference key names;
//! - [`data`]: normalization and the sequence sampler that cuts demonstrations into windows;
//! - [`train`]: optimizer, LR schedule, EMA, checkpoints and the training loop;
//! - [`consistency`]: the Consistency Policy's maths (EDM schedule and scalings, CTM student,
//!   distillation losses);
//! - [`policy`]: the six policy kinds (diffusion, BC-MSE, LSTM-GMM, IBC, EDM, consistency) behind
//!   one [`policy::Policy`], named inference settings and receding-horizon inference;
//! - [`tasks`] and [`eval`]: where demonstrations come from, and closed-loop evaluation;
//! - [`interop`]: LeRobot and diffusion_policy checkpoints, `diffpolicy predict`, LeRobot export;
//! - [`jobs`] and [`bench`]: whole jobs the CLI runs, and the benchmarks;
//! - [`progress`]: progress bars on a terminal, plain progress lines in logs;
//! - [`fixtures`]: where the golden fixtures are, and the parity checks' tolerances;
//! - [`config`]: TOML run configs with presets and `key=value` overrides.
pub mod config;
pub mod bench;
pub mod consistency;
pub mod data;
pub mod diffusion;
pub mod eval;
pub mod fixtures;
pub mod interop;
pub mod jobs;
mod layer_check;
pub mod nn;
pub mod policy;
pub mod progress;
pub mod tasks;
pub mod train;

pub use tch;

/// Serializes users of libtorch's process-global random generator (training and seeded
/// evaluation), so that two runs in one process cannot interleave their draws and lose their
/// determinism. A panic in a previous holder does not poison it for the next.
pub fn torch_rng_lock() -> std::sync::MutexGuard<'static, ()> {
    static LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());
    LOCK.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}
