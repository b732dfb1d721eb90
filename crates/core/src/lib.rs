//! diffpolicy: Diffusion Policy (Chi et al., RSS 2023) for robot learning, on libtorch (`tch`).
//!
//! This crate is the top library layer — run configs, training, tasks, evaluation, jobs and
//! benchmarks — and re-exports the crates below it under one name: `diffpolicy-nn` (`nn`,
//! `diffusion`, `consistency`, `progress`, `fixtures`), `diffpolicy-policy` (`data`, `policy`) and
//! `diffpolicy-interop` (`interop`), `diffpolicy-distributed` (`distributed`). ARCHITECTURE.md draws the layers.
//!
//! Folders name the concepts:
//! - [`diffusion`]: noise schedules, DDPM and DDIM sampling (diffusers' numerics);
//! - [`nn`]: the noise-prediction networks and state-dict loading by reference key names;
//! - [`data`]: normalization and the sequence sampler that cuts demonstrations into windows;
//! - [`train`]: checkpoints, data-parallel ranks and the training loop;
//! - [`distributed`]: c10d process groups (Gloo, NCCL) and the torchrun launch environment;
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
pub mod bench;
pub mod config;
pub mod eval;
pub mod jobs;
mod layer_check;
pub mod tasks;
pub mod train;

// The layers below, under the names they have always had here (`diffpolicy::nn`, …).
pub use diffpolicy_distributed as distributed;
pub use diffpolicy_interop as interop;
pub use diffpolicy_onnx as onnx;
pub use diffpolicy_runtime as runtime;
pub use diffpolicy_policy::{atomic, consistency, data, diffusion, fixtures, nn, policy, progress, tch, torch_rng_lock};
