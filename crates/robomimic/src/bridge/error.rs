//! Errors of the bridge. A [`WorkerError`] names the worker's index, the slots it hosts with
//! their seeds, and quotes the tail of its stderr.

use std::fmt;
use std::process::ExitStatus;
use std::time::Duration;

use super::frame::FrameError;

/// What went wrong with one worker.
#[derive(Debug, thiserror::Error)]
pub enum WorkerErrorKind {
    #[error("could not start `{command}`: {source}")]
    Spawn {
        command: String,
        source: std::io::Error,
    },
    #[error("exited during `{cmd}` ({})", status.map_or_else(|| "still running, stdout closed".to_owned(), |s| s.to_string()))]
    Exited {
        cmd: String,
        status: Option<ExitStatus>,
    },
    #[error("wrote a malformed frame during `{cmd}`: {source}")]
    Malformed {
        cmd: String,
        source: Box<FrameError>,
    },
    #[error("no reply to `{cmd}` within {after:?}; the worker was killed")]
    Timeout { cmd: String, after: Duration },
    #[error("refused `{cmd}` (ok=false): {message}")]
    Refused { cmd: String, message: String },
    #[error("reply to `{cmd}` does not follow the protocol: {reason}")]
    BadReply { cmd: String, reason: String },
    #[error("could not send `{cmd}`: {source}")]
    Send {
        cmd: String,
        source: Box<FrameError>,
    },
    #[error("is down since an earlier failure: {reason}")]
    Down { reason: String },
}

impl WorkerErrorKind {
    /// Whether the worker is lost (killed, exited, or its stream out of step) after this error;
    /// after `Refused` and `BadReply` it keeps serving.
    pub fn is_fatal(&self) -> bool {
        !matches!(self, Self::Refused { .. } | Self::BadReply { .. })
    }
}

/// An error of one simulator worker.
#[derive(Debug)]
pub struct WorkerError {
    /// The worker's index in the pool.
    pub worker: usize,
    /// The slots the worker hosts, with the seed of each one's current episode (`None` before
    /// its first reset).
    pub slots: Vec<(usize, Option<u64>)>,
    pub kind: WorkerErrorKind,
    /// The last lines the worker wrote to its stderr.
    pub stderr_tail: String,
}

impl WorkerError {
    /// The seeds of the worker's slots' episodes.
    pub fn seeds(&self) -> Vec<u64> {
        self.slots.iter().filter_map(|&(_, seed)| seed).collect()
    }
}

impl fmt::Display for WorkerError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "simulator worker {}", self.worker)?;
        if !self.slots.is_empty() {
            let slots: Vec<String> = self
                .slots
                .iter()
                .map(|(slot, seed)| match seed {
                    Some(seed) => format!("slot {slot} seed {seed}"),
                    None => format!("slot {slot} not reset"),
                })
                .collect();
            write!(f, " ({})", slots.join(", "))?;
        }
        write!(f, ": {}", self.kind)?;
        if self.stderr_tail.is_empty() {
            write!(f, "\n(its stderr is empty)")
        } else {
            write!(f, "\n--- tail of its stderr ---\n{}", self.stderr_tail)
        }
    }
}

impl std::error::Error for WorkerError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        Some(&self.kind)
    }
}

/// An error of the [`super::Bridge`].
#[derive(Debug, thiserror::Error)]
pub enum BridgeError {
    /// One or more workers failed (see each one's message).
    #[error("{}", .0.iter().map(ToString::to_string).collect::<Vec<_>>().join("\n\n"))]
    Workers(Vec<WorkerError>),
    /// The caller asked for something the pool cannot do (unknown slot, wrong action length...).
    #[error("bridge: {0}")]
    Usage(String),
    /// The workers answered `init` differently.
    #[error(
        "bridge: workers disagree on init: worker 0 says {first}, worker {worker} says {other}"
    )]
    InitMismatch {
        worker: usize,
        first: String,
        other: String,
    },
}
