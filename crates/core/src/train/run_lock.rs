//! One trainer per run folder: `run_dir/.lock`, an advisory OS lock (`flock`) that the kernel
//! releases when the process ends, however it ends (a SIGKILL leaves no stale lock). A second
//! trainer pointed at the same `--out` is refused with a message instead of interleaving its
//! checkpoints and logs with the first's.
//!
//! Under the lock no other writer can be running, so the temporary files that a write killed
//! mid-way left behind (`.latest.safetensors.tmp.PID`, see `atomic::write_atomic`) are removed
//! when the lock is taken.
//!
//! The lock is re-entrant within a process: a job that takes it (to write `config.toml`) and
//! then calls the trainer, which takes it too, holds it once.
use std::collections::HashSet;
use std::fs::{File, OpenOptions, TryLockError};
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use anyhow::Context;

/// The run folders this process holds.
static HELD: Mutex<Option<HashSet<PathBuf>>> = Mutex::new(None);

/// The lock of one run folder, released on drop.
#[derive(Debug)]
pub struct RunLock {
    /// The lock file and the folder it guards, when this guard took it (None: an outer guard in
    /// this process holds it).
    held: Option<(File, PathBuf)>,
}

impl RunLock {
    /// Takes `run_dir`'s lock (the folder must exist) and removes stale temporary files.
    ///
    /// # Errors
    /// Another process holds it (naming the folder), or the lock file cannot be created (a
    /// read-only folder).
    pub fn acquire(run_dir: &Path) -> anyhow::Result<Self> {
        let key = run_dir.canonicalize().with_context(|| format!("cannot resolve the run folder {}", run_dir.display()))?;
        let mut held = HELD.lock().unwrap_or_else(|p| p.into_inner());
        let set = held.get_or_insert_with(HashSet::new);
        if set.contains(&key) {
            return Ok(Self { held: None });
        }
        let file = lock_file(run_dir)?;
        for dir in [run_dir.to_path_buf(), run_dir.join("checkpoints")] {
            remove_stale_temporaries(&dir);
        }
        set.insert(key.clone());
        Ok(Self { held: Some((file, key)) })
    }
}

impl Drop for RunLock {
    fn drop(&mut self) {
        if let Some((_file, key)) = self.held.take() {
            if let Some(set) = HELD.lock().unwrap_or_else(|p| p.into_inner()).as_mut() {
                set.remove(&key);
            }
            // The file closes here, which releases the OS lock.
        }
    }
}

/// Opens `run_dir/.lock` and takes its OS lock without waiting.
fn lock_file(run_dir: &Path) -> anyhow::Result<File> {
    let path = run_dir.join(".lock");
    let file = OpenOptions::new().create(true).truncate(false).write(true).open(&path).with_context(|| format!("cannot create the run lock {}", path.display()))?;
    match file.try_lock() {
        Ok(()) => Ok(file),
        Err(TryLockError::WouldBlock) => anyhow::bail!(
            "{} is in use by another training run (it holds {}): wait for it to finish, or train into another --out",
            run_dir.display(),
            path.display()
        ),
        Err(TryLockError::Error(e)) => Err(e).with_context(|| format!("cannot lock {}", path.display())),
    }
}

/// Whether `name` is a temporary of `atomic::write_atomic`: `.<file>.tmp.<pid>`.
fn is_temporary(name: &str) -> bool {
    name.starts_with('.') && name.rsplit_once(".tmp.").is_some_and(|(_, pid)| !pid.is_empty() && pid.chars().all(|c| c.is_ascii_digit()))
}

/// Removes the temporaries of interrupted writes in `dir` (not recursive; errors ignored: a
/// file that cannot be removed is only wasted space).
fn remove_stale_temporaries(dir: &Path) {
    let Ok(entries) = std::fs::read_dir(dir) else { return };
    for e in entries.flatten() {
        let name = e.file_name().to_string_lossy().into_owned();
        if is_temporary(&name) && e.path().is_file() {
            match std::fs::remove_file(e.path()) {
                Ok(()) => tracing::info!("removed {}, left by an interrupted checkpoint write", e.path().display()),
                Err(err) => tracing::warn!("cannot remove {}: {err}", e.path().display()),
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn temporaries_are_recognized() {
        assert!(is_temporary(".latest.safetensors.tmp.1234"));
        assert!(!is_temporary("latest.safetensors"));
        assert!(!is_temporary(".latest.safetensors.tmp."));
        assert!(!is_temporary(".lock"));
    }

    #[test]
    fn a_second_holder_in_another_process_is_refused_and_stale_files_go() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::create_dir_all(dir.path().join("checkpoints")).unwrap();
        let stale = dir.path().join("checkpoints/.latest.safetensors.tmp.99999");
        std::fs::write(&stale, b"partial").unwrap();
        let outer = RunLock::acquire(dir.path()).unwrap();
        assert!(!stale.exists(), "the stale temporary is removed under the lock");
        // Re-entrant in this process.
        let inner = RunLock::acquire(dir.path()).unwrap();
        drop(inner);
        // Another holder (a second open file description, as another process has) is refused,
        // naming the folder, while the outer guard lives; the lock is free once it is dropped.
        let e = lock_file(dir.path()).unwrap_err().to_string();
        assert!(e.contains("in use by another training run") && e.contains(&dir.path().display().to_string()), "{e}");
        drop(outer);
        lock_file(dir.path()).expect("released on drop");
    }
}
