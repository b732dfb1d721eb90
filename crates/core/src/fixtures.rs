//! Where the golden fixtures live: `$DIFFPOLICY_FIXTURES`, else `../shared/fixtures` beside the
//! workspace root. A missing folder is an error, never a silent skip.
use std::path::PathBuf;

/// The workspace root (two levels above this crate's manifest).
pub fn workspace_root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..").join("..")
}

/// The fixtures folder, checked to exist.
pub fn fixtures_dir() -> std::io::Result<PathBuf> {
    let dir = match std::env::var_os("DIFFPOLICY_FIXTURES") {
        Some(d) => PathBuf::from(d),
        None => workspace_root().join("..").join("shared").join("fixtures"),
    };
    if dir.is_dir() {
        Ok(dir)
    } else {
        Err(std::io::Error::new(
            std::io::ErrorKind::NotFound,
            format!(
                "fixtures folder {} not found: set DIFFPOLICY_FIXTURES or place ../shared/fixtures beside the workspace",
                dir.display()
            ),
        ))
    }
}

/// A file inside the fixtures folder, checked to exist.
pub fn fixture(name: &str) -> std::io::Result<PathBuf> {
    let p = fixtures_dir()?.join(name);
    if p.exists() {
        Ok(p)
    } else {
        Err(std::io::Error::new(std::io::ErrorKind::NotFound, format!("fixture {} is missing", p.display())))
    }
}

/// The shared data folder (`../shared/data`), holding the Push-T expert zarr.
pub fn shared_data_dir() -> PathBuf {
    match std::env::var_os("DIFFPOLICY_SHARED_DATA") {
        Some(d) => PathBuf::from(d),
        None => workspace_root().join("..").join("shared").join("data"),
    }
}
