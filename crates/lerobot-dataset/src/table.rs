//! Parquet columns as flat vectors: a LeRobot table holds scalars (`timestamp`, `index`, …) and
//! fixed-width vectors (`observation.state`, `action`, as `fixed_size_list<float>` or `list`).
use std::collections::BTreeMap;
use std::fs::File;
use std::path::Path;

use arrow_array::cast::AsArray;
use arrow_array::types::{Float32Type, Float64Type, Int32Type, Int64Type};
use arrow_array::{Array, ArrayRef};
use arrow_schema::DataType;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;

use crate::error::{DatasetError, Result};

/// The values of one column, row-major, `width` values per row.
#[derive(Debug, Clone, PartialEq)]
pub enum Values {
    F32(Vec<f32>),
    F64(Vec<f64>),
    I64(Vec<i64>),
    Bool(Vec<bool>),
}

impl Values {
    /// Number of values.
    pub fn len(&self) -> usize {
        match self {
            Self::F32(v) => v.len(),
            Self::F64(v) => v.len(),
            Self::I64(v) => v.len(),
            Self::Bool(v) => v.len(),
        }
    }

    /// The values as f32 (booleans as 0/1), as a training batch holds them.
    pub fn into_f32(self) -> Vec<f32> {
        match self {
            Self::F32(v) => v,
            Self::F64(v) => v.iter().map(|&x| x as f32).collect(),
            Self::I64(v) => v.iter().map(|&x| x as f32).collect(),
            Self::Bool(v) => v.iter().map(|&x| f32::from(u8::from(x))).collect(),
        }
    }

    /// Whether there are no values.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The values as f64 (booleans as 0/1), for statistics.
    pub fn into_f64(self) -> Vec<f64> {
        match self {
            Self::F32(v) => v.iter().map(|&x| f64::from(x)).collect(),
            Self::F64(v) => v,
            Self::I64(v) => v.iter().map(|&x| x as f64).collect(),
            Self::Bool(v) => v.iter().map(|&x| f64::from(u8::from(x))).collect(),
        }
    }

    /// Appends `other` when it holds the same type (else returns false and changes nothing).
    pub fn extend(&mut self, other: Values) -> bool {
        match (self, other) {
            (Self::F32(a), Self::F32(b)) => a.extend(b),
            (Self::F64(a), Self::F64(b)) => a.extend(b),
            (Self::I64(a), Self::I64(b)) => a.extend(b),
            (Self::Bool(a), Self::Bool(b)) => a.extend(b),
            _ => return false,
        }
        true
    }

    /// The dtype, as LeRobot names it.
    pub fn dtype(&self) -> &'static str {
        match self {
            Self::F32(_) => "float32",
            Self::F64(_) => "float64",
            Self::I64(_) => "int64",
            Self::Bool(_) => "bool",
        }
    }
}

/// One column: `rows` rows of `width` values each.
#[derive(Debug, Clone, PartialEq)]
pub struct Column {
    pub values: Values,
    pub width: usize,
}

impl Column {
    /// Number of rows.
    pub fn rows(&self) -> usize {
        if self.width == 0 {
            0
        } else {
            self.values.len() / self.width
        }
    }

    /// Row `i` as f64 values (for indices and timestamps).
    pub fn row_f64(&self, i: usize) -> Vec<f64> {
        let r = i * self.width..(i + 1) * self.width;
        match &self.values {
            Values::F32(v) => v[r].iter().map(|&x| f64::from(x)).collect(),
            Values::F64(v) => v[r].to_vec(),
            Values::I64(v) => v[r].iter().map(|&x| x as f64).collect(),
            Values::Bool(v) => v[r].iter().map(|&x| f64::from(u8::from(x))).collect(),
        }
    }

    /// The whole column as i64 (an index column), or `None` if it is not integral.
    pub fn as_i64(&self) -> Option<&[i64]> {
        match &self.values {
            Values::I64(v) => Some(v),
            _ => None,
        }
    }
}

/// Reads the columns named in `wanted` (all columns when `None`) of the parquet file at `path`.
/// Columns of a type this reader does not flatten (strings, nested lists) are skipped when not
/// wanted, and an error when wanted.
///
/// # Errors
/// An unreadable or truncated file, a missing wanted column, or a ragged or nullable one.
pub fn read_columns(path: &Path, wanted: Option<&[&str]>) -> Result<BTreeMap<String, Column>> {
    // The parquet crate (60.2) panics inside its decoders on some corrupted files ("Decoder for
    // dict should have been set", an index out of bounds in the byte-stream-split decoder, "Num
    // of bytes exceed MAX_VLQ_BYTE_LEN"; found by the fuzzer): a panic on user data becomes this
    // file's error.
    std::panic::catch_unwind(|| read_columns_unguarded(path, wanted)).unwrap_or_else(|p| {
        let msg = p.downcast_ref::<String>().cloned().or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string())).unwrap_or_default();
        Err(DatasetError::Format { path: path.to_path_buf(), msg: format!("not a readable parquet file: the decoder failed on it ({msg})") })
    })
}

fn read_columns_unguarded(path: &Path, wanted: Option<&[&str]>) -> Result<BTreeMap<String, Column>> {
    let fmt = |msg: String| DatasetError::Format { path: path.to_path_buf(), msg };
    let file = File::open(path).map_err(|source| DatasetError::Io { path: path.to_path_buf(), source })?;
    let builder = ParquetRecordBatchReaderBuilder::try_new(file).map_err(|e| fmt(format!("not a readable parquet file: {e}")))?;
    let schema = builder.schema().clone();
    if let Some(w) = wanted {
        for name in w {
            if schema.field_with_name(name).is_err() {
                return Err(DatasetError::Field { path: path.to_path_buf(), field: (*name).to_string(), msg: "no such column".into() });
            }
        }
    }
    let reader = builder.build().map_err(|e| fmt(format!("not a readable parquet file: {e}")))?;
    let mut out: BTreeMap<String, Column> = BTreeMap::new();
    for batch in reader {
        let batch = batch.map_err(|e| fmt(format!("reading a record batch: {e}")))?;
        for (field, array) in schema.fields().iter().zip(batch.columns()) {
            let name = field.name();
            let is_wanted = wanted.is_none_or(|w| w.contains(&name.as_str()));
            if !is_wanted {
                continue;
            }
            let col = match flatten(array) {
                Ok(c) => c,
                Err(msg) if wanted.is_some() => {
                    return Err(DatasetError::Field { path: path.to_path_buf(), field: name.clone(), msg });
                }
                Err(_) => continue,
            };
            match out.get_mut(name) {
                Some(acc) => {
                    if acc.width != col.width || !acc.values.extend(col.values) {
                        return Err(DatasetError::Field { path: path.to_path_buf(), field: name.clone(), msg: "changes type between record batches".into() });
                    }
                }
                None => {
                    out.insert(name.clone(), col);
                }
            }
        }
    }
    Ok(out)
}

/// An arrow array as a flat column.
fn flatten(array: &ArrayRef) -> std::result::Result<Column, String> {
    if array.null_count() > 0 {
        return Err(format!("{} null values", array.null_count()));
    }
    match array.data_type() {
        DataType::FixedSizeList(_, n) => {
            let list = array.as_fixed_size_list();
            let inner = flatten(list.values())?;
            if inner.width != 1 {
                return Err("nested lists are not supported".into());
            }
            Ok(Column { values: inner.values, width: *n as usize })
        }
        DataType::List(_) => {
            let list = array.as_list::<i32>();
            let offsets = list.value_offsets();
            let widths: Vec<i32> = offsets.windows(2).map(|w| w[1] - w[0]).collect();
            let width = widths.first().copied().unwrap_or(0);
            if widths.iter().any(|&w| w != width) {
                return Err("rows of different lengths".into());
            }
            let start = offsets[0] as usize;
            let end = offsets[offsets.len() - 1] as usize;
            let inner = flatten(&list.values().slice(start, end - start))?;
            if inner.width != 1 {
                return Err("nested lists are not supported".into());
            }
            Ok(Column { values: inner.values, width: width as usize })
        }
        DataType::Float32 => Ok(Column { values: Values::F32(array.as_primitive::<Float32Type>().values().to_vec()), width: 1 }),
        DataType::Float64 => Ok(Column { values: Values::F64(array.as_primitive::<Float64Type>().values().to_vec()), width: 1 }),
        DataType::Int64 => Ok(Column { values: Values::I64(array.as_primitive::<Int64Type>().values().to_vec()), width: 1 }),
        DataType::Int32 => {
            Ok(Column { values: Values::I64(array.as_primitive::<Int32Type>().values().iter().map(|&x| i64::from(x)).collect()), width: 1 })
        }
        DataType::Boolean => Ok(Column { values: Values::Bool(array.as_boolean().iter().map(|b| b.unwrap_or(false)).collect()), width: 1 }),
        other => Err(format!("columns of type {other} are not read")),
    }
}
