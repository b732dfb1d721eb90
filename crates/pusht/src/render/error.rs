//! Errors of the rendering module (only video writing can fail; drawing is infallible).

use std::path::PathBuf;

/// An error while writing a rollout video.
#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    /// Creating or writing the output file failed.
    #[error("writing {path}")]
    Io {
        /// The output path.
        path: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
    /// The GIF encoder failed.
    #[error("encoding GIF {path}: {message}")]
    Gif {
        /// The output path.
        path: PathBuf,
        /// The encoder's message.
        message: String,
    },
    /// No frames were given.
    #[error("no frames to write to {0}")]
    NoFrames(PathBuf),
    /// The frame rate is not a positive finite number.
    #[error("invalid frame rate {0} (must be > 0)")]
    InvalidFps(f64),
    /// An unsupported output size was requested.
    #[error("invalid GIF size {0}: must divide 512 (e.g. 512, 256, 128)")]
    InvalidSize(usize),
}
