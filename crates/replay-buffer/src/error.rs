//! Errors of the replay-buffer reader and writer. Every variant names the store path and, where
//! there is one, the array key (`data/state`, `meta/episode_ends`, …).

use std::path::PathBuf;

/// An error reading or writing a replay-buffer store.
#[derive(Debug, thiserror::Error)]
pub enum ReplayBufferError {
    /// A filesystem operation failed.
    #[error("{path}")]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
    /// The store has no such array or group.
    #[error("{path}: missing key `{key}`")]
    MissingKey {
        /// The store.
        path: PathBuf,
        /// The missing key.
        key: String,
    },
    /// A `.zarray`/`.zgroup` document is malformed or unsupported.
    #[error("{path}: metadata of `{key}`: {message}")]
    Metadata {
        /// The store.
        path: PathBuf,
        /// The array key.
        key: String,
        /// What is wrong.
        message: String,
    },
    /// An array does not have the element type that was asked for.
    #[error("{path}: `{key}` has dtype {found}, expected {expected}")]
    WrongDtype {
        /// The store.
        path: PathBuf,
        /// The array key.
        key: String,
        /// The requested dtype (zarr v2 spelling, e.g. `<f4`).
        expected: String,
        /// The stored dtype.
        found: String,
    },
    /// Array shapes are inconsistent (different first dimensions, wrong rank, …).
    #[error("{path}: `{key}`: {message}")]
    Shape {
        /// The store.
        path: PathBuf,
        /// The array key.
        key: String,
        /// What is wrong.
        message: String,
    },
    /// `meta/episode_ends` is not a valid cumulative episode index.
    #[error("{path}: `meta/episode_ends`: {message}")]
    EpisodeEnds {
        /// The store.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// A requested episode or row range is out of bounds.
    #[error("{path}: `{key}`: {message}")]
    OutOfRange {
        /// The store.
        path: PathBuf,
        /// The array key (or `meta/episode_ends` for episode indices).
        key: String,
        /// What is out of range.
        message: String,
    },
    /// A chunk file the requested rows need is not in the store (zarr would read it as the fill
    /// value: the data would be silently incomplete).
    #[error("{path}: `{key}`: chunk `{key}/{chunk}` is missing from the store (zarr would read it as zeros; the store is incomplete)")]
    MissingChunk {
        /// The store.
        path: PathBuf,
        /// The array key.
        key: String,
        /// The chunk's key in the array folder (`0.0`).
        chunk: String,
    },
    /// The zarrs library reported an error.
    #[error("{path}: `{key}`: zarr: {message}")]
    Zarr {
        /// The store.
        path: PathBuf,
        /// The array key.
        key: String,
        /// The library's message.
        message: String,
    },
    /// Data given to the writer is inconsistent with the arrays already created.
    #[error("{path}: `{key}`: {message}")]
    Column {
        /// The store.
        path: PathBuf,
        /// The array key.
        key: String,
        /// What is wrong.
        message: String,
    },
    /// The output store exists and overwriting was not requested.
    #[error("{0}: already exists (pass overwrite = true to replace it)")]
    Exists(PathBuf),
}

/// Shorthand result type.
pub type Result<T> = std::result::Result<T, ReplayBufferError>;

/// A zarrs error while handling `key` of the store at `path`.
pub(crate) fn zarr_err(path: &std::path::Path, key: &str, e: impl std::fmt::Display) -> ReplayBufferError {
    ReplayBufferError::Zarr { path: path.to_path_buf(), key: key.to_string(), message: e.to_string() }
}
