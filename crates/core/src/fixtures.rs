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

/// How far a result is from a reference tensor, as the parity tests report it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Deviation {
    /// max |got − want|.
    pub max_abs: f64,
    /// max |got − want| / max |want|, the relative error the fixtures' tolerances refer to.
    pub rel_to_max: f64,
    /// max |got − want| / (|want| + 1e-6), elementwise.
    pub elem_rel: f64,
}

/// The [`Deviation`] of `got` from `want` (same shapes).
pub fn deviation(got: &tch::Tensor, want: &tch::Tensor) -> Result<Deviation, tch::TchError> {
    let d = got.f_sub(want)?.f_abs()?;
    let max_abs = d.f_max()?.f_double_value(&[])?;
    let scale = want.f_abs()?.f_max()?.f_double_value(&[])?;
    let elem_rel = d.f_div(&want.f_abs()?.f_add_scalar(1e-6)?)?.f_max()?.f_double_value(&[])?;
    Ok(Deviation { max_abs, rel_to_max: max_abs / scale, elem_rel })
}

impl std::fmt::Display for Deviation {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "max |err| = {:.3e}, max |err| / max |ref| = {:.3e}, max elementwise rel = {:.3e}",
            self.max_abs, self.rel_to_max, self.elem_rel
        )
    }
}

/// The fixtures' float32 parity check: `got` has `want`'s shape, its error relative to max |want|
/// is below 1e-5, and it is `allclose(want, rtol 1e-5, atol 1e-6)`. Prints the [`Deviation`]
/// under `label` and returns it; an `Err` says what failed.
pub fn check_parity(label: &str, got: &tch::Tensor, want: &tch::Tensor) -> Result<Deviation, String> {
    if got.size() != want.size() {
        return Err(format!("{label}: output shape {:?}, reference {:?}", got.size(), want.size()));
    }
    let dev = deviation(got, want).map_err(|e| format!("{label}: {e}"))?;
    println!("{label} parity: {dev}");
    if !(dev.rel_to_max < 1e-5) || !got.allclose(want, 1e-5, 1e-6, false) {
        return Err(format!("{label}: not within rel 1e-5 / allclose(rtol 1e-5, atol 1e-6) of the reference: {dev}"));
    }
    Ok(dev)
}
