//! The runtime's one error type: every message names the file, tensor, key or input at fault.

/// What can go wrong loading or running a policy without libtorch.
#[derive(Debug, thiserror::Error)]
pub enum RuntimeError {
    #[error("cannot read {path}")]
    Io { path: String, source: std::io::Error },
    #[error("{path} is not a diffpolicy checkpoint the runtime can read: {message}")]
    Format { path: String, message: String },
    #[error("weights: missing tensor `{0}`")]
    MissingTensor(String),
    #[error("weights: tensor `{name}` has shape {got:?}, expected {expected:?}")]
    Shape { name: String, expected: Vec<usize>, got: Vec<usize> },
    #[error("weights: tensor `{name}` holds {value}: the checkpoint is damaged or diverged in training")]
    NonFinite { name: String, value: f32 },
    #[error("the native runtime cannot run this checkpoint: {0}")]
    Unsupported(String),
    #[error("invalid config value for `{key}`: {message}")]
    Config { key: String, message: String },
    #[error("invalid input: {0}")]
    Input(String),
}

/// The runtime's result type.
pub type Result<T> = std::result::Result<T, RuntimeError>;
