//! Arrow columns for the parquet files a LeRobot v3.0 dataset holds, and writing them
//! (snappy-compressed, as LeRobot's pyarrow writer does).
use std::fs::File;
use std::path::Path;
use std::sync::Arc;

use arrow_array::builder::{Float64Builder, Int64Builder, ListBuilder, StringBuilder};
use arrow_array::{Array, ArrayRef, BooleanArray, FixedSizeListArray, Float32Array, Float64Array, Int64Array, LargeStringArray, RecordBatch};
use arrow_schema::{Field, Schema};
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;

use super::stats::StatValue;
use crate::error::{DatasetError, Result};
use crate::table::Values;

/// A feature's column: a plain column when `scalar` (shape (1,)), else a fixed-size list of
/// `width` values per row, as LeRobot's `datasets` features store them.
pub(crate) fn values_array(values: &Values, width: usize, scalar: bool) -> ArrayRef {
    let flat: ArrayRef = match values {
        Values::F32(v) => Arc::new(Float32Array::from(v.clone())),
        Values::F64(v) => Arc::new(Float64Array::from(v.clone())),
        Values::I64(v) => Arc::new(Int64Array::from(v.clone())),
        Values::Bool(v) => Arc::new(BooleanArray::from(v.clone())),
    };
    if scalar {
        return flat;
    }
    let item = Arc::new(Field::new("element", flat.data_type().clone(), true));
    Arc::new(FixedSizeListArray::new(item, width as i32, flat, None))
}

/// An int64 column.
pub(crate) fn i64_array(v: Vec<i64>) -> ArrayRef {
    Arc::new(Int64Array::from(v))
}

/// A float64 column.
pub(crate) fn f64_array(v: Vec<f64>) -> ArrayRef {
    Arc::new(Float64Array::from(v))
}

/// A `large_string` column (pandas' string index, as in `meta/tasks.parquet`).
pub(crate) fn large_string_array(v: &[String]) -> ArrayRef {
    Arc::new(LargeStringArray::from_iter_values(v.iter()))
}

/// A `list<string>` column (`meta/episodes`' `tasks`).
pub(crate) fn string_list_array(rows: &[Vec<String>]) -> ArrayRef {
    let mut b = ListBuilder::new(StringBuilder::new()).with_field(Arc::new(Field::new("element", arrow_schema::DataType::Utf8, true)));
    for r in rows {
        for s in r {
            b.values().append_value(s);
        }
        b.append(true);
    }
    Arc::new(b.finish())
}

/// One statistic of every episode as LeRobot's episode table stores it: `list<double>` per
/// dimension, `list<int64>` for `count`, `list<list<list<double>>>` for camera channels.
///
/// # Errors
/// Rows that mix kinds of statistic (a bug, not user data: the caller builds them all alike).
pub(crate) fn stat_array(rows: &[StatValue]) -> std::result::Result<ArrayRef, String> {
    let el = |t: arrow_schema::DataType| Arc::new(Field::new("element", t, true));
    match rows.first() {
        Some(StatValue::Count(_)) => {
            let mut b = ListBuilder::new(Int64Builder::new()).with_field(el(arrow_schema::DataType::Int64));
            for r in rows {
                let StatValue::Count(n) = r else { return Err("mixed statistic kinds".into()) };
                b.values().append_value(*n);
                b.append(true);
            }
            Ok(Arc::new(b.finish()))
        }
        Some(StatValue::PerChannel(_)) => {
            let inner = ListBuilder::new(Float64Builder::new()).with_field(el(arrow_schema::DataType::Float64));
            let inner_t = arrow_schema::DataType::List(el(arrow_schema::DataType::Float64));
            let mid = ListBuilder::new(inner).with_field(el(inner_t.clone()));
            let mut b = ListBuilder::new(mid).with_field(el(arrow_schema::DataType::List(el(inner_t))));
            for r in rows {
                let StatValue::PerChannel(v) = r else { return Err("mixed statistic kinds".into()) };
                for x in v {
                    b.values().values().values().append_value(*x);
                    b.values().values().append(true);
                    b.values().append(true);
                }
                b.append(true);
            }
            Ok(Arc::new(b.finish()))
        }
        _ => {
            let mut b = ListBuilder::new(Float64Builder::new()).with_field(el(arrow_schema::DataType::Float64));
            for r in rows {
                let StatValue::Floats(v) = r else { return Err("mixed statistic kinds".into()) };
                b.values().append_slice(v);
                b.append(true);
            }
            Ok(Arc::new(b.finish()))
        }
    }
}

/// Writes `columns` (equal lengths) as one parquet file, with `metadata` (key, JSON text) in
/// the arrow schema, where pandas and `datasets` look for theirs.
///
/// # Errors
/// Columns of unequal length, or a write failure; both name `path`.
pub(crate) fn write_parquet(path: &Path, columns: Vec<(String, ArrayRef)>, metadata: Option<(&str, String)>) -> Result<()> {
    let fmt = |msg: String| DatasetError::Format { path: path.to_path_buf(), msg };
    let fields: Vec<Field> = columns.iter().map(|(k, a)| Field::new(k, a.data_type().clone(), true)).collect();
    let mut schema = Schema::new(fields);
    if let Some((k, v)) = metadata {
        schema = schema.with_metadata(std::collections::HashMap::from([(k.to_string(), v)]));
    }
    let schema = Arc::new(schema);
    let batch = RecordBatch::try_new(schema.clone(), columns.into_iter().map(|(_, a)| a).collect()).map_err(|e| fmt(format!("building the table: {e}")))?;
    let file = File::create(path).map_err(|source| DatasetError::Io { path: path.to_path_buf(), source })?;
    let props = WriterProperties::builder().set_compression(Compression::SNAPPY).build();
    let mut w = ArrowWriter::try_new(file, schema, Some(props)).map_err(|e| fmt(format!("parquet writer: {e}")))?;
    w.write(&batch).map_err(|e| fmt(format!("writing parquet: {e}")))?;
    w.close().map_err(|e| fmt(format!("closing parquet: {e}")))?;
    Ok(())
}
