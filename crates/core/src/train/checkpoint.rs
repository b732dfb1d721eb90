//! Checkpoints: one safetensors file holding every tensor of a run, and its metadata.
//!
//! Tensor groups are prefixes: `model.*` (the policy's weights, reference key names after the
//! prefix), `ema.*` (EMA weights), `optim.*` (AdamW moments and step), `normalizer.*`
//! (diffusion_policy's LinearNormalizer keys). The safetensors `__metadata__` map holds
//! `format`, the resolved run `config` (TOML) and the loop `state` (JSON: step, seed, …).
//!
//! Files are written atomically: a temporary file in the same folder, fsynced, then renamed
//! over the target. A crash mid-write leaves the previous checkpoint intact.
use std::collections::{BTreeMap, HashMap};
use std::io::Write;
use std::path::{Path, PathBuf};

use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use tch::{Kind, Tensor};

/// The value of the `format` metadata key.
pub const FORMAT: &str = "diffpolicy-checkpoint-v1";

/// Errors reading or writing checkpoints.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("cannot read or write checkpoint {path}")]
    Io { path: String, source: std::io::Error },
    #[error("checkpoint {path} is not a valid safetensors file: {message}")]
    Corrupt { path: String, message: String },
    #[error("checkpoint {path}: {message}")]
    Content { path: String, message: String },
}

/// An in-memory checkpoint: named tensors (sorted) and string metadata.
#[derive(Debug, Default)]
pub struct Checkpoint {
    pub tensors: BTreeMap<String, Tensor>,
    pub metadata: BTreeMap<String, String>,
}

fn kind_to_dtype(kind: Kind) -> Option<Dtype> {
    Some(match kind {
        Kind::Float => Dtype::F32,
        Kind::Double => Dtype::F64,
        Kind::Half => Dtype::F16,
        Kind::BFloat16 => Dtype::BF16,
        Kind::Int64 => Dtype::I64,
        Kind::Int => Dtype::I32,
        Kind::Int16 => Dtype::I16,
        Kind::Int8 => Dtype::I8,
        Kind::Uint8 => Dtype::U8,
        Kind::Bool => Dtype::BOOL,
        _ => return None,
    })
}

fn dtype_to_kind(dtype: Dtype) -> Option<Kind> {
    Some(match dtype {
        Dtype::F32 => Kind::Float,
        Dtype::F64 => Kind::Double,
        Dtype::F16 => Kind::Half,
        Dtype::BF16 => Kind::BFloat16,
        Dtype::I64 => Kind::Int64,
        Dtype::I32 => Kind::Int,
        Dtype::I16 => Kind::Int16,
        Dtype::I8 => Kind::Int8,
        Dtype::U8 => Kind::Uint8,
        Dtype::BOOL => Kind::Bool,
        _ => return None,
    })
}

/// Raw little-endian bytes of a tensor (moved to CPU, made contiguous).
pub fn tensor_bytes(t: &Tensor) -> Result<(Dtype, Vec<usize>, Vec<u8>), String> {
    let t = t.to_device(tch::Device::Cpu).contiguous();
    let dtype = kind_to_dtype(t.kind()).ok_or_else(|| format!("unsupported dtype {:?}", t.kind()))?;
    let numel = t.numel();
    let mut bytes = vec![0u8; numel * t.kind().elt_size_in_bytes()];
    t.f_copy_data_u8(&mut bytes, numel).map_err(|e| e.to_string())?;
    let shape = t.size().iter().map(|&d| d as usize).collect();
    Ok((dtype, shape, bytes))
}

impl Checkpoint {
    /// Writes the checkpoint atomically to `path`.
    pub fn save(&self, path: &Path) -> Result<(), CheckpointError> {
        let content = |message: String| CheckpointError::Content { path: path.display().to_string(), message };
        let mut raw = Vec::with_capacity(self.tensors.len());
        for (name, t) in &self.tensors {
            let (dtype, shape, bytes) = tensor_bytes(t).map_err(|m| content(format!("tensor `{name}`: {m}")))?;
            raw.push((name.clone(), dtype, shape, bytes));
        }
        let mut views = Vec::with_capacity(raw.len());
        for (name, dtype, shape, bytes) in &raw {
            let view = TensorView::new(*dtype, shape.clone(), bytes).map_err(|e| content(format!("tensor `{name}`: {e}")))?;
            views.push((name.clone(), view));
        }
        let metadata: HashMap<String, String> = self.metadata.clone().into_iter().collect();
        let bytes = safetensors::serialize(views, &Some(metadata)).map_err(|e| content(e.to_string()))?;
        write_atomic(path, &bytes)
    }

    /// Reads a checkpoint written by [`Checkpoint::save`] (or any safetensors file).
    pub fn load(path: &Path) -> Result<Self, CheckpointError> {
        let p = path.display().to_string();
        let bytes = std::fs::read(path).map_err(|source| CheckpointError::Io { path: p.clone(), source })?;
        let (_, meta) = SafeTensors::read_metadata(&bytes).map_err(|e| CheckpointError::Corrupt { path: p.clone(), message: e.to_string() })?;
        let st = SafeTensors::deserialize(&bytes).map_err(|e| CheckpointError::Corrupt { path: p.clone(), message: e.to_string() })?;
        let mut tensors = BTreeMap::new();
        for (name, view) in st.tensors() {
            let kind = dtype_to_kind(view.dtype()).ok_or_else(|| CheckpointError::Content {
                path: p.clone(),
                message: format!("tensor `{name}` has unsupported dtype {:?}", view.dtype()),
            })?;
            let shape: Vec<i64> = view.shape().iter().map(|&d| d as i64).collect();
            let t = Tensor::f_from_data_size(view.data(), &shape, kind)
                .map_err(|e| CheckpointError::Content { path: p.clone(), message: format!("tensor `{name}`: {e}") })?;
            tensors.insert(name, t);
        }
        let metadata = meta.metadata().clone().unwrap_or_default().into_iter().collect();
        Ok(Self { tensors, metadata })
    }

    /// Adds every `(name, tensor)` under `prefix.` (shallow clones).
    pub fn insert_group(&mut self, prefix: &str, named: impl IntoIterator<Item = (String, Tensor)>) {
        for (name, t) in named {
            self.tensors.insert(format!("{prefix}.{name}"), t);
        }
    }

    /// The tensors under `prefix.`, with the prefix removed.
    pub fn group(&self, prefix: &str) -> BTreeMap<String, Tensor> {
        let pre = format!("{prefix}.");
        self.tensors
            .iter()
            .filter_map(|(k, v)| k.strip_prefix(&pre).map(|s| (s.to_string(), v.shallow_clone())))
            .collect()
    }

    /// A metadata value, or an error naming the key and file.
    pub fn meta(&self, key: &str, path: &Path) -> Result<&str, CheckpointError> {
        self.metadata.get(key).map(|s| s.as_str()).ok_or_else(|| CheckpointError::Content {
            path: path.display().to_string(),
            message: format!("missing metadata key `{key}` (not a diffpolicy checkpoint?)"),
        })
    }
}

/// Writes `bytes` to `path` through a temporary file in the same folder and a rename.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), CheckpointError> {
    let io = |source| CheckpointError::Io { path: path.display().to_string(), source };
    let dir = path.parent().filter(|d| !d.as_os_str().is_empty()).map(Path::to_path_buf).unwrap_or_else(|| PathBuf::from("."));
    std::fs::create_dir_all(&dir).map_err(io)?;
    let file_name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| "checkpoint".into());
    let tmp = dir.join(format!(".{file_name}.tmp-{}", std::process::id()));
    let result = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result.map_err(io)
}
