//! diffpolicy-distributed: data-parallel training's collectives on PyTorch's own distributed
//! engine, c10d — `ProcessGroupGloo` for CPU tensors, `ProcessGroupNCCL` for CUDA ones, with the
//! `TCPStore` rendezvous — as `torch.distributed` uses them. tch does not wrap c10d, so a small
//! C++ shim (`src/c10d_shim.cpp`, built against the same libtorch) exposes the four calls we need:
//! create a group, all-reduce (sum), broadcast, barrier. Nothing here is a protocol of our own.
//!
//! - [`launch`]: the torchrun environment (`RANK`, `WORLD_SIZE`, `LOCAL_RANK`, `MASTER_ADDR`,
//!   `MASTER_PORT`), read and validated, and a free loopback port for local launches;
//! - [`process_group`]: [`ProcessGroup`], the safe handle, with DDP's bucketed gradient
//!   averaging ([`ProcessGroup::all_reduce_mean`]).
//!
//! Data-parallel SGD (as PyTorch's DistributedDataParallel): every rank starts from rank 0's
//! weights (broadcast), computes the gradient of the mean loss over its shard of the global
//! batch, and the ranks average their gradients, g = (1/W) Σ_r g_r, before clipping and the
//! optimizer step, so that W ranks × batch B step as one process with batch W·B.
pub mod launch;
pub mod process_group;

pub use launch::{free_loopback_port, LaunchEnv};
pub use process_group::{Backend, ProcessGroup};

/// What went wrong in a distributed call; every message names the call and the rank.
#[derive(Debug, thiserror::Error)]
pub enum DistError {
    /// A launch variable is missing or malformed.
    #[error("environment variable {name}: {problem}")]
    Env { name: &'static str, problem: String },
    /// c10d raised an error (rendezvous timeout, a peer that closed its connection, a timeout
    /// in a collective).
    #[error("c10d {call} failed on rank {rank} of {world}: {message}")]
    C10d { call: &'static str, rank: usize, world: usize, message: String },
    /// A tensor that a collective cannot take (for example a non-contiguous one).
    #[error("{0}")]
    Tensor(String),
    #[error(transparent)]
    Torch(#[from] tch::TchError),
}
