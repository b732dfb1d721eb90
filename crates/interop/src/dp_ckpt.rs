//! diffusion_policy's workspace `.ckpt`, read without running code.
//!
//! A `.ckpt` is `torch.save(payload, pickle_module=dill)` of `{cfg: OmegaConf DictConfig,
//! state_dicts: {model, ema_model, optimizer}, pickles: {global_step, epoch, …}}`. Python reads
//! it with `torch.load(weights_only=False)`, which imports and calls whatever the file names; we
//! read it with `diffpolicy_torch_ckpt`'s restricted unpickler, which refuses every global
//! outside its allow-list by name and calls nothing (docs/INTEROP.md, "Safety").
//!
//! [`convert_ckpt`] writes the folder the loaders read (the layout a converted checkpoint has
//! always had):
//! - `model.safetensors`: the policy's state dict, `ema_model` when `cfg.training.use_ema` is
//!   true (as diffusion_policy's eval does), else `model`, keys unchanged (`model.*`,
//!   `normalizer.params_dict.*`, …); each tensor its own contiguous copy (robomimic's VisualCore
//!   registers its backbone twice, so two entries may share a storage);
//! - `config.json`: the cfg as plain JSON (OmegaConf's DictConfig/ListConfig by their
//!   `_content`, its nodes by their `_val`; interpolations stay strings, as the reference's
//!   saved cfg holds them), plus `_converted` = {source, state_dict, global_step, epoch}.
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use diffpolicy_torch_ckpt::{unpickle, Dtype, TensorData, TensorRef, TorchCheckpoint, Value};
use serde_json::Value as Json;

use crate::InteropError;

/// How deep a cfg may nest (OmegaConf trees of real configs are under 10).
const MAX_DEPTH: usize = 64;

/// Reads `ckpt` and writes `out_dir/{model.safetensors, config.json}`.
///
/// # Errors
/// A file that is not a torch.save archive, a pickle naming a global outside the allow-list,
/// a payload without `cfg` or the state dict the cfg asks for, a cfg value that is not plain
/// data, or a tensor outside its storage; each names the file (and the cfg path or tensor key).
pub fn convert_ckpt(ckpt: &Path, out_dir: &Path) -> Result<(), InteropError> {
    let fmt = |msg: String| InteropError::Format { path: ckpt.to_path_buf(), msg };
    let mut ck = TorchCheckpoint::open(ckpt).map_err(|e| fmt(e.to_string()))?;
    let root = ck.root().clone();
    let payload = read_payload(&root, &ckpt.display().to_string()).map_err(fmt)?;
    let mut tensors: BTreeMap<String, TensorData> = BTreeMap::new();
    for (name, t) in &payload.tensors {
        let data = ck.tensor(t).map_err(|e| fmt(format!("state_dicts.{}.{name}: {e}", payload.state_dict)))?;
        tensors.insert(name.clone(), data);
    }
    std::fs::create_dir_all(out_dir).map_err(|source| InteropError::Io(crate::atomic::FileError { op: "create", path: out_dir.to_path_buf(), source }))?;
    write_safetensors(&out_dir.join("model.safetensors"), &tensors)?;
    let text = serde_json::to_string_pretty(&payload.cfg).map_err(|e| fmt(format!("cfg as JSON: {e}")))?;
    crate::atomic::write_atomic(&out_dir.join("config.json"), text.as_bytes())?;
    Ok(())
}

/// What a workspace checkpoint's unpickled payload holds for inference.
#[derive(Debug)]
pub struct Payload {
    /// The cfg as plain JSON, with `_converted` added.
    pub cfg: Json,
    /// `ema_model` or `model`.
    pub state_dict: &'static str,
    /// The state dict's tensors (not read yet).
    pub tensors: Vec<(String, std::rc::Rc<TensorRef>)>,
}

/// The cfg, the state dict the cfg asks for and its tensors, from the unpickled payload; `source`
/// names the file in `_converted` (errors are returned as messages for the caller to locate).
///
/// # Errors
/// No `cfg` or `state_dicts`, a cfg value that is not plain data, or a state dict that is not a
/// dict of tensors keyed by strings.
pub fn read_payload(root: &Value, source: &str) -> Result<Payload, String> {
    let need = |key: &str| root.get(key).ok_or_else(|| format!("not a diffusion_policy workspace checkpoint (no `{key}`; found {})", keys(root)));
    let mut cfg = plain(&need("cfg")?, "cfg", 0)?;
    let use_ema = cfg.pointer("/training/use_ema").and_then(Json::as_bool).unwrap_or(false);
    let which = if use_ema { "ema_model" } else { "model" };
    let state_dicts = need("state_dicts")?;
    let state = state_dicts.get(which).ok_or_else(|| format!("cfg.training.use_ema is {use_ema} but state_dicts has no `{which}` (it has {})", keys(&state_dicts)))?;
    let items = state.dict_items().ok_or_else(|| format!("state_dicts.{which} is {}, not a dict", state.type_name()))?;
    let mut tensors = Vec::new();
    for (k, v) in items {
        let name = k.as_str().ok_or_else(|| format!("state_dicts.{which} has a key that is {}, not a string", k.type_name()))?;
        // Non-tensor entries (`_extra_state`, counters) are not weights.
        if let Value::Tensor(t) = v {
            tensors.push((name.to_string(), t));
        }
    }
    let pickled_int = |key: &str| -> Json {
        let Some(Value::Bytes(b)) = root.get("pickles").and_then(|p| p.get(key)) else { return Json::Null };
        unpickle(&b, &format!("{source} (pickles.{key})")).ok().and_then(|v| v.as_int()).map_or(Json::Null, Json::from)
    };
    match &mut cfg {
        Json::Object(m) => {
            m.insert(
                "_converted".into(),
                serde_json::json!({"source": source, "state_dict": which, "global_step": pickled_int("global_step"), "epoch": pickled_int("epoch")}),
            );
        }
        _ => return Err("cfg is not a mapping".into()),
    }
    Ok(Payload { cfg, state_dict: which, tensors })
}

/// Converts `ckpt` into a fresh temporary folder, runs `load` on it, and removes the folder.
pub fn with_converted<T>(ckpt: &Path, load: impl FnOnce(&Path) -> Result<T, InteropError>) -> Result<T, InteropError> {
    let dir = tempfile::Builder::new()
        .prefix("diffpolicy-dp-ckpt-")
        .tempdir()
        .map_err(|source| InteropError::Io(crate::atomic::FileError { op: "create a temporary folder for", path: ckpt.to_path_buf(), source }))?;
    convert_ckpt(ckpt, dir.path()).and_then(|()| load(dir.path()))
}

/// A dict's string keys, for messages.
fn keys(v: &Value) -> String {
    match v.dict_items() {
        Some(items) => {
            let k: Vec<String> = items.iter().map(|(k, _)| k.as_str().map_or_else(|| k.type_name(), |s| format!("`{s}`"))).collect();
            if k.is_empty() {
                "no keys".into()
            } else {
                k.join(", ")
            }
        }
        None => v.type_name(),
    }
}

/// OmegaConf's tree as plain JSON; `path` (`cfg.policy.horizon`) names a value that is not data.
fn plain(v: &Value, path: &str, depth: usize) -> Result<Json, String> {
    if depth > MAX_DEPTH {
        return Err(format!("{path}: nested deeper than {MAX_DEPTH} levels"));
    }
    Ok(match v {
        Value::None => Json::Null,
        Value::Bool(b) => Json::Bool(*b),
        Value::Int(i) => Json::from(*i),
        Value::Float(f) => serde_json::Number::from_f64(*f).map(Json::Number).ok_or_else(|| format!("{path}: {f} has no JSON form"))?,
        Value::Str(s) => Json::String(s.to_string()),
        Value::List(l) => Json::Array(l.borrow().iter().enumerate().map(|(i, x)| plain(x, &format!("{path}[{i}]"), depth + 1)).collect::<Result<_, _>>()?),
        Value::Tuple(t) => Json::Array(t.iter().enumerate().map(|(i, x)| plain(x, &format!("{path}[{i}]"), depth + 1)).collect::<Result<_, _>>()?),
        Value::Dict(d) => {
            let mut m = serde_json::Map::new();
            for (k, x) in d.borrow().iter() {
                // Python's str() of the key, as json.dumps writes it.
                let key = match k {
                    Value::Str(s) => s.to_string(),
                    Value::Int(i) => i.to_string(),
                    Value::Bool(b) => if *b { "true" } else { "false" }.to_string(),
                    Value::None => "null".to_string(),
                    other => return Err(format!("{path}: a key that is {}", other.type_name())),
                };
                let sub = plain(x, &format!("{path}.{key}"), depth + 1)?;
                m.insert(key, sub);
            }
            Json::Object(m)
        }
        Value::Object(o) => {
            let o = o.borrow();
            let state = o.state.as_ref();
            match (state.and_then(|s| s.get("_content")), state.and_then(|s| s.get("_val"))) {
                (Some(c), _) => plain(&c, path, depth + 1)?,
                (None, Some(val)) => plain(&val, path, depth + 1)?,
                _ => return Err(format!("{path}: {}.{} has neither `_content` nor `_val` to read as data", o.class.0, o.class.1)),
            }
        }
        other => return Err(format!("{path}: {} is not configuration data", other.type_name())),
    })
}

fn st_dtype(d: Dtype) -> safetensors::Dtype {
    match d {
        Dtype::F64 => safetensors::Dtype::F64,
        Dtype::F32 => safetensors::Dtype::F32,
        Dtype::F16 => safetensors::Dtype::F16,
        Dtype::BF16 => safetensors::Dtype::BF16,
        Dtype::I64 => safetensors::Dtype::I64,
        Dtype::I32 => safetensors::Dtype::I32,
        Dtype::I16 => safetensors::Dtype::I16,
        Dtype::I8 => safetensors::Dtype::I8,
        Dtype::U8 => safetensors::Dtype::U8,
        Dtype::Bool => safetensors::Dtype::BOOL,
    }
}

fn write_safetensors(path: &Path, tensors: &BTreeMap<String, TensorData>) -> Result<(), InteropError> {
    let bad = |msg: String| InteropError::Format { path: PathBuf::from(path), msg };
    let views = tensors
        .iter()
        .map(|(k, t)| safetensors::tensor::TensorView::new(st_dtype(t.dtype), t.shape.clone(), &t.data).map(|v| (k.clone(), v)))
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| bad(format!("{e}")))?;
    let bytes = safetensors::tensor::serialize(views, &None).map_err(|e| bad(format!("{e}")))?;
    crate::atomic::write_atomic(path, &bytes)?;
    Ok(())
}
