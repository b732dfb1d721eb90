//! Errors: each names the file (or the pickle inside it) and what is wrong.
use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    /// Not a torch.save zip archive, or an entry that cannot be read.
    #[error("{path}: {msg}")]
    Archive { path: PathBuf, msg: String },
    /// A malformed or unsupported pickle stream.
    #[error("{file}: the pickle at byte {offset}: {msg}")]
    Pickle { file: String, offset: usize, msg: String },
    /// A global outside the allow-list: what Python's unpickler would have imported and run.
    #[error("{file}: refused the global `{module}.{name}`: it is not one of the data types a checkpoint may name (Python's unpickler would import and call it; nothing was run)")]
    Refused { file: String, module: String, name: String },
    /// A tensor whose view does not fit its storage.
    #[error("{path}: the tensor over storage `{key}`: {msg}")]
    Tensor { path: PathBuf, key: String, msg: String },
}

pub type Result<T> = std::result::Result<T, Error>;
