//! One simulator worker: a child process speaking the frame protocol on its stdin/stdout.
//!
//! A reader thread turns the child's stdout into frames on a channel, so every wait for a reply
//! has a deadline; another thread keeps the tail of its stderr. A worker that exits, writes a
//! malformed frame or misses a deadline is killed and marked down: its stream can no longer be
//! trusted to be in step. Dropping a [`Worker`] kills its child.

use std::ffi::OsString;
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::mpsc::{self, Receiver, RecvTimeoutError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use serde_json::Value;

use super::error::{WorkerError, WorkerErrorKind};
use super::frame::{read_frame, write_frame, Frame, FrameError};
use super::stderr_tail::{wait_finished, StderrTail, STDERR_TAIL_LINES};

/// How long a failed worker is given to finish writing its stderr and exit.
const LAST_WORDS: Duration = Duration::from_secs(2);

/// The command that starts a worker.
#[derive(Clone, Debug)]
pub struct WorkerCommand {
    pub program: PathBuf,
    pub args: Vec<OsString>,
    /// Working directory (`python/` for the real worker); `None`: ours.
    pub cwd: Option<PathBuf>,
    /// Extra environment variables.
    pub env: Vec<(OsString, OsString)>,
    /// Copy the worker's stderr to ours as well as keeping its tail.
    pub echo_stderr: bool,
}

impl WorkerCommand {
    pub fn new(program: impl Into<PathBuf>) -> Self {
        Self {
            program: program.into(),
            args: Vec::new(),
            cwd: None,
            env: Vec::new(),
            echo_stderr: false,
        }
    }

    /// The real worker: `<venv>/bin/python -m robomimic_sim.worker`, run from `python_dir`
    /// (the repository's `python/`).
    pub fn robomimic_sim(venv: &Path, python_dir: &Path) -> Self {
        Self::new(venv.join("bin").join("python"))
            .arg("-m")
            .arg("robomimic_sim.worker")
            .current_dir(python_dir)
    }

    pub fn arg(mut self, arg: impl Into<OsString>) -> Self {
        self.args.push(arg.into());
        self
    }

    pub fn args<I, S>(mut self, args: I) -> Self
    where
        I: IntoIterator<Item = S>,
        S: Into<OsString>,
    {
        self.args.extend(args.into_iter().map(Into::into));
        self
    }

    pub fn current_dir(mut self, dir: impl Into<PathBuf>) -> Self {
        self.cwd = Some(dir.into());
        self
    }

    pub fn env(mut self, key: impl Into<OsString>, value: impl Into<OsString>) -> Self {
        self.env.push((key.into(), value.into()));
        self
    }

    pub fn echo_stderr(mut self, echo: bool) -> Self {
        self.echo_stderr = echo;
        self
    }

    fn display(&self) -> String {
        let mut s = self.program.display().to_string();
        for a in &self.args {
            s.push(' ');
            s.push_str(&a.to_string_lossy());
        }
        s
    }
}

/// A running worker process.
pub struct Worker {
    index: usize,
    child: Child,
    stdin: Option<ChildStdin>,
    replies: Receiver<Result<Frame, FrameError>>,
    stderr: StderrTail,
    stderr_thread: Option<JoinHandle<()>>,
    down: Option<String>,
}

impl std::fmt::Debug for Worker {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Worker")
            .field("index", &self.index)
            .field("pid", &self.child.id())
            .field("down", &self.down)
            .finish_non_exhaustive()
    }
}

impl Worker {
    /// Starts `command` with piped stdin, stdout and stderr.
    pub fn spawn(index: usize, command: &WorkerCommand) -> Result<Self, WorkerError> {
        let spawn_error = |source: std::io::Error| WorkerError {
            worker: index,
            slots: Vec::new(),
            kind: WorkerErrorKind::Spawn {
                command: command.display(),
                source,
            },
            stderr_tail: String::new(),
        };
        let mut cmd = Command::new(&command.program);
        cmd.args(&command.args)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        if let Some(dir) = &command.cwd {
            cmd.current_dir(dir);
        }
        for (k, v) in &command.env {
            cmd.env(k, v);
        }
        let mut child = cmd.spawn().map_err(spawn_error)?;
        let (stdin, stdout, stderr) =
            match (child.stdin.take(), child.stdout.take(), child.stderr.take()) {
                (Some(i), Some(o), Some(e)) => (i, o, e),
                _ => {
                    let _ = child.kill();
                    let _ = child.wait();
                    return Err(spawn_error(std::io::Error::other(
                        "the child's pipes were not set up",
                    )));
                }
            };
        let tail = StderrTail::default();
        let started = tail
            .spawn_reader(
                stderr,
                command.echo_stderr,
                format!("sim-worker-{index}-stderr"),
            )
            .and_then(|stderr_thread| {
                let (tx, rx) = mpsc::channel();
                std::thread::Builder::new()
                    .name(format!("sim-worker-{index}-stdout"))
                    .spawn(move || {
                        let mut stdout = std::io::BufReader::new(stdout);
                        loop {
                            let frame = read_frame(&mut stdout);
                            let end = frame.is_err();
                            if tx.send(frame).is_err() || end {
                                break;
                            }
                        }
                    })
                    .map(|_| (stderr_thread, rx))
            });
        match started {
            Ok((stderr_thread, replies)) => Ok(Self {
                index,
                child,
                stdin: Some(stdin),
                replies,
                stderr: tail,
                stderr_thread: Some(stderr_thread),
                down: None,
            }),
            Err(e) => {
                let _ = child.kill();
                let _ = child.wait();
                Err(spawn_error(e))
            }
        }
    }

    pub fn index(&self) -> usize {
        self.index
    }

    /// The process id of the child.
    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// `Some(reason)` once the worker has failed for good.
    pub fn down_reason(&self) -> Option<&str> {
        self.down.as_deref()
    }

    pub fn is_up(&self) -> bool {
        self.down.is_none()
    }

    /// The last lines of the worker's stderr.
    pub fn stderr_tail(&self) -> String {
        self.stderr.tail(STDERR_TAIL_LINES)
    }

    fn error(&self, kind: WorkerErrorKind) -> WorkerError {
        WorkerError {
            worker: self.index,
            slots: Vec::new(),
            kind,
            stderr_tail: self.stderr_tail(),
        }
    }

    /// Kills the child, gives its stderr a moment to drain, and marks the worker down.
    fn fail(&mut self, kind: WorkerErrorKind) -> WorkerError {
        self.down.get_or_insert_with(|| kind.to_string());
        self.stdin = None;
        let _ = self.child.kill();
        let _ = self.child.wait();
        if let Some(handle) = &self.stderr_thread {
            wait_finished(handle, LAST_WORDS);
        }
        self.error(kind)
    }

    /// The child's exit status, waiting up to `timeout` for it to exit.
    fn exit_status(&mut self, timeout: Duration) -> Option<std::process::ExitStatus> {
        let deadline = Instant::now() + timeout;
        loop {
            match self.child.try_wait() {
                Ok(Some(status)) => return Some(status),
                Ok(None) if Instant::now() < deadline => {
                    std::thread::sleep(Duration::from_millis(5))
                }
                _ => return None,
            }
        }
    }

    fn exited(&mut self, cmd: &str) -> WorkerError {
        let status = self.exit_status(LAST_WORDS);
        self.fail(WorkerErrorKind::Exited {
            cmd: cmd.to_owned(),
            status,
        })
    }

    /// Sends `frame` (its `cmd` names the request in errors).
    pub fn send(&mut self, frame: &Frame) -> Result<(), WorkerError> {
        let cmd = command_of(frame);
        if let Some(reason) = &self.down {
            return Err(self.error(WorkerErrorKind::Down {
                reason: reason.clone(),
            }));
        }
        let Some(stdin) = self.stdin.as_mut() else {
            return Err(self.exited(&cmd));
        };
        match write_frame(stdin, frame) {
            Ok(()) => Ok(()),
            Err(FrameError::Io(e)) if e.kind() == std::io::ErrorKind::BrokenPipe => {
                Err(self.exited(&cmd))
            }
            Err(source @ FrameError::Io(_)) => Err(self.fail(WorkerErrorKind::Send {
                cmd,
                source: Box::new(source),
            })),
            // Encoding errors are ours; the worker saw nothing and is still in step.
            Err(source) => Err(self.error(WorkerErrorKind::Send {
                cmd,
                source: Box::new(source),
            })),
        }
    }

    /// Waits up to `timeout` for the next frame. `cmd` names the request in errors.
    pub fn recv(&mut self, cmd: &str, timeout: Duration) -> Result<Frame, WorkerError> {
        if let Some(reason) = &self.down {
            return Err(self.error(WorkerErrorKind::Down {
                reason: reason.clone(),
            }));
        }
        match self.replies.recv_timeout(timeout) {
            Ok(Ok(frame)) => Ok(frame),
            Ok(Err(FrameError::Eof)) | Err(RecvTimeoutError::Disconnected) => Err(self.exited(cmd)),
            Ok(Err(source)) => {
                // A frame cut short by the worker's death is an exit, not garbage.
                let truncated = matches!(source, FrameError::Truncated { .. });
                if truncated && self.exit_status(Duration::from_millis(200)).is_some() {
                    Err(self.exited(cmd))
                } else {
                    Err(self.fail(WorkerErrorKind::Malformed {
                        cmd: cmd.to_owned(),
                        source: Box::new(source),
                    }))
                }
            }
            Err(RecvTimeoutError::Timeout) => Err(self.fail(WorkerErrorKind::Timeout {
                cmd: cmd.to_owned(),
                after: timeout,
            })),
        }
    }

    /// Checks a reply's `ok` (and turns `ok: false` into [`WorkerErrorKind::Refused`]).
    pub fn check_ok(&self, cmd: &str, reply: Frame) -> Result<Frame, WorkerError> {
        match reply.header.get("ok") {
            Some(Value::Bool(true)) => Ok(reply),
            Some(Value::Bool(false)) => {
                let message = match reply.header.get("error") {
                    Some(Value::String(s)) => s.clone(),
                    Some(other) => other.to_string(),
                    None => "(no `error` given)".to_owned(),
                };
                Err(self.error(WorkerErrorKind::Refused {
                    cmd: cmd.to_owned(),
                    message,
                }))
            }
            _ => Err(self.error(WorkerErrorKind::BadReply {
                cmd: cmd.to_owned(),
                reason: "no boolean `ok` in the header".to_owned(),
            })),
        }
    }

    /// `send`, `recv` and `check_ok`.
    pub fn call(&mut self, frame: &Frame, timeout: Duration) -> Result<Frame, WorkerError> {
        let cmd = command_of(frame);
        self.send(frame)?;
        let reply = self.recv(&cmd, timeout)?;
        self.check_ok(&cmd, reply)
    }

    /// Waits up to `timeout` for the child to exit by itself (after `close`), then kills it.
    /// Returns whether it exited by itself.
    pub fn wait_exit(&mut self, timeout: Duration) -> bool {
        self.stdin = None;
        let exited = self.exit_status(timeout).is_some();
        if !exited {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
        self.down.get_or_insert_with(|| "closed".to_owned());
        exited
    }
}

impl Drop for Worker {
    fn drop(&mut self) {
        self.stdin = None;
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The `cmd` of a request frame, for messages.
pub(crate) fn command_of(frame: &Frame) -> String {
    frame
        .header
        .get("cmd")
        .and_then(Value::as_str)
        .unwrap_or("?")
        .to_owned()
}
