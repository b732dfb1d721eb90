//! Element types of replay-buffer arrays and their zarr v2 `dtype` strings (numpy `dtype.str`).

/// The element types this crate reads and writes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Dtype {
    /// `|u1` (images).
    U8,
    /// `<i8` (`meta/episode_ends`).
    I64,
    /// `<f4` (low-dimensional data in diffusion_policy's buffers).
    F32,
    /// `<f8`.
    F64,
}

impl Dtype {
    /// The zarr v2 / numpy `dtype.str` spelling.
    pub fn zarr_str(self) -> &'static str {
        match self {
            Dtype::U8 => "|u1",
            Dtype::I64 => "<i8",
            Dtype::F32 => "<f4",
            Dtype::F64 => "<f8",
        }
    }

    /// Parses a zarr v2 dtype string (`|u1`, `<i8`, `<f4`, `<f8`; `u1`/`<u1` are accepted).
    pub fn from_zarr_str(s: &str) -> Option<Dtype> {
        match s {
            "|u1" | "<u1" | "u1" => Some(Dtype::U8),
            "<i8" => Some(Dtype::I64),
            "<f4" => Some(Dtype::F32),
            "<f8" => Some(Dtype::F64),
            _ => None,
        }
    }

    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            Dtype::U8 => 1,
            Dtype::F32 => 4,
            Dtype::I64 | Dtype::F64 => 8,
        }
    }

    /// The `fill_value` Python zarr writes for a zero-initialised array of this type.
    pub(crate) fn zero_fill(self) -> serde_json::Value {
        match self {
            Dtype::U8 | Dtype::I64 => serde_json::json!(0),
            Dtype::F32 | Dtype::F64 => serde_json::json!(0.0),
        }
    }
}

impl std::fmt::Display for Dtype {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.zarr_str())
    }
}

/// A Rust element type stored in a replay buffer.
pub trait BufferElement: zarrs::array::ElementOwned + Copy + Send + Sync + 'static {
    /// Its zarr dtype.
    const DTYPE: Dtype;
}

impl BufferElement for u8 {
    const DTYPE: Dtype = Dtype::U8;
}
impl BufferElement for i64 {
    const DTYPE: Dtype = Dtype::I64;
}
impl BufferElement for f32 {
    const DTYPE: Dtype = Dtype::F32;
}
impl BufferElement for f64 {
    const DTYPE: Dtype = Dtype::F64;
}
