//! Named f32 weights read from a safetensors file, taken one by one by the layers that use them.
//!
//! Every tensor a network takes is checked for its shape and its values (no NaN; no infinity
//! outside an attention mask), and [`Weights::finish`] refuses the
//! tensors nobody took: a checkpoint with a layer the runtime does not implement is refused with
//! that layer's name, never run without it.
use std::collections::BTreeMap;
use std::path::Path;

use safetensors::tensor::{Dtype, SafeTensors};

use crate::error::{Result, RuntimeError};

/// One tensor: its shape and values.
#[derive(Debug, Clone, PartialEq)]
pub struct Tensor {
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

/// A set of named tensors; a tensor taken leaves the set, so what is left at the end is what no
/// layer used.
#[derive(Debug, Default)]
pub struct Weights {
    tensors: BTreeMap<String, Tensor>,
    prefix: String,
}

/// The values of a safetensors tensor as f32 (f32, bf16 and f16 are read; integer tensors are
/// converted; anything else is refused by name).
fn to_f32(name: &str, dtype: Dtype, bytes: &[u8]) -> std::result::Result<Vec<f32>, String> {
    let chunks = |n: usize| bytes.chunks_exact(n);
    Ok(match dtype {
        Dtype::F32 => chunks(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect(),
        Dtype::BF16 => chunks(2).map(|c| crate::kernels::gemm::bf16_to_f32(u16::from_le_bytes([c[0], c[1]]))).collect(),
        Dtype::F64 => chunks(8).map(|c| f64::from_le_bytes(c.try_into().unwrap_or([0; 8])) as f32).collect(),
        Dtype::I64 => chunks(8).map(|c| i64::from_le_bytes(c.try_into().unwrap_or([0; 8])) as f32).collect(),
        Dtype::I32 => chunks(4).map(|c| i32::from_le_bytes([c[0], c[1], c[2], c[3]]) as f32).collect(),
        Dtype::BOOL | Dtype::U8 => bytes.iter().map(|&b| b as f32).collect(),
        other => return Err(format!("tensor `{name}` has dtype {other:?}, which the native runtime does not read")),
    })
}

impl Weights {
    /// Every tensor of a safetensors buffer (`path` names it in errors), and its metadata.
    pub fn from_safetensors(bytes: &[u8], path: &Path) -> Result<(Self, BTreeMap<String, String>)> {
        Self::from_safetensors_where(bytes, path, |_| true)
    }

    /// The tensors of a safetensors buffer whose names `keep` accepts (the others are not
    /// converted: a training checkpoint's optimizer moments are half its size), and its metadata.
    pub fn from_safetensors_where(bytes: &[u8], path: &Path, keep: impl Fn(&str) -> bool) -> Result<(Self, BTreeMap<String, String>)> {
        let fmt = |message: String| RuntimeError::Format { path: path.display().to_string(), message };
        let (_, meta) = SafeTensors::read_metadata(bytes).map_err(|e| fmt(e.to_string()))?;
        let st = SafeTensors::deserialize(bytes).map_err(|e| fmt(e.to_string()))?;
        let mut tensors = BTreeMap::new();
        for (name, view) in st.tensors() {
            if !keep(&name) {
                continue;
            }
            let data = to_f32(&name, view.dtype(), view.data()).map_err(fmt)?;
            tensors.insert(name, Tensor { shape: view.shape().to_vec(), data });
        }
        let metadata = meta.metadata().clone().unwrap_or_default().into_iter().collect();
        Ok((Self { tensors, prefix: String::new() }, metadata))
    }

    /// A copy of the tensors under `prefix.`, renamed without it (errors still name them in full).
    pub fn subset(&self, prefix: &str) -> Self {
        let pre = format!("{prefix}.");
        let tensors = self.tensors.iter().filter_map(|(k, v)| k.strip_prefix(&pre).map(|s| (s.to_string(), v.clone()))).collect();
        Self { tensors, prefix: format!("{}{pre}", self.prefix) }
    }

    /// Adds (or replaces) the tensor `name`: checkpoints built in memory, and tests.
    ///
    /// # Panics
    /// If `data` does not hold the shape's number of values.
    pub fn insert(&mut self, name: &str, shape: Vec<usize>, data: Vec<f32>) {
        assert_eq!(shape.iter().product::<usize>(), data.len(), "tensor `{name}`: {} values for shape {shape:?}", data.len());
        self.tensors.insert(name.to_string(), Tensor { shape, data });
    }

    /// The number of values of all the tensors in the set.
    pub fn len_values(&self) -> usize {
        self.tensors.values().map(|t| t.data.len()).sum()
    }

    /// Whether a tensor of that name exists.
    pub fn contains(&self, name: &str) -> bool {
        self.tensors.contains_key(name)
    }

    /// The tensor `name`, checked to have `shape`, moved out of the set.
    pub fn take(&mut self, name: &str, shape: &[usize]) -> Result<Vec<f32>> {
        let full = format!("{}{name}", self.prefix);
        let t = self.tensors.get(name).ok_or_else(|| RuntimeError::MissingTensor(full.clone()))?;
        if t.shape != shape {
            return Err(RuntimeError::Shape { name: full, expected: shape.to_vec(), got: t.shape.clone() });
        }
        // NaN anywhere, or ±∞ outside an attention mask (−∞ there on purpose), would make every
        // action NaN without a word.
        if let Some(v) = t.data.iter().find(|v| v.is_nan() || (v.is_infinite() && !name.ends_with("mask"))) {
            return Err(RuntimeError::NonFinite { name: full, value: *v });
        }
        Ok(self.tensors.remove(name).map(|t| t.data).unwrap_or_default())
    }

    /// The values of tensor `name`, if present, without taking it.
    pub fn values(&self, name: &str) -> Option<Vec<f32>> {
        self.tensors.get(name).map(|t| t.data.clone())
    }

    /// The shape of tensor `name`, if present.
    pub fn shape(&self, name: &str) -> Option<&[usize]> {
        self.tensors.get(name).map(|t| t.shape.as_slice())
    }

    /// Refuses the tensors nobody took (layers the runtime does not implement).
    pub fn finish(self) -> Result<()> {
        let left: Vec<String> = self.tensors.keys().map(|k| format!("{}{k}", self.prefix)).collect();
        if left.is_empty() {
            return Ok(());
        }
        let shown: Vec<&str> = left.iter().take(5).map(|s| s.as_str()).collect();
        Err(RuntimeError::Unsupported(format!(
            "{} weight tensor(s) belong to layers it does not implement: {}{}",
            left.len(),
            shown.join(", "),
            if left.len() > 5 { ", …" } else { "" }
        )))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nan_and_infinite_weights_are_refused_by_name() {
        let mut ws = Weights::default();
        ws.insert("conv.weight", vec![2], vec![1.0, f32::NAN]);
        ws.insert("conv.bias", vec![1], vec![f32::INFINITY]);
        ws.insert("mask", vec![2], vec![0.0, f32::NEG_INFINITY]);
        let e = ws.take("conv.weight", &[2]).unwrap_err().to_string();
        assert!(e.contains("conv.weight") && e.contains("NaN"), "{e}");
        assert!(ws.take("conv.bias", &[1]).unwrap_err().to_string().contains("inf"));
        // An attention mask holds -inf on purpose.
        assert_eq!(ws.take("mask", &[2]).unwrap()[1], f32::NEG_INFINITY);
    }
}
