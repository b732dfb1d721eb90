//! State dicts: named tensors read from / written to safetensors files and loaded into a
//! [`VarStore`] **by name**, so that a Rust module built with PyTorch's parameter paths takes a
//! reference checkpoint's weights unchanged.
//!
//! Loading is all-or-nothing: every key is matched and every shape checked before any variable is
//! written, and all problems (missing keys, unexpected keys, shape mismatches) are reported
//! together, sorted, in one [`StateDictError::Mismatch`].
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use tch::nn::VarStore;
use tch::{Device, Kind, Tensor};

/// Errors from reading, writing or loading state dicts.
#[derive(Debug, thiserror::Error)]
pub enum StateDictError {
    /// The file could not be read or written.
    #[error(transparent)]
    Io(#[from] crate::atomic::FileError),
    /// The file is not a valid safetensors file (or holds an unsupported dtype).
    #[error("{path} is not a readable safetensors file: {msg}")]
    Format {
        /// The file.
        path: PathBuf,
        /// The parser's message.
        msg: String,
    },
    /// Keys or shapes do not match the variables of the `VarStore`.
    #[error("{}", mismatch_message(.prefix, .missing, .unexpected, .shape_mismatches))]
    Mismatch {
        /// The prefix that was stripped from the source keys.
        prefix: String,
        /// Variables of the `VarStore` with no tensor in the source (sorted).
        missing: Vec<String>,
        /// Source keys (after the prefix) with no variable in the `VarStore` (sorted).
        unexpected: Vec<String>,
        /// `(key, expected shape, shape in the source)`, sorted by key.
        shape_mismatches: Vec<(String, Vec<i64>, Vec<i64>)>,
    },
    /// A weight holds NaN, or an infinity outside an attention mask: it would turn every
    /// action into NaN without a word.
    #[error("weight `{key}` holds {what}: the checkpoint is damaged or diverged in training")]
    NonFinite {
        /// The variable.
        key: String,
        /// `NaN` or `an infinity`.
        what: &'static str,
    },
    /// An error from libtorch while copying or converting.
    #[error("libtorch: {0}")]
    Torch(#[from] tch::TchError),
}

/// Refuses NaN in any floating tensor, and ±∞ outside the buffers that hold it on purpose
/// (attention masks, `*mask`, filled with −∞).
fn check_finite(key: &str, t: &Tensor) -> Result<(), StateDictError> {
    if !t.is_floating_point() {
        return Ok(());
    }
    if bool::try_from(t.f_isnan()?.f_any()?)? {
        return Err(StateDictError::NonFinite { key: key.to_string(), what: "NaN" });
    }
    if !key.ends_with("mask") && bool::try_from(t.f_isinf()?.f_any()?)? {
        return Err(StateDictError::NonFinite { key: key.to_string(), what: "an infinity" });
    }
    Ok(())
}

fn mismatch_message(prefix: &str, missing: &[String], unexpected: &[String], shapes: &[(String, Vec<i64>, Vec<i64>)]) -> String {
    let mut m = format!(
        "state dict does not match the model (source prefix {prefix:?}): {} missing, {} unexpected, {} shape mismatches",
        missing.len(),
        unexpected.len(),
        shapes.len()
    );
    for k in missing {
        m.push_str(&format!("\n  missing key: {k}"));
    }
    for k in unexpected {
        m.push_str(&format!("\n  unexpected key: {prefix}{k}"));
    }
    for (k, want, got) in shapes {
        m.push_str(&format!("\n  shape mismatch for {k}: model has {want:?}, source has {got:?}"));
    }
    m
}

/// Reads every tensor of a safetensors file into a sorted map (tensors on the CPU).
pub fn read_safetensors(path: impl AsRef<Path>) -> Result<BTreeMap<String, Tensor>, StateDictError> {
    let path = path.as_ref();
    let bytes = crate::atomic::read(path)?;
    let st = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| StateDictError::Format { path: path.to_path_buf(), msg: e.to_string() })?;
    let mut out = BTreeMap::new();
    for (name, view) in st.tensors() {
        let fmt = |msg: String| StateDictError::Format { path: path.to_path_buf(), msg: format!("tensor {name:?}: {msg}") };
        let kind = dtype_to_kind(view.dtype()).ok_or_else(|| fmt(format!("unsupported dtype {:?}", view.dtype())))?;
        let size: Vec<i64> = view.shape().iter().map(|&d| d as i64).collect();
        let t = Tensor::f_from_data_size(view.data(), &size, kind).map_err(|e| fmt(e.to_string()))?;
        out.insert(name, t);
    }
    Ok(out)
}

/// What [`load_into`] loaded.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LoadReport {
    /// The number of variables written.
    pub loaded: usize,
    /// Source keys without the prefix, which were not considered (sorted).
    pub ignored: Vec<String>,
}

/// Copies `tensors` into the variables of `vs`, matching `key = prefix + variable name`.
///
/// Keys that do not start with `prefix` are ignored (listed in the report), e.g. the `io.*`
/// tensors of a fixture beside its `model.*` weights. Every variable must be present with the same
/// shape, and every prefixed key must name a variable; otherwise nothing is written and a single
/// [`StateDictError::Mismatch`] lists all problems. A weight holding NaN (or an infinity outside
/// an attention mask) is refused ([`StateDictError::NonFinite`]). Values are converted to each variable's dtype
/// and device (as PyTorch's `copy_`).
pub fn load_into(vs: &mut VarStore, tensors: &BTreeMap<String, Tensor>, prefix: &str) -> Result<LoadReport, StateDictError> {
    let vars: BTreeMap<String, Tensor> = vs.variables().into_iter().collect();
    let mut ignored = Vec::new();
    let mut src: BTreeMap<&str, &Tensor> = BTreeMap::new();
    for (k, t) in tensors {
        match k.strip_prefix(prefix) {
            Some(stripped) => {
                src.insert(stripped, t);
            }
            None => ignored.push(k.clone()),
        }
    }
    let missing: Vec<String> = vars.keys().filter(|k| !src.contains_key(k.as_str())).cloned().collect();
    let unexpected: Vec<String> = src.keys().filter(|k| !vars.contains_key(**k)).map(|k| k.to_string()).collect();
    let shape_mismatches: Vec<(String, Vec<i64>, Vec<i64>)> = vars
        .iter()
        .filter_map(|(k, v)| src.get(k.as_str()).filter(|s| s.size() != v.size()).map(|s| (k.clone(), v.size(), s.size())))
        .collect();
    if !missing.is_empty() || !unexpected.is_empty() || !shape_mismatches.is_empty() {
        return Err(StateDictError::Mismatch { prefix: prefix.to_string(), missing, unexpected, shape_mismatches });
    }
    for (k, t) in &src {
        check_finite(&format!("{prefix}{k}"), t)?;
    }
    tch::no_grad(|| -> Result<(), StateDictError> {
        for (k, v) in &vars {
            if let Some(s) = src.get(k.as_str()) {
                let mut v = v.shallow_clone();
                v.f_copy_(s)?;
            }
        }
        Ok(())
    })?;
    Ok(LoadReport { loaded: vars.len(), ignored })
}

/// Writes named tensors to `path` atomically ([`crate::atomic::write_atomic`]): a crash leaves
/// either the old file or the complete new one. Tensors are moved to the CPU and made contiguous.
pub fn save_safetensors_atomic<S: AsRef<str>, T: AsRef<Tensor>>(path: impl AsRef<Path>, tensors: &[(S, T)]) -> Result<(), StateDictError> {
    let path = path.as_ref();
    let cpu: Vec<(&str, Tensor)> = tensors
        .iter()
        .map(|(n, t)| Ok((n.as_ref(), t.as_ref().f_to_device(Device::Cpu)?.f_contiguous()?)))
        .collect::<Result<_, tch::TchError>>()?;
    let views: Vec<(&str, &Tensor)> = cpu.iter().map(|(n, t)| (*n, t)).collect();
    let bytes = serialize(&views).map_err(|msg| StateDictError::Format { path: path.to_path_buf(), msg })?;
    Ok(crate::atomic::write_atomic(path, &bytes)?)
}

/// A byte view of a contiguous CPU tensor for the safetensors serializer.
struct View<'a> {
    tensor: &'a Tensor,
    dtype: safetensors::Dtype,
    shape: Vec<usize>,
}

impl safetensors::View for View<'_> {
    fn dtype(&self) -> safetensors::Dtype {
        self.dtype
    }
    fn shape(&self) -> &[usize] {
        &self.shape
    }
    fn data(&self) -> std::borrow::Cow<'_, [u8]> {
        let n = self.data_len();
        let mut buf = vec![0u8; n];
        // The tensor is a contiguous CPU tensor of `n` bytes (checked by the caller's conversion).
        if n > 0 {
            let _ = self.tensor.f_copy_data_u8(&mut buf, self.tensor.numel());
        }
        buf.into()
    }
    fn data_len(&self) -> usize {
        self.tensor.numel() * self.tensor.kind().elt_size_in_bytes()
    }
}

fn serialize(tensors: &[(&str, &Tensor)]) -> Result<Vec<u8>, String> {
    let views = tensors
        .iter()
        .map(|(n, t)| {
            let dtype = kind_to_dtype(t.kind()).ok_or_else(|| format!("tensor {n:?}: unsupported kind {:?}", t.kind()))?;
            Ok((*n, View { tensor: t, dtype, shape: t.size().iter().map(|&d| d as usize).collect() }))
        })
        .collect::<Result<Vec<_>, String>>()?;
    safetensors::tensor::serialize(views, &None).map_err(|e| e.to_string())
}

fn dtype_to_kind(d: safetensors::Dtype) -> Option<Kind> {
    use safetensors::Dtype as D;
    Some(match d {
        D::BOOL => Kind::Bool,
        D::U8 => Kind::Uint8,
        D::I8 => Kind::Int8,
        D::I16 => Kind::Int16,
        D::I32 => Kind::Int,
        D::I64 => Kind::Int64,
        D::BF16 => Kind::BFloat16,
        D::F16 => Kind::Half,
        D::F32 => Kind::Float,
        D::F64 => Kind::Double,
        _ => return None,
    })
}

fn kind_to_dtype(k: Kind) -> Option<safetensors::Dtype> {
    use safetensors::Dtype as D;
    Some(match k {
        Kind::Bool => D::BOOL,
        Kind::Uint8 => D::U8,
        Kind::Int8 => D::I8,
        Kind::Int16 => D::I16,
        Kind::Int => D::I32,
        Kind::Int64 => D::I64,
        Kind::BFloat16 => D::BF16,
        Kind::Half => D::F16,
        Kind::Float => D::F32,
        Kind::Double => D::F64,
        _ => return None,
    })
}
