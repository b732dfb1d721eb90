//! `diffpolicy dataset items`: windowed items of given frames, written as safetensors with the
//! keys and dtypes LeRobot returns: `{i}.{feature}` (float32, (T, …)) and `{i}.{feature}_is_pad`
//! (bool, (T,)).
use std::path::Path;

use safetensors::tensor::{Dtype, TensorView};

use crate::dataset::{LeRobotDataset, WindowValue};
use crate::error::{DatasetError, Result};
use crate::table::Values;
use crate::window::Window;

/// Which windows to take: `obs` for every `observation.*` feature, `action` for `action`.
#[derive(Debug, Clone)]
pub struct ItemsRequest {
    pub obs: Window,
    pub action: Window,
    pub indices: Vec<i64>,
    /// Leave out video features.
    pub skip_video: bool,
}

/// The windows of every requested frame: (`{i}.{feature}`, value), in index then feature order.
///
/// # Errors
/// An index out of range, or a video that cannot be read.
pub fn items(ds: &LeRobotDataset, req: &ItemsRequest) -> Result<Vec<(String, WindowValue)>> {
    let windows = ds.feature_windows(&req.obs, &req.action, req.skip_video);
    let mut out = Vec::new();
    for &i in &req.indices {
        for (key, window) in &windows {
            out.push((format!("{i}.{key}"), ds.window(i, key, window)?));
        }
    }
    Ok(out)
}

/// Writes the items to `path` atomically (a temporary file, then a rename).
///
/// # Errors
/// The file cannot be written.
pub fn write_items(items: &[(String, WindowValue)], path: &Path) -> Result<()> {
    let io = |source| DatasetError::Io { path: path.to_path_buf(), source };
    let mut buffers: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = Vec::new();
    for (name, v) in items {
        let (dtype, bytes) = match &v.values {
            Values::F32(x) => (Dtype::F32, x.iter().flat_map(|a| a.to_le_bytes()).collect()),
            Values::F64(x) => (Dtype::F64, x.iter().flat_map(|a| a.to_le_bytes()).collect()),
            Values::I64(x) => (Dtype::I64, x.iter().flat_map(|a| a.to_le_bytes()).collect()),
            Values::Bool(x) => (Dtype::BOOL, x.iter().map(|&b| u8::from(b)).collect()),
        };
        buffers.push((name.clone(), dtype, v.shape.clone(), bytes));
        buffers.push((format!("{name}_is_pad"), Dtype::BOOL, vec![v.is_pad.len()], v.is_pad.iter().map(|&b| u8::from(b)).collect()));
    }
    let views = buffers
        .iter()
        .map(|(n, d, s, b)| TensorView::new(*d, s.clone(), b).map(|t| (n.clone(), t)))
        .collect::<std::result::Result<Vec<_>, _>>()
        .map_err(|e| DatasetError::Format { path: path.to_path_buf(), msg: format!("building the safetensors file: {e}") })?;
    let bytes = safetensors::serialize(views, &None)
        .map_err(|e| DatasetError::Format { path: path.to_path_buf(), msg: format!("serializing: {e}") })?;
    let tmp = path.with_extension("safetensors.tmp");
    std::fs::write(&tmp, bytes).map_err(io)?;
    std::fs::rename(&tmp, path).map_err(io)
}
