//! The bridge to robosuite: the Rust side of the protocol in `crates/robomimic/BRIDGE.md`.
//!
//! The policy stays in Rust, the simulator in Python: a [`Bridge`] starts N worker processes
//! (`<venv>/bin/python -m robomimic_sim.worker` from `python/`, see
//! [`WorkerCommand::robomimic_sim`]), each hosting several environments ("slots"), and talks to
//! each over its stdin/stdout in frames ([`frame`]): a 4-byte little-endian header length, a
//! JSON header, then raw little-endian arrays, at most 256 MiB in all.
//!
//! Requests: `init` (task, abs_action, cameras, image_size, video_camera, video_size), `reset`
//! (slots with seeds), `step` (slots and an `(S, A)` f64 `action`), `render`, `state`, `close`.
//! A worker that exits, writes a malformed frame, misses a deadline or answers `ok: false` is
//! reported with its index, its slots' seeds and the tail of its stderr ([`WorkerError`]):
//! never a silent hang.

pub mod error;
pub mod frame;
mod pool;
pub mod stderr_tail;
mod worker;

pub use error::{BridgeError, WorkerError, WorkerErrorKind};
pub use frame::{encode_frame, read_frame, write_frame, Frame, FrameError, MAX_FRAME_BYTES};
pub use pool::{
    Bridge, BridgeConfig, InitInfo, InitRequest, Observation, Replies, SlotFrame, SlotReset,
    SlotState, SlotStep, Timeouts,
};
pub use worker::{Worker, WorkerCommand};
