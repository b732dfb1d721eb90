//! `diffpolicy serve`: one policy behind a gRPC server, for robots.
//!
//! The wire protocol is `proto/diffpolicy/v1/policy.proto` (documented there): `Info`,
//! `Reset(session)`, `Act(session, observation)` and the stateless `PredictChunk(window)`.
//!
//! ```text
//!  clients ──gRPC──► service.rs ── validate (convert.rs) ──► session.rs: per-session queues
//!                        │                                    (T_o observations, T_e actions,
//!                        │                                     optional temporal ensembling)
//!                        ▼  a chunk is needed
//!                   batcher.rs: bounded queue ─► one model thread: gathers the requests that
//!                   arrive together (≤ max_batch, ≤ batch_wait), one batched network call,
//!                   per-request seeded noise (ChaCha) so a sample does not depend on its batch
//! ```
//! The receding horizon is exactly the in-process one ([`diffpolicy_policy::policy::runner`]): the
//! observation queue starts as T_o copies of a session's first observation, and a chunk's T_e
//! actions from step `first_action_step` are executed before the next prediction.
pub mod auth;
pub mod batcher;
pub mod bench;
pub mod codec;

pub mod config;
pub mod convert;
pub mod ensemble;
pub mod service;
pub mod session;

/// The generated protobuf messages, server and client (`diffpolicy.v1`).
#[allow(clippy::all, missing_docs)]
pub mod proto {
    tonic::include_proto!("diffpolicy.v1");
}

pub use config::{ServeConfig, TlsFiles};
pub use service::{serve, Server};
