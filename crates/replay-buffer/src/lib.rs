//! diffusion_policy's zarr v2 `ReplayBuffer` layout: reading and writing.
//!
//! Reference: `diffusion_policy/common/replay_buffer.py` (Chi et al., RSS 2023) and the shared
//! `pusht_expert_v0.zarr` (docs/PUSHT.md §3). A buffer is a zarr v2 directory store:
//!
//! ```text
//! .zgroup
//! data/.zgroup
//! data/<key>/.zarray + chunks   (N, …) arrays sharing the first (time) dimension
//! meta/.zgroup
//! meta/episode_ends/.zarray + 0 (E,) int64, cumulative episode ends; the last equals N
//! ```
//!
//! - [`ReplayBuffer`]: open + validate, list arrays, read whole arrays, row ranges or episodes
//!   as typed `Vec`s (`u8`, `i64`, `f32`, `f64`).
//! - [`ReplayBufferWriter`]: create a store and append episodes incrementally;
//!   [`write_replay_buffer`] writes everything at once. Same keys, dtypes, Blosc(zstd, 5,
//!   bitshuffle) compressor and [`get_optimal_chunks`] chunking as DP.
//!
//! Chunk decoding and encoding is done by the `zarrs` crate; metadata documents are read and
//! written here so that errors name the key and files match Python zarr's formatting.
pub mod chunks;
pub mod dtype;
pub mod error;
pub mod meta;
pub mod reader;
pub mod writer;

pub use chunks::{get_optimal_chunks, TARGET_CHUNK_BYTES};
pub use dtype::{BufferElement, Dtype};
pub use error::{ReplayBufferError, Result};
pub use meta::{dp_blosc_compressor, ArrayInfo};
pub use reader::{ReplayBuffer, EPISODE_ENDS};
pub use writer::{write_replay_buffer, Column, ColumnData, Field, ReplayBufferWriter, WriterOptions};
