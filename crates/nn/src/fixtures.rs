//! Where the golden fixtures live: `$DIFFPOLICY_FIXTURES`, else `../shared/fixtures` beside the
//! workspace root. A missing folder is an error, never a silent skip.
use std::path::PathBuf;

/// The workspace root (two levels above this crate's manifest).
pub fn workspace_root() -> PathBuf {
    PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").unwrap_or_else(|_| env!("CARGO_MANIFEST_DIR").to_string())).join("..").join("..")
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
    /// max |want|, the scale of the reference.
    pub scale: f64,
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
    Ok(Deviation { max_abs, scale, rel_to_max: max_abs / scale, elem_rel })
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

/// The relative tolerances of the parity tests. Every comparison of floats that come out of
/// libtorch is made relative to the largest magnitude of the reference (`max |got − want| /
/// max |want|`), never as an absolute number: the same libtorch picks other kernels (AVX-512, AVX2,
/// oneDNN or not) on other CPUs, and their float32 sums round differently in the last bits, so an
/// absolute bound tuned on one CPU fails on another as soon as the values are large (Push-T actions
/// are pixels, up to ~512).
///
/// Why these numbers: float32 carries 24 bits (ε = 6e-8). One network evaluation sums a few
/// thousand products per output, whose rounding differs between kernels by some 1e-7 of the output
/// scale. A sampler loop feeds each step's output into the next, and a DDIM or DDPM step contracts
/// rather than amplifies such differences, so the loop ends within the same order: measured up to
/// 3.6e-6 (an AMD EPYC, AVX2, against fixtures made on an Intel CPU with AVX-512; 8 DDIM steps
/// through a BatchNorm ResNet-18 and a U-Net). The bound is the fixtures' stated 1e-5.
pub mod tol {
    /// One evaluation of a network or op against its reference, in float32.
    pub const FORWARD: f64 = 1e-5;
    /// A whole sampler loop (several network evaluations, then unnormalization) against the
    /// reference's, in float32.
    pub const SAMPLER: f64 = 1e-5;
    /// Elementwise float32 arithmetic (no long sums) against the same recursion in float64: a few
    /// roundings of 6e-8 each.
    pub const ELEMENTWISE: f64 = 1e-6;
    /// Two of our own paths that compute the same numbers with other shapes or kernels (a batch of
    /// several against one item alone, a re-exported checkpoint against the original).
    pub const SAME_MATH: f64 = 1e-5;
}

/// Checks that `got` has `want`'s shape and that its error relative to max |want| is at most
/// `rel` (one of [`tol`]). Prints the [`Deviation`] under `label`, so a drift is visible in the
/// test output before it fails, and returns it; an `Err` says what failed.
pub fn check_close(label: &str, got: &tch::Tensor, want: &tch::Tensor, rel: f64) -> Result<Deviation, String> {
    if got.size() != want.size() {
        return Err(format!("{label}: shape {:?}, reference {:?}", got.size(), want.size()));
    }
    let dev = deviation(got, want).map_err(|e| format!("{label}: {e}"))?;
    println!("{label}: {dev} (reference up to {:.4e}; bound {rel:e} relative)", dev.scale);
    if !(dev.rel_to_max <= rel) && !(dev.max_abs == 0.0) {
        return Err(format!("{label}: max |err| / max |ref| = {:.3e} exceeds {rel:e} ({dev})", dev.rel_to_max));
    }
    Ok(dev)
}

/// [`check_close`] on float slices (the server's replies).
pub fn check_close_f32(label: &str, got: &[f32], want: &[f32], rel: f64) -> Result<Deviation, String> {
    check_close(label, &tch::Tensor::from_slice(got), &tch::Tensor::from_slice(want), rel)
}

