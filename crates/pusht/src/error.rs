//! Errors of the Push-T crate (thiserror).
use std::path::PathBuf;

/// Everything the environment's fallible API can report.
#[derive(Debug, thiserror::Error)]
pub enum PushTError {
    /// Reading or writing a file failed.
    #[error("{path}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// A safetensors file could not be parsed or written.
    #[error("{path}: invalid safetensors: {message}")]
    Safetensors { path: PathBuf, message: String },
    /// A required tensor is absent.
    #[error("{path}: missing key `{key}`")]
    MissingKey { path: PathBuf, key: String },
    /// A tensor has the wrong shape.
    #[error("{path}: key `{key}` has shape {found:?}, expected {expected}")]
    BadShape { path: PathBuf, key: String, found: Vec<usize>, expected: String },
    /// A tensor has the wrong dtype.
    #[error("{path}: key `{key}` has dtype {found}, expected {expected}")]
    BadDtype { path: PathBuf, key: String, found: String, expected: String },
    /// The input holds no `E.states`/`E.actions` episode.
    #[error("{path}: no episode (a prefix E with both `E.states` and `E.actions`) found")]
    NoEpisodes { path: PathBuf },
    /// A zarr replay buffer could not be read or written.
    #[error(transparent)]
    ReplayBuffer(#[from] diffpolicy_replay_buffer::ReplayBufferError),
    /// A rollout video could not be written.
    #[error(transparent)]
    Render(#[from] crate::render::RenderError),
    /// An episode index past the end of a dataset.
    #[error("{path}: episode {index} out of range (the dataset has {n_episodes} episodes)")]
    EpisodeOutOfRange { path: PathBuf, index: usize, n_episodes: usize },
    /// A vectorized call got the wrong number of inputs.
    #[error("expected {expected} {what}, got {found}")]
    BatchSize { what: &'static str, expected: usize, found: usize },
    /// A point-cloud configuration or depth camera that cannot be rendered.
    #[error("invalid point-cloud configuration: {message}")]
    InvalidPointCloudConfig { message: String },
    /// A raw state with a NaN or infinite entry.
    #[error("state {state:?} is not finite")]
    NonFiniteState { state: [f64; 5] },
    /// No depth pixel survived the workspace crop (nothing above the table inside the workspace
    /// is in view), so there is nothing to sample.
    #[error("empty point cloud: no point above the table inside the workspace is in view of the camera")]
    EmptyPointCloud,
    /// A replay-buffer row whose point cloud could not be made.
    #[error("{path}: `{key}` row {row}: {message}")]
    BadRow { path: PathBuf, key: String, row: usize, message: String },
    /// The input replay buffer has no episode.
    #[error("{path}: the replay buffer has no episodes")]
    EmptyReplayBuffer { path: PathBuf },
    /// The input already has the array that would be added.
    #[error("{path}: already has `{key}`")]
    KeyExists { path: PathBuf, key: String },
    /// The output path exists; it is never overwritten.
    #[error("{path}: already exists (refusing to overwrite it)")]
    OutputExists { path: PathBuf },
}
