//! [`DatasetError`]: every failure names the file and, where there is one, the field.
use std::path::PathBuf;

/// What can go wrong reading a LeRobot dataset.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    /// A file could not be read.
    #[error("reading {path}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// A file is not what the layout says (bad JSON, a truncated or unreadable parquet, …).
    #[error("{path}: {msg}")]
    Format { path: PathBuf, msg: String },
    /// A field is missing or has the wrong type or shape.
    #[error("{path}: field `{field}`: {msg}")]
    Field { path: PathBuf, field: String, msg: String },
    /// A feature listed in `meta/info.json` is absent from the data.
    #[error("{path}: feature `{feature}` is listed in meta/info.json but is not a column of the data")]
    MissingFeature { path: PathBuf, feature: String },
    /// A frame index outside the dataset.
    #[error("frame index {index} is out of range: the dataset has {len} frames (0..{len})")]
    IndexOutOfRange { index: i64, len: usize },
    /// A `delta_timestamps` offset that is not a whole number of frames.
    #[error("offset {seconds} s of `{key}` is not a multiple of 1/fps = {period} s (within {tolerance_s} s)")]
    Tolerance { key: String, seconds: f64, period: f64, tolerance_s: f64 },
    /// A layout or feature this reader does not handle yet.
    #[error("{path}: {what} is not supported yet")]
    Unsupported { path: PathBuf, what: String },
    /// Reading or writing a zarr replay buffer (a conversion's other side).
    #[error(transparent)]
    ReplayBuffer(#[from] diffpolicy_replay_buffer::ReplayBufferError),
    /// A loader worker thread ended before its batches were done (it panicked).
    #[error("loader worker {worker} stopped before batch {batch}")]
    WorkerStopped { worker: usize, batch: usize },
}

/// Results of this crate.
pub type Result<T> = std::result::Result<T, DatasetError>;
