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

    /// The first chunk (its key, `3.0`, relative to the array's folder) holding rows `rows`, all
    /// the other dimensions whole, for which `exists` is false; None when all are there. The
    /// chunk grid is walked lazily: a shape declaring billions of chunks costs one lookup before
    /// the first missing one.
    pub fn first_missing_chunk(&self, rows: std::ops::Range<u64>, exists: impl Fn(&str) -> bool) -> Option<String> {
        if rows.is_empty() || self.chunks.contains(&0) {
            return None;
        }
        // Per dimension, the chunk indices covered.
        let mut ranges: Vec<std::ops::Range<u64>> = vec![rows.start / self.chunks[0]..(rows.end - 1) / self.chunks[0] + 1];
        ranges.extend(self.shape.iter().zip(&self.chunks).skip(1).map(|(&d, &c)| 0..d.div_ceil(c).max(1)));
        let mut idx: Vec<u64> = ranges.iter().map(|r| r.start).collect();
        loop {
            let key = idx.iter().map(u64::to_string).collect::<Vec<_>>().join(&self.separator.to_string());
            if !exists(&key) {
                return Some(key);
            }
            // The next index, last dimension fastest.
            let mut d = idx.len();
            loop {
                if d == 0 {
                    return None;
                }
                d -= 1;
                idx[d] += 1;
                if idx[d] < ranges[d].end {
                    break;
                }
                idx[d] = ranges[d].start;
            }
        }
    }
}

/// The largest chunk, uncompressed, that is read (bytes): diffusion_policy's chunks are about
/// 2 MB and zarr's defaults tens of MB; a compressed chunk declaring more would be a
/// decompression bomb sized by the metadata.
pub const MAX_CHUNK_BYTES: u64 = 256 << 20;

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
    // Every size the reader will compute, checked here so that none overflows later and no
    // chunk is larger than MAX_CHUNK_BYTES.
    if let Some(i) = chunks.iter().position(|&c| c == 0) {
        return Err(bad(format!("chunks[{i}] is 0")));
    }
    if shape.iter().try_fold(1u64, |a, &d| a.checked_mul(d)).and_then(|n| n.checked_mul(8)).is_none() {
        return Err(bad(format!("shape {shape:?} has more elements than can be addressed")));
    }
    let chunk_bytes = chunks.iter().try_fold(dtype.size() as u64, |a, &c| a.checked_mul(c));
    if chunk_bytes.is_none_or(|b| b > MAX_CHUNK_BYTES) {
        return Err(bad(format!("chunks {chunks:?} of {dtype_str} exceed {} MiB per chunk", MAX_CHUNK_BYTES >> 20)));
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
