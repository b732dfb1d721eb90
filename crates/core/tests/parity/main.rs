//! The library's unit-level integration tests and the parity tests against the reference's
//! fixtures, linked into one test binary (one libtorch link instead of one per file). None of
//! them depends on the sequence of libtorch's global generator across tests; the tests that
//! train and sample with seeds are one binary per file in `tests/` (each its own process).
#[path = "../common/mod.rs"]
mod common;
mod color_jitter_parity;
mod dp3_encoder_parity;
mod dp_ckpt_parity;
mod ema_parity;
mod lerobot_parity;
mod scheduler_parity;
mod transformer_parity;
mod unet1d_parity;
mod rgb_encoder;
mod state_dict;
mod normalizer;
mod sampler;
mod lr_schedule;
mod config;
