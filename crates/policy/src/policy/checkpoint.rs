//! Checkpoints: one safetensors file holding every tensor of a run, and its metadata.
//!
//! Tensor groups are prefixes: `model.*` (the policy's weights, reference key names after the
//! prefix), `ema.*` (EMA weights), `optim.*` (AdamW moments and step), `normalizer.*`
//! (diffusion_policy's LinearNormalizer keys). The safetensors `__metadata__` map holds
//! `format`, the resolved run `config` (TOML) and the loop `state` (JSON: step, seed, …).
//!
//! Reading a policy back for inference ([`load_policy`]) needs only the `[policy]` table of the
//! stored config, `train.use_ema` and `eval.num_inference_steps` ([`Header`]); training's
//! `diffpolicy::train::saved` writes checkpoints and resumes from them with the whole run config.
//!
//! Files are written atomically: a temporary file in the same folder, fsynced, then renamed
//! over the target. A crash mid-write leaves the previous checkpoint intact.
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use anyhow::Context;
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use tch::{Kind, Tensor};

use super::{Policy, PolicyConfig};
use crate::data::normalizer::LinearNormalizer;
use crate::nn::state_dict;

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

    /// The metadata of a checkpoint without its tensors: only the file's safetensors header is
    /// read (8 bytes of length, then the JSON header), so that checking a run's config does not
    /// load its weights.
    pub fn load_metadata(path: &Path) -> Result<Self, CheckpointError> {
        use std::io::Read;
        let p = path.display().to_string();
        let io = |source: std::io::Error| CheckpointError::Io { path: p.clone(), source };
        let corrupt = |message: String| CheckpointError::Corrupt { path: p.clone(), message };
        let mut f = std::fs::File::open(path).map_err(io)?;
        let size = f.metadata().map_err(io)?.len();
        let mut len = [0u8; 8];
        f.read_exact(&mut len).map_err(|e| corrupt(format!("no safetensors header: {e}")))?;
        let n = u64::from_le_bytes(len);
        if n > size.saturating_sub(8) || n > 100 << 20 {
            return Err(corrupt(format!("a header of {n} bytes in a file of {size}")));
        }
        let mut header = vec![0u8; n as usize];
        f.read_exact(&mut header).map_err(|e| corrupt(format!("the header: {e}")))?;
        let json: serde_json::Value = serde_json::from_slice(&header).map_err(|e| corrupt(format!("the header is not JSON: {e}")))?;
        let metadata = match json.get("__metadata__") {
            Some(m) => serde_json::from_value(m.clone()).map_err(|e| corrupt(format!("`__metadata__`: {e}")))?,
            None => BTreeMap::new(),
        };
        Ok(Self { tensors: BTreeMap::new(), metadata })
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
    let io = |e: crate::atomic::FileError| CheckpointError::Io { path: path.display().to_string(), source: e.source };
    crate::atomic::create_parent(path).map_err(io)?;
    crate::atomic::write_atomic(path, bytes).map_err(io)
}

/// The loop state stored beside the tensors (metadata `state`, JSON).
#[derive(serde::Serialize, serde::Deserialize, Clone, Debug)]
pub struct LoopState {
    pub step: usize,
    pub seed: u64,
    pub obs_dim: usize,
    pub action_dim: usize,
    pub data_origin: String,
    pub n_episodes: usize,
    /// How the random streams are derived: they are re-seeded from (seed, step) every step.
    pub rng: String,
    /// Losses of the steps since the last metrics record (so a resumed run logs the same means).
    #[serde(default)]
    pub pending_losses: Vec<f64>,
    /// Seconds of training (this run and every run it resumed) up to this checkpoint, so that a
    /// resumed run's `elapsed_s` goes on from where it stopped. Older checkpoints: 0.
    #[serde(default)]
    pub elapsed_s: f64,
}

/// What a checkpoint says about its policy, read from its metadata without the layers above
/// (the task, training and evaluation tables stay text in [`Self::config_toml`]).
#[derive(Clone, Debug)]
pub struct Header {
    /// The whole run config, as stored (TOML).
    pub config_toml: String,
    /// Its `[policy]` table, validated.
    pub policy: PolicyConfig,
    /// `train.use_ema`: whether the checkpoint holds EMA weights worth running.
    pub use_ema: bool,
    /// `eval.num_inference_steps` (0: the scheduler's own setting).
    pub num_inference_steps: usize,
    pub state: LoopState,
}

/// Reads a checkpoint's format, policy config and loop state.
pub fn read_header(ck: &Checkpoint, path: &Path) -> Result<Header, CheckpointError> {
    let content = |message: String| CheckpointError::Content { path: path.display().to_string(), message };
    let format = ck.meta("format", path)?;
    if format != FORMAT {
        return Err(content(format!("format `{format}` is not `{FORMAT}`")));
    }
    let config_toml = ck.meta("config", path)?.to_string();
    let table: toml::Table = toml::from_str(&config_toml).map_err(|e| content(format!("metadata `config` is not TOML: {e}")))?;
    let policy: PolicyConfig = table
        .get("policy")
        .cloned()
        .ok_or_else(|| content("metadata `config` has no [policy] table".into()))?
        .try_into()
        .map_err(|e: toml::de::Error| content(format!("the stored [policy] table: {e}")))?;
    policy.validate().map_err(|e| content(format!("the stored config: {e}")))?;
    let lookup = |table_name: &str, key: &str| table.get(table_name).and_then(|t| t.get(key));
    let use_ema = match lookup("train", "use_ema") {
        Some(v) => v.as_bool().ok_or_else(|| content("the stored `train.use_ema` is not a boolean".into()))?,
        None => false,
    };
    let num_inference_steps = match lookup("eval", "num_inference_steps") {
        Some(v) => v
            .as_integer()
            .and_then(|n| usize::try_from(n).ok())
            .ok_or_else(|| content("the stored `eval.num_inference_steps` is not a count".into()))?,
        None => 0,
    };
    let state: LoopState = serde_json::from_str(ck.meta("state", path)?).map_err(|e| content(format!("metadata `state` is not valid: {e}")))?;
    Ok(Header { config_toml, policy, use_ema, num_inference_steps, state })
}

/// A policy loaded from a checkpoint for inference, with its EMA weights when the run used
/// EMA (and `prefer_ema`), and the checkpoint's header.
pub fn load_policy(path: &Path, prefer_ema: bool) -> anyhow::Result<(Policy, Header)> {
    // Building draws initial weights from libtorch's global generator: hold the lock so that a
    // concurrent training run in this process keeps its random stream.
    let _rng = crate::torch_rng_lock();
    load_policy_holding_rng_lock(path, prefer_ema)
}

/// [`load_policy`] for a caller that already holds [`crate::torch_rng_lock`] (the trainer,
/// loading a distillation teacher); the lock is not re-entrant.
pub fn load_policy_holding_rng_lock(path: &Path, prefer_ema: bool) -> anyhow::Result<(Policy, Header)> {
    let ck = Checkpoint::load(path)?;
    let header = read_header(&ck, path)?;
    let normalizer = LinearNormalizer::from_named_tensors(&ck.tensors)
        .map_err(|e| anyhow::anyhow!("checkpoint {}: normalizer: {e}", path.display()))?;
    let (obs_dim, action_dim) = (header.state.obs_dim, header.state.action_dim);
    let mut policy = Policy::new(&header.policy, obs_dim, action_dim, normalizer, tch::Device::cuda_if_available())?;
    policy.set_training(false);
    let model = model_weights(&ck, prefer_ema && header.use_ema);
    state_dict::load_into(policy.vs_mut(), &model, "").with_context(|| format!("checkpoint {}", path.display()))?;
    Ok((policy, header))
}

/// Whether a checkpoint tensor is one of the policy's live weights: every tensor outside the
/// `ema.`, `optim.` and `normalizer.` groups.
pub fn is_policy_weight(name: &str) -> bool {
    !["ema.", "optim.", "normalizer."].iter().any(|p| name.starts_with(p))
}

/// The policy's weights by variable name: the EMA copy (`ema.*`, prefix removed), or the
/// live weights ([`is_policy_weight`]).
pub fn model_weights(ck: &Checkpoint, ema: bool) -> BTreeMap<String, Tensor> {
    if ema {
        return ck.group("ema");
    }
    ck.tensors.iter().filter(|(k, _)| is_policy_weight(k)).map(|(k, t)| (k.clone(), t.shallow_clone())).collect()
}
