//! [`Array`]: a small owned n-dimensional array (shape + flat C-order data), the unit the hdf5
//! reader returns and the bridge's frames carry.
//!
//! Floating-point data keeps its stored width (`f32` stays `f32`, `f64` stays `f64`), images stay
//! `u8`, and integer or boolean datasets (robomimic's `dones`) are widened to `i64`.

/// The element type of an [`Array`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Dtype {
    F32,
    F64,
    U8,
    I64,
}

impl Dtype {
    /// Bytes per element.
    pub fn itemsize(self) -> usize {
        match self {
            Self::F32 => 4,
            Self::F64 => 8,
            Self::U8 => 1,
            Self::I64 => 8,
        }
    }

    /// The name used in the bridge protocol and in summaries: `f32`, `f64`, `u8`, `i64`.
    pub fn name(self) -> &'static str {
        match self {
            Self::F32 => "f32",
            Self::F64 => "f64",
            Self::U8 => "u8",
            Self::I64 => "i64",
        }
    }

    /// The inverse of [`Dtype::name`].
    pub fn from_name(name: &str) -> Option<Self> {
        match name {
            "f32" => Some(Self::F32),
            "f64" => Some(Self::F64),
            "u8" => Some(Self::U8),
            "i64" => Some(Self::I64),
            _ => None,
        }
    }
}

impl std::fmt::Display for Dtype {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// The elements of an [`Array`], flat, in C order.
#[derive(Clone, Debug, PartialEq)]
pub enum ArrayData {
    F32(Vec<f32>),
    F64(Vec<f64>),
    U8(Vec<u8>),
    I64(Vec<i64>),
}

impl ArrayData {
    pub fn dtype(&self) -> Dtype {
        match self {
            Self::F32(_) => Dtype::F32,
            Self::F64(_) => Dtype::F64,
            Self::U8(_) => Dtype::U8,
            Self::I64(_) => Dtype::I64,
        }
    }

    /// Number of elements.
    pub fn len(&self) -> usize {
        match self {
            Self::F32(v) => v.len(),
            Self::F64(v) => v.len(),
            Self::U8(v) => v.len(),
            Self::I64(v) => v.len(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// The shape does not hold the number of elements given.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
#[error("shape {shape:?} holds {expected:?} elements (None: overflow), but {got} were given")]
pub struct ShapeError {
    pub shape: Vec<usize>,
    /// `None` when the product of the shape overflows `usize`.
    pub expected: Option<usize>,
    pub got: usize,
}

/// Number of elements of `shape` (1 for a scalar, `shape == []`); `None` on overflow.
pub fn shape_numel(shape: &[usize]) -> Option<usize> {
    shape.iter().try_fold(1usize, |acc, &d| acc.checked_mul(d))
}

/// An owned n-dimensional array.
///
/// # Shapes
/// `shape` is in C order (row-major), like numpy's: a robomimic low-dim key is `(T, D)`, an image
/// key `(T, H, W, C)` (HWC, `u8`), `actions` `(T, A)`. `shape == []` is a scalar.
#[derive(Clone, Debug, PartialEq)]
pub struct Array {
    shape: Vec<usize>,
    data: ArrayData,
}

impl Array {
    /// Checks that `shape` holds exactly `data.len()` elements.
    pub fn new(shape: Vec<usize>, data: ArrayData) -> Result<Self, ShapeError> {
        let expected = shape_numel(&shape);
        if expected != Some(data.len()) {
            return Err(ShapeError {
                shape,
                expected,
                got: data.len(),
            });
        }
        Ok(Self { shape, data })
    }

    pub fn from_f64(shape: Vec<usize>, data: Vec<f64>) -> Result<Self, ShapeError> {
        Self::new(shape, ArrayData::F64(data))
    }

    pub fn from_f32(shape: Vec<usize>, data: Vec<f32>) -> Result<Self, ShapeError> {
        Self::new(shape, ArrayData::F32(data))
    }

    pub fn from_u8(shape: Vec<usize>, data: Vec<u8>) -> Result<Self, ShapeError> {
        Self::new(shape, ArrayData::U8(data))
    }

    pub fn from_i64(shape: Vec<usize>, data: Vec<i64>) -> Result<Self, ShapeError> {
        Self::new(shape, ArrayData::I64(data))
    }

    pub fn shape(&self) -> &[usize] {
        &self.shape
    }

    pub fn ndim(&self) -> usize {
        self.shape.len()
    }

    /// Length of the first axis (the time axis of a robomimic dataset); 1 for a scalar.
    pub fn len(&self) -> usize {
        self.shape.first().copied().unwrap_or(1)
    }

    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    /// Number of elements.
    pub fn numel(&self) -> usize {
        self.data.len()
    }

    pub fn dtype(&self) -> Dtype {
        self.data.dtype()
    }

    pub fn data(&self) -> &ArrayData {
        &self.data
    }

    pub fn into_data(self) -> ArrayData {
        self.data
    }

    pub fn into_parts(self) -> (Vec<usize>, ArrayData) {
        (self.shape, self.data)
    }

    pub fn as_f64(&self) -> Option<&[f64]> {
        match &self.data {
            ArrayData::F64(v) => Some(v),
            _ => None,
        }
    }

    pub fn as_f32(&self) -> Option<&[f32]> {
        match &self.data {
            ArrayData::F32(v) => Some(v),
            _ => None,
        }
    }

    pub fn as_u8(&self) -> Option<&[u8]> {
        match &self.data {
            ArrayData::U8(v) => Some(v),
            _ => None,
        }
    }

    pub fn as_i64(&self) -> Option<&[i64]> {
        match &self.data {
            ArrayData::I64(v) => Some(v),
            _ => None,
        }
    }

    /// The elements as `f64`, whatever the dtype (exact for `f32`, `u8`, and `i64` up to 2^53).
    pub fn to_f64_vec(&self) -> Vec<f64> {
        match &self.data {
            ArrayData::F32(v) => v.iter().map(|&x| f64::from(x)).collect(),
            ArrayData::F64(v) => v.clone(),
            ArrayData::U8(v) => v.iter().map(|&x| f64::from(x)).collect(),
            ArrayData::I64(v) => v.iter().map(|&x| x as f64).collect(),
        }
    }

    /// The elements as little-endian bytes, C order (the bridge's wire format).
    pub fn to_le_bytes(&self) -> Vec<u8> {
        match &self.data {
            ArrayData::F32(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            ArrayData::F64(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
            ArrayData::U8(v) => v.clone(),
            ArrayData::I64(v) => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        }
    }

    /// The inverse of [`Array::to_le_bytes`].
    pub fn from_le_bytes(
        dtype: Dtype,
        shape: Vec<usize>,
        bytes: &[u8],
    ) -> Result<Self, ShapeError> {
        let numel = shape_numel(&shape);
        let fits = numel.and_then(|n| n.checked_mul(dtype.itemsize())) == Some(bytes.len());
        if !fits {
            return Err(ShapeError {
                shape,
                expected: numel,
                got: bytes.len() / dtype.itemsize(),
            });
        }
        let data = match dtype {
            Dtype::U8 => ArrayData::U8(bytes.to_vec()),
            Dtype::F32 => ArrayData::F32(
                bytes
                    .chunks_exact(4)
                    .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                    .collect(),
            ),
            Dtype::F64 => ArrayData::F64(
                bytes
                    .chunks_exact(8)
                    .map(|c| f64::from_le_bytes(le8(c)))
                    .collect(),
            ),
            Dtype::I64 => ArrayData::I64(
                bytes
                    .chunks_exact(8)
                    .map(|c| i64::from_le_bytes(le8(c)))
                    .collect(),
            ),
        };
        Self::new(shape, data)
    }
}

/// `c` comes from `chunks_exact(8)`.
fn le8(c: &[u8]) -> [u8; 8] {
    let mut out = [0u8; 8];
    out.copy_from_slice(c);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn new_checks_the_shape() {
        assert!(Array::from_f64(vec![2, 3], vec![0.0; 6]).is_ok());
        let err = Array::from_f64(vec![2, 3], vec![0.0; 5]).unwrap_err();
        assert_eq!(err.expected, Some(6));
        let err = Array::from_u8(vec![usize::MAX, 2], vec![]).unwrap_err();
        assert_eq!(err.expected, None);
        // A scalar holds one element.
        assert_eq!(Array::from_i64(vec![], vec![7]).map(|a| a.len()), Ok(1));
    }

    #[test]
    fn le_bytes_round_trip_every_dtype() {
        let arrays = [
            Array::from_f32(vec![3], vec![1.5, -0.0, f32::MIN_POSITIVE]).unwrap(),
            Array::from_f64(vec![1, 2], vec![std::f64::consts::PI, -1e300]).unwrap(),
            Array::from_u8(vec![2, 2], vec![0, 1, 254, 255]).unwrap(),
            Array::from_i64(vec![2], vec![i64::MIN, 42]).unwrap(),
        ];
        for a in arrays {
            let bytes = a.to_le_bytes();
            assert_eq!(bytes.len(), a.numel() * a.dtype().itemsize());
            let back = Array::from_le_bytes(a.dtype(), a.shape().to_vec(), &bytes).unwrap();
            assert_eq!(back, a);
        }
        assert!(Array::from_le_bytes(Dtype::F64, vec![2], &[0u8; 15]).is_err());
    }
}
