//! Push-T, faithful to the reference environment (gym-pusht 0.1.8 / diffusion_policy's `PushTEnv`).
//!
//! See `docs/PUSHT.md` ("Reference facts") for the facts this crate reproduces, and the rest of it for
//! the measured fidelity. No dependency on tch: the environment, its expert and its renderer are
//! plain Rust.
//!
//! * [`env::PushTEnv`]: reset(seed) / step(action) / observations;
//! * [`vec_env::VecPushT`]: N environments stepped together (evaluation interface);
//! * [`expert::PushTExpert`]: the scripted multimodal expert;
//! * [`replay`]: replay recorded actions (`replay_actions`, `replay_safetensors`, `replay_zarr`);
//! * [`demos`]: expert demonstrations into a zarr replay buffer;
//! * [`point_cloud`]: DP3-style point-cloud observations (virtual depth camera, workspace crop,
//!   farthest-point sampling) and `data/point_cloud` for replay buffers;
//! * [`physics`]: the Chipmunk-faithful contact solver; [`coverage`], [`keypoints`], [`reset`],
//!   [`numpy_rng`].
pub mod coverage;
pub mod demos;
pub mod differential;
pub mod env;
pub mod error;
pub mod expert;
pub mod geometry;
pub mod keypoints;
/// numpy's random machinery (re-exported; it lives in `diffpolicy-numpy-rng`).
pub use diffpolicy_numpy_rng as numpy_rng;
pub mod physics;
pub mod point_cloud;
pub mod render;
pub mod replay;
pub mod reset;
pub mod vec_env;
pub mod video;

pub use env::{EnvConfig, ObsType, Observation, PushTEnv, StepInfo};
pub use error::PushTError;
pub use expert::PushTExpert;
pub use demos::{generate_demos, DemoOptions, DemoSummary};
pub use replay::{replay_actions, replay_safetensors, replay_zarr, ReplaySummary};
pub use reset::ResetDistribution;
pub use vec_env::VecPushT;
