//! Reading an untrusted hdf5 file in a child process first.
//!
//! hdf5 files are parsed by libhdf5, a C library: a malformed file can make it read out of bounds
//! and crash the whole process (found by fuzzing: a variable-length attribute whose global-heap
//! reference points nowhere segfaults in `H5HG_read`, `crates/fuzz/findings/`). Rust cannot catch
//! that, and a training run or a policy server must not die of a file a stranger sent. So every
//! file is first read whole in a forked child — the same reads, in the same library, on the same
//! bytes, hence the same outcome — and the parent reads it only if the child ended normally:
//!
//! - the child exits (whatever Rust-level errors it met, which the parent's own read reports);
//! - killed by a signal → [`RobomimicError::ReaderCrashed`] with the file and the signal;
//! - still running after the bound (120 s + 1 s per 20 MB, or `DIFFPOLICY_HDF5_TIMEOUT_S`) →
//!   killed, [`RobomimicError::ReaderTimedOut`].
//!
//! `DIFFPOLICY_HDF5_IN_PROCESS=1` skips the child (for a debugger). Where `fork` is unavailable
//! (not unix, or it fails) the file is read in process, as before.
use std::path::Path;
use std::time::{Duration, Instant};

use crate::error::RobomimicError;

/// Runs `read` on `path` in a forked child and reports how the child ended (module docs).
#[cfg(unix)]
pub fn probe(path: &Path, read: impl FnOnce()) -> Result<(), RobomimicError> {
    if std::env::var_os("DIFFPOLICY_HDF5_IN_PROCESS").is_some_and(|v| v != "0") {
        return Ok(());
    }
    let bytes = std::fs::metadata(path).map_or(0, |m| m.len());
    let seconds = std::env::var("DIFFPOLICY_HDF5_TIMEOUT_S").ok().and_then(|s| s.parse().ok()).unwrap_or(120 + bytes / 20_000_000);
    // Fork while holding the hdf5 crate's library lock, so that no other thread is inside
    // libhdf5 at that instant (its state would be copied half-updated). The child's one thread is
    // the copy of this one and so owns the copied lock: it runs `read` inside this closure, its
    // hdf5 calls re-enter the lock without touching the mutex (which may record waiters that do
    // not exist in the child), and it never lets go of it, leaving by `_exit`.
    // SAFETY: the child runs only `read` on this thread (libhdf5 and allocation; glibc's
    // allocator re-initialises its locks in the child) and ends with `_exit`, never returning
    // into the parent's frames or running its exit handlers.
    let pid = hdf5_metno::sync::sync(|| {
        let pid = unsafe { libc::fork() };
        if pid == 0 {
            close_inherited_files();
            let code = match std::panic::catch_unwind(std::panic::AssertUnwindSafe(read)) {
                Ok(()) => 0,
                Err(_) => 1,
            };
            // SAFETY: ends the child without touching the parent's state.
            unsafe { libc::_exit(code) }
        }
        pid
    });
    if pid < 0 {
        return Ok(()); // no child: read in process
    }
    let deadline = Instant::now() + Duration::from_secs(seconds);
    let mut pause = Duration::from_millis(1);
    loop {
        let mut status = 0;
        // SAFETY: waits for our own child.
        let r = unsafe { libc::waitpid(pid, &mut status, libc::WNOHANG) };
        if r == pid {
            if libc::WIFSIGNALED(status) {
                return Err(RobomimicError::ReaderCrashed { file: path.to_owned(), signal: libc::WTERMSIG(status) });
            }
            return Ok(());
        }
        if r < 0 {
            return Ok(()); // reaped elsewhere (SIGCHLD ignored): read in process
        }
        if Instant::now() > deadline {
            // SAFETY: our own child.
            unsafe {
                libc::kill(pid, libc::SIGKILL);
                libc::waitpid(pid, &mut status, 0);
            }
            return Err(RobomimicError::ReaderTimedOut { file: path.to_owned(), seconds });
        }
        std::thread::sleep(pause);
        pause = (pause * 2).min(Duration::from_millis(50));
    }
}

/// Closes every file descriptor above stderr in the child: it inherited the parent's, and a
/// copy of one that libhdf5 holds locked (`flock`, as for a file being written) would keep the
/// lock until the child ended, so the parent could not reopen its own file meanwhile.
#[cfg(unix)]
fn close_inherited_files() {
    #[cfg(target_os = "linux")]
    // SAFETY: closes descriptors of this (child) process only.
    if unsafe { libc::syscall(libc::SYS_close_range, 3u32, u32::MAX, 0u32) } == 0 {
        return;
    }
    // SAFETY: as above, one descriptor at a time up to the limit.
    let max = unsafe { libc::sysconf(libc::_SC_OPEN_MAX) }.clamp(256, 65_536) as i32;
    for fd in 3..max {
        unsafe { libc::close(fd) };
    }
}

/// Without `fork`: read in process.
#[cfg(not(unix))]
pub fn probe(_path: &Path, _read: impl FnOnce()) -> Result<(), RobomimicError> {
    Ok(())
}
