//! Push-T, faithful to the reference environment (gym-pusht 0.1.8 / diffusion_policy's `PushTEnv`).
//!
//! See `../shared/reference/PUSHT.md` for the facts this crate reproduces. No dependency on tch:
//! the environment, its expert and its renderer are plain Rust.
pub mod geometry;
pub mod render;
