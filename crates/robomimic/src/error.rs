//! [`RobomimicError`]: what can go wrong reading a robomimic hdf5 file. Every variant names the
//! file, and where it applies the group (`data/demo_3/obs`) and the key (`agentview_image`).

use std::path::PathBuf;

/// An error reading a robomimic hdf5 file.
#[derive(Debug, thiserror::Error)]
pub enum RobomimicError {
    #[error("{}: cannot open as an HDF5 file: {source}", file.display())]
    Open {
        file: PathBuf,
        source: hdf5_metno::Error,
    },

    #[error(
        "{}: libhdf5 crashed reading this file (signal {signal}) in the child process that reads every \
         untrusted hdf5 file first; the file is malformed (nothing was loaded)",
        file.display()
    )]
    ReaderCrashed { file: PathBuf, signal: i32 },

    #[error(
        "{}: reading this file did not finish within {seconds} s in the child process that reads every \
         untrusted hdf5 file first (set DIFFPOLICY_HDF5_TIMEOUT_S for a larger bound)",
        file.display()
    )]
    ReaderTimedOut { file: PathBuf, seconds: u64 },

    #[error("{}: missing group `{group}` (a robomimic dataset has `data/demo_N/...`)", file.display())]
    MissingGroup { file: PathBuf, group: String },

    #[error("{}: group `{group}` has no dataset `{key}`", file.display())]
    MissingDataset {
        file: PathBuf,
        group: String,
        key: String,
    },

    #[error("{}: group `{group}` has no attribute `{key}`", file.display())]
    MissingAttr {
        file: PathBuf,
        group: String,
        key: String,
    },

    #[error("{}: reading `{group}/{key}` failed: {source}", file.display())]
    Hdf5 {
        file: PathBuf,
        group: String,
        key: String,
        source: hdf5_metno::Error,
    },

    #[error("{}: `{group}/{key}` has shape {shape:?}, expected {expected}", file.display())]
    WrongRank {
        file: PathBuf,
        group: String,
        key: String,
        shape: Vec<usize>,
        expected: &'static str,
    },

    #[error(
        "{}: `{group}/{key}` has {len} rows, but {against} says {expected}",
        file.display()
    )]
    LengthMismatch {
        file: PathBuf,
        group: String,
        key: String,
        len: usize,
        expected: usize,
        /// What the length was checked against: `num_samples` or another key of the demo.
        against: String,
    },

    #[error("{}: `{group}/{key}` has unsupported type {dtype}", file.display())]
    UnsupportedDtype {
        file: PathBuf,
        group: String,
        key: String,
        dtype: String,
    },

    #[error("{}: `{group}/{key}` is not valid UTF-8: {source}", file.display())]
    NotUtf8 {
        file: PathBuf,
        group: String,
        key: String,
        source: std::string::FromUtf8Error,
    },

    #[error("{}: `{group}/{key}` is not a valid env_args JSON: {source}", file.display())]
    EnvArgsJson {
        file: PathBuf,
        group: String,
        key: String,
        source: serde_json::Error,
    },

    #[error("{}: `{group}/{key}`: {reason}", file.display())]
    BadValue {
        file: PathBuf,
        group: String,
        key: String,
        reason: String,
    },

    #[error(
        "{}: `{group}/{key}` declares {bytes} bytes, over the {limit}-byte limit of one dataset (16 GiB, and at most 1032 bytes per byte of the file: more than the file could hold)",
        file.display()
    )]
    TooLarge {
        file: PathBuf,
        group: String,
        key: String,
        bytes: u64,
        limit: u64,
    },

    #[error("{}: no demo `{demo}` in group `data`", file.display())]
    NoSuchDemo { file: PathBuf, demo: String },

    #[error("{}: mask `mask/{mask}` names `{demo}`, which is not a demo in `data`", file.display())]
    MaskUnknownDemo {
        file: PathBuf,
        mask: String,
        demo: String,
    },

    #[error("cannot write the replay buffer {}: {msg}", path.display())]
    Output { path: PathBuf, msg: String },

    /// `detail`: e.g. ``f64 [7] in `demo_0` but f64 [6] in `demo_1` ``.
    #[error("{}: key `{key}` is {detail}", file.display())]
    InconsistentKey {
        file: PathBuf,
        key: String,
        detail: String,
    },
}

pub type Result<T, E = RobomimicError> = std::result::Result<T, E>;
