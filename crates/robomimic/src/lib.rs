//! The robomimic tasks (Lift, Can, Square, Transport): robomimic's hdf5 datasets, diffusion_policy's
//! rotation conversions for absolute actions, and the bridge to robosuite's Python simulator.
//!
//! - [`hdf5`]: [`RobomimicFile`] reads robomimic's hdf5 layout (`data/demo_N/{obs, next_obs,
//!   actions, rewards, dones, states}`, `mask/<filter>`, `env_args`) into [`Array`]s.
//! - [`rotation`]: diffusion_policy's `RotationTransformer('axis_angle', 'rotation_6d')` with
//!   pytorch3d's conventions, and the 7-d ⇄ 10-d (14-d ⇄ 20-d) absolute-action conversions.
//! - [`task`]: the tasks' environments, observation keys, arms and episode limits.
//! - [`convert`]: a robomimic file to diffusion_policy's zarr replay-buffer layout.
//! - [`bridge`]: the Rust side of the simulator protocol of `BRIDGE.md`: the frame codec, one
//!   [`bridge::Worker`] per Python process, and the [`bridge::Bridge`] pool.
//!
//! This crate depends on no diffpolicy crate but the replay-buffer layout, and not on libtorch.

pub mod array;
pub mod bridge;
pub mod convert;
pub mod error;
pub mod hdf5;
pub mod isolation;
pub mod rotation;
pub mod task;

pub use array::{Array, ArrayData, Dtype, ShapeError};
pub use error::RobomimicError;
pub use task::Task;
pub use hdf5::{canonical_obs_key, DatasetInfo, Demo, DemoRead, EnvArgs, KeyInfo, RobomimicFile};
