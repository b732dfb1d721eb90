//! zarr v2 metadata documents (`.zgroup`, `.zarray`) as diffusion_policy's buffers use them.
//!
//! Reading parses `shape`, `chunks`, `dtype`, `order` and `compressor` so that errors can name
//! the key; decoding itself is left to `zarrs`. Writing produces the exact documents Python zarr
//! 2.x writes (`json.dumps(indent=4, sort_keys=True)`), so stores written here are byte-for-byte
//! laid out like the reference `pusht_expert_v0.zarr`.

use std::path::Path;

use serde_json::{json, Value};

use crate::dtype::Dtype;
use crate::error::{ReplayBufferError, Result};

/// Shape, chunking and element type of one stored array.
#[derive(Clone, Debug, PartialEq)]
pub struct ArrayInfo {
    /// The key, e.g. `data/img`.
    pub key: String,
    /// Full shape; the first dimension is time (steps) for `data/*`.
    pub shape: Vec<u64>,
    /// Chunk shape.
    pub chunks: Vec<u64>,
    /// Element type.
    pub dtype: Dtype,
    /// The compressor document (`null` for none), as stored.
    pub compressor: Value,
    /// `dimension_separator`: `.` (zarr v2's default, `0.0`) or `/` (`0/0`).
    pub separator: char,
}

impl ArrayInfo {
    /// Elements per row (product of all dimensions but the first; 1 for 1-D arrays).
    pub fn row_len(&self) -> usize {
        self.shape.iter().skip(1).product::<u64>() as usize
    }

    /// Number of rows (the first dimension; 1 for a 0-D array).
    pub fn rows(&self) -> usize {
        self.shape.first().copied().unwrap_or(1) as usize
    }

    /// The chunk keys (`3.0`, relative to the array's folder) that hold rows `rows`, all the
    /// other dimensions whole.
    pub fn chunk_keys(&self, rows: std::ops::Range<u64>) -> Vec<String> {
        if rows.is_empty() || self.chunks.contains(&0) {
            return Vec::new();
        }
        // Per dimension, the chunk indices covered.
        let mut ranges: Vec<std::ops::Range<u64>> = vec![rows.start / self.chunks[0]..(rows.end - 1) / self.chunks[0] + 1];
        ranges.extend(self.shape.iter().zip(&self.chunks).skip(1).map(|(&d, &c)| 0..d.div_ceil(c).max(1)));
        let sep = self.separator;
        let mut keys: Vec<String> = ranges[0].clone().map(|j| j.to_string()).collect();
        for r in &ranges[1..] {
            keys = keys.iter().flat_map(|k| r.clone().map(move |j| format!("{k}{sep}{j}"))).collect();
        }
        keys
    }
}

/// The compressor diffusion_policy uses on disk: `Blosc(cname='zstd', clevel=5,
/// shuffle=BITSHUFFLE)`, as its JSON document.
pub fn dp_blosc_compressor() -> Value {
    json!({"blocksize": 0, "clevel": 5, "cname": "zstd", "id": "blosc", "shuffle": 2})
}

pub(crate) fn to_python_json(v: &Value) -> Vec<u8> {
    let mut out = Vec::new();
    let fmt = serde_json::ser::PrettyFormatter::with_indent(b"    ");
    let mut ser = serde_json::Serializer::with_formatter(&mut out, fmt);
    // serde_json's Map is ordered by key (no `preserve_order`), matching `sort_keys=True`.
    serde::Serialize::serialize(v, &mut ser).expect("serializing a JSON value cannot fail");
    out
}

pub(crate) fn zarray_document(
    shape: &[u64],
    chunks: &[u64],
    dtype: Dtype,
    compressor: &Value,
) -> Value {
    json!({
        "chunks": chunks,
        "compressor": compressor,
        "dtype": dtype.zarr_str(),
        "fill_value": dtype.zero_fill(),
        "filters": null,
        "order": "C",
        "shape": shape,
        "zarr_format": 2
    })
}

pub(crate) fn write_file(path: &Path, bytes: &[u8]) -> Result<()> {
    std::fs::write(path, bytes).map_err(|source| ReplayBufferError::Io {
        path: path.to_path_buf(),
        source,
    })
}

pub(crate) fn write_zgroup(dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|source| ReplayBufferError::Io {
        path: dir.to_path_buf(),
        source,
    })?;
    write_file(
        &dir.join(".zgroup"),
        &to_python_json(&json!({"zarr_format": 2})),
    )
}

/// Reads and validates `<store>/<key>/.zarray`.
pub(crate) fn read_zarray(store: &Path, key: &str) -> Result<ArrayInfo> {
    let file = store.join(key).join(".zarray");
    let text = match std::fs::read_to_string(&file) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Err(ReplayBufferError::MissingKey {
                path: store.to_path_buf(),
                key: key.to_string(),
            })
        }
        Err(source) => return Err(ReplayBufferError::Io { path: file, source }),
    };
    let bad = |message: String| ReplayBufferError::Metadata {
        path: store.to_path_buf(),
        key: key.to_string(),
        message,
    };
    let v: Value = serde_json::from_str(&text).map_err(|e| bad(format!("invalid JSON: {e}")))?;
    if v.get("zarr_format").and_then(Value::as_u64) != Some(2) {
        return Err(bad("not a zarr v2 array (zarr_format != 2)".into()));
    }
    let dims = |name: &str| -> Result<Vec<u64>> {
        v.get(name)
            .and_then(Value::as_array)
            .and_then(|a| a.iter().map(Value::as_u64).collect::<Option<Vec<u64>>>())
            .ok_or_else(|| bad(format!("`{name}` is missing or not a list of integers")))
    };
    let shape = dims("shape")?;
    let chunks = dims("chunks")?;
    if shape.len() != chunks.len() {
        return Err(bad(format!(
            "shape {shape:?} and chunks {chunks:?} differ in rank"
        )));
    }
    let dtype_str = v
        .get("dtype")
        .and_then(Value::as_str)
        .ok_or_else(|| bad("`dtype` is missing or not a string".into()))?;
    let dtype = Dtype::from_zarr_str(dtype_str).ok_or_else(|| ReplayBufferError::WrongDtype {
        path: store.to_path_buf(),
        key: key.to_string(),
        expected: "one of |u1, <i8, <f4, <f8".into(),
        found: dtype_str.to_string(),
    })?;
    match v.get("order").and_then(Value::as_str) {
        Some("C") => {}
        other => return Err(bad(format!("only C order is supported, found {other:?}"))),
    }
    if let Some(f) = v.get("filters") {
        if !(f.is_null() || f.as_array().is_some_and(|a| a.is_empty())) {
            return Err(bad(format!("filters are not supported: {f}")));
        }
    }
    let separator = match v.get("dimension_separator").and_then(Value::as_str) {
        None | Some(".") => '.',
        Some("/") => '/',
        Some(other) => return Err(bad(format!("dimension_separator {other:?} is neither \".\" nor \"/\""))),
    };
    Ok(ArrayInfo {
        key: key.to_string(),
        shape,
        chunks,
        dtype,
        compressor: v.get("compressor").cloned().unwrap_or(Value::Null),
        separator,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zarray_is_formatted_like_python_zarr() {
        let doc = zarray_document(&[200], &[200], Dtype::I64, &Value::Null);
        let s = String::from_utf8(to_python_json(&doc)).unwrap();
        assert_eq!(
            s,
            "{\n    \"chunks\": [\n        200\n    ],\n    \"compressor\": null,\n    \"dtype\": \"<i8\",\n    \"fill_value\": 0,\n    \"filters\": null,\n    \"order\": \"C\",\n    \"shape\": [\n        200\n    ],\n    \"zarr_format\": 2\n}"
        );
    }
}
