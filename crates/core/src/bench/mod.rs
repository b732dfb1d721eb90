//! Benchmarks (never timed tests): each measures one thing a user cares about and reports it
//! from a command they can rerun.
//!
//! - [`unet`]: the Push-T ConditionalUnet1D against PyTorch eager on the same libtorch
//!   (`diffpolicy bench unet`);
//! - [`policy`]: the batch-1 latency of one action chunk, for several checkpoints and inference
//!   settings side by side, with ratios (`diffpolicy bench policy`);
//! - [`boundaries`]: one episode's executed actions around the chunk boundaries, per execution
//!   strategy (`diffpolicy bench boundaries`);
//! - [`control`]: the end-to-end control rate of a closed Push-T loop that asks for a chunk every
//!   T_e steps (`diffpolicy bench control`).
pub mod boundaries;
pub mod control;
pub mod policy;
pub mod unet;

pub use unet::*;
