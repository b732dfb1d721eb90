//! Files written whole or not at all: the bytes go to a temporary file in the same folder, which
//! is fsynced and renamed over the target (then the folder is fsynced, where the OS allows), so a
//! crash leaves either the old file or the complete new one. Checkpoints, safetensors outputs,
//! eval.json and every report go through [`write_atomic`]. [`FileError`] is the one I/O error.
use std::io::Write;
use std::path::{Path, PathBuf};

/// A failed file operation: what was being done (`read`, `write`, `rename into place`, …), to
/// which file. Every crate's I/O errors carry one, so a message always names the file.
#[derive(Debug, thiserror::Error)]
#[error("cannot {op} {path}")]
pub struct FileError {
    pub op: &'static str,
    pub path: PathBuf,
    #[source]
    pub source: std::io::Error,
}

/// Writes `bytes` to `path` atomically; on error the temporary file is removed and `path` is
/// untouched. The folder must exist ([`create_parent`] makes it).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), FileError> {
    let fail = |op: &'static str, p: &Path| {
        let path = p.to_path_buf();
        move |source| FileError { op, path, source }
    };
    let file_name = path.file_name().ok_or_else(|| {
        fail("write", path)(std::io::Error::new(std::io::ErrorKind::InvalidInput, "the path has no file name"))
    })?;
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let mut tmp_name = std::ffi::OsString::from(".");
    tmp_name.push(file_name);
    tmp_name.push(format!(".tmp.{}", std::process::id()));
    let tmp = dir.join(tmp_name);
    let write = || -> Result<(), FileError> {
        let mut f = std::fs::File::create(&tmp).map_err(fail("create", &tmp))?;
        f.write_all(bytes).map_err(fail("write", &tmp))?;
        f.sync_all().map_err(fail("sync", &tmp))?;
        drop(f);
        std::fs::rename(&tmp, path).map_err(fail("rename into place", path))
    };
    if let Err(e) = write() {
        let _ = std::fs::remove_file(&tmp);
        return Err(e);
    }
    // Persist the rename itself; opening a folder for sync is not possible everywhere.
    if let Ok(d) = std::fs::File::open(&dir) {
        let _ = d.sync_all();
    }
    Ok(())
}

/// Reads a text file, naming it on failure.
pub fn read_to_string(path: &Path) -> Result<String, FileError> {
    std::fs::read_to_string(path).map_err(|source| FileError { op: "read", path: path.to_path_buf(), source })
}

/// Reads a file's bytes, naming it on failure.
pub fn read(path: &Path) -> Result<Vec<u8>, FileError> {
    std::fs::read(path).map_err(|source| FileError { op: "read", path: path.to_path_buf(), source })
}

/// Creates the folder `path` goes in, if it is missing.
pub fn create_parent(path: &Path) -> Result<(), FileError> {
    match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => {
            std::fs::create_dir_all(d).map_err(|source| FileError { op: "create the folder of", path: path.to_path_buf(), source })
        }
        _ => Ok(()),
    }
}

/// Writes `value` as pretty JSON to `path` atomically, creating its folder (reports: eval.json,
/// tables, summaries).
pub fn write_json<T: serde::Serialize>(path: &Path, value: &T) -> anyhow::Result<()> {
    let text = serde_json::to_string_pretty(value)?;
    create_parent(path)?;
    Ok(write_atomic(path, text.as_bytes())?)
}

/// Reads a JSON report back (an eval.json, an evaluation point), naming the file in the error and,
/// when it does not parse as `T`, what it should have been (`what`: "a Push-T eval.json", …).
pub fn read_json<T: serde::de::DeserializeOwned>(path: &Path, what: &str) -> anyhow::Result<T> {
    let text = read_to_string(path)?;
    Ok(serde_json::from_str(&text).map_err(|e| anyhow::anyhow!("{} is not {what}: {e}", path.display()))?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn writes_whole_files_and_leaves_nothing_behind_on_error() {
        let dir = std::env::temp_dir().join(format!("diffpolicy-atomic-{}", std::process::id()));
        let path = dir.join("sub").join("a.json");
        write_json(&path, &serde_json::json!({"x": 1})).unwrap();
        assert_eq!(std::fs::read_to_string(&path).unwrap(), "{\n  \"x\": 1\n}");
        write_atomic(&path, b"second").unwrap();
        let missing = write_atomic(&dir.join("no_dir").join("b"), b"x").unwrap_err();
        assert!(missing.to_string().contains("no_dir"), "{missing}");
        assert_eq!(std::fs::read(&path).unwrap(), b"second");
        // A folder where the file should go: the rename fails, the temporary file is removed.
        let blocked = dir.join("blocked");
        std::fs::create_dir_all(blocked.join("inner")).unwrap();
        let err = write_atomic(&blocked, b"x").unwrap_err();
        assert!(err.to_string().contains("blocked"), "{err}");
        let left: Vec<_> = std::fs::read_dir(&dir).unwrap().filter_map(|e| e.ok()).filter(|e| e.file_name().to_string_lossy().contains(".tmp.")).collect();
        assert!(left.is_empty(), "{left:?}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
