//! Writing diffusion_policy's replay-buffer layout as a zarr v2 directory store.
//!
//! Conventions reproduced from `diffusion_policy/common/replay_buffer.py` and the shared
//! `pusht_expert_v0.zarr` (written by `pusht_gen_dataset.py::write_zarr`):
//! - root, `data` and `meta` groups (`.zgroup` = `{"zarr_format": 2}`);
//! - each `data/<key>` array: C order, no filters, `fill_value` 0, compressor
//!   `Blosc(zstd, clevel 5, BITSHUFFLE)` (DP's "disk" compressor), chunks from
//!   [`get_optimal_chunks`] of the array shape (2 MB target);
//! - `meta/episode_ends`: int64, uncompressed, a single chunk of all episodes.
//!
//! Episodes are appended incrementally: rows are buffered per array until a whole chunk is
//! available, then encoded and written with `zarrs`; [`ReplayBufferWriter::finish`] writes the
//! last partial chunks, the final shapes and `meta/episode_ends`. The chunk shape is fixed when
//! an array is created, from `WriterOptions::chunk_len_hint` (pass the expected total number of
//! steps to get the same chunks as an all-at-once write) or, as DP's `add_episode` does, from the
//! first episode's length. [`write_replay_buffer`] writes everything at once.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use serde_json::Value;
use zarrs::array::{Array, ArraySubset};
use zarrs::filesystem::FilesystemStore;

use crate::chunks::{get_optimal_chunks, TARGET_CHUNK_BYTES};
use crate::dtype::Dtype;
use crate::error::{zarr_err, ReplayBufferError, Result};
use crate::meta::{dp_blosc_compressor, to_python_json, write_file, write_zgroup, zarray_document};
use crate::reader::EPISODE_ENDS;

/// Borrowed, typed, flat row-major column data.
#[derive(Clone, Copy, Debug)]
pub enum Column<'a> {
    /// `|u1` data (images).
    U8(&'a [u8]),
    /// `<i8` data.
    I64(&'a [i64]),
    /// `<f4` data.
    F32(&'a [f32]),
    /// `<f8` data.
    F64(&'a [f64]),
}

impl Column<'_> {
    /// The column's element type.
    pub fn dtype(&self) -> Dtype {
        match self {
            Column::U8(_) => Dtype::U8,
            Column::I64(_) => Dtype::I64,
            Column::F32(_) => Dtype::F32,
            Column::F64(_) => Dtype::F64,
        }
    }

    fn len(&self) -> usize {
        match self {
            Column::U8(d) => d.len(),
            Column::I64(d) => d.len(),
            Column::F32(d) => d.len(),
            Column::F64(d) => d.len(),
        }
    }
}

/// Owned, typed, flat row-major column data (what [`ReplayBuffer::read_rows_column`] returns),
/// borrowed as a [`Column`] for an append.
///
/// [`ReplayBuffer::read_rows_column`]: crate::ReplayBuffer::read_rows_column
#[derive(Clone, Debug, PartialEq)]
pub enum ColumnData {
    U8(Vec<u8>),
    I64(Vec<i64>),
    F32(Vec<f32>),
    F64(Vec<f64>),
}

impl ColumnData {
    /// The data as a borrowed column.
    pub fn as_column(&self) -> Column<'_> {
        match self {
            ColumnData::U8(v) => Column::U8(v),
            ColumnData::I64(v) => Column::I64(v),
            ColumnData::F32(v) => Column::F32(v),
            ColumnData::F64(v) => Column::F64(v),
        }
    }
}

/// One array's data for an append: `data/<key>` with per-row shape `row_shape`.
#[derive(Clone, Copy, Debug)]
pub struct Field<'a> {
    /// Array name under `data/` (e.g. `img`, `state`).
    pub key: &'a str,
    /// Shape of one row, e.g. `[96, 96, 3]` for images or `[5]` for states.
    pub row_shape: &'a [u64],
    /// The rows, flat row-major; its length must be a multiple of the row size.
    pub data: Column<'a>,
}

impl<'a> Field<'a> {
    /// A field.
    pub fn new(key: &'a str, row_shape: &'a [u64], data: Column<'a>) -> Self {
        Field {
            key,
            row_shape,
            data,
        }
    }
}

/// Options of [`ReplayBufferWriter::create`].
#[derive(Clone, Debug)]
pub struct WriterOptions {
    /// Replace an existing store at the path.
    pub overwrite: bool,
    /// Number of steps used to choose chunk shapes (DP's rule on `[hint, row_shape…]`); `None`
    /// uses the first episode's length, as DP's `ReplayBuffer.add_episode`.
    pub chunk_len_hint: Option<u64>,
    /// Explicit chunk shapes per key (overrides the rule).
    pub chunks: BTreeMap<String, Vec<u64>>,
    /// The compressor document for `data/*` (default: DP's Blosc zstd 5 bitshuffle); `Null` for
    /// none.
    pub compressor: Value,
}

impl Default for WriterOptions {
    fn default() -> Self {
        WriterOptions {
            overwrite: false,
            chunk_len_hint: None,
            chunks: BTreeMap::new(),
            compressor: dp_blosc_compressor(),
        }
    }
}

#[derive(Debug)]
enum Pending {
    U8(Vec<u8>),
    I64(Vec<i64>),
    F32(Vec<f32>),
    F64(Vec<f64>),
}

impl Pending {
    fn new(d: Dtype) -> Self {
        match d {
            Dtype::U8 => Pending::U8(Vec::new()),
            Dtype::I64 => Pending::I64(Vec::new()),
            Dtype::F32 => Pending::F32(Vec::new()),
            Dtype::F64 => Pending::F64(Vec::new()),
        }
    }

    fn len(&self) -> usize {
        match self {
            Pending::U8(v) => v.len(),
            Pending::I64(v) => v.len(),
            Pending::F32(v) => v.len(),
            Pending::F64(v) => v.len(),
        }
    }

    fn extend(&mut self, c: &Column<'_>) -> bool {
        match (self, c) {
            (Pending::U8(v), Column::U8(d)) => v.extend_from_slice(d),
            (Pending::I64(v), Column::I64(d)) => v.extend_from_slice(d),
            (Pending::F32(v), Column::F32(d)) => v.extend_from_slice(d),
            (Pending::F64(v), Column::F64(d)) => v.extend_from_slice(d),
            _ => return false,
        }
        true
    }
}

#[derive(Debug)]
struct ArrayWriter {
    key: String,
    dtype: Dtype,
    row_shape: Vec<u64>,
    chunks: Vec<u64>,
    array: Array<FilesystemStore>,
    pending: Pending,
    flushed_rows: u64,
}

impl ArrayWriter {
    fn row_len(&self) -> usize {
        self.row_shape.iter().product::<u64>() as usize
    }
}

/// An incremental writer of a replay-buffer store. Call [`finish`](Self::finish) at the end; a
/// writer dropped without it leaves an incomplete store.
#[derive(Debug)]
pub struct ReplayBufferWriter {
    path: PathBuf,
    store: Arc<FilesystemStore>,
    opts: WriterOptions,
    arrays: BTreeMap<String, ArrayWriter>,
    episode_ends: Vec<i64>,
    n_steps: u64,
}

impl ReplayBufferWriter {
    /// Creates a new store at `path` (root, `data` and `meta` groups).
    pub fn create(path: impl AsRef<Path>, opts: WriterOptions) -> Result<Self> {
        let path = path.as_ref().to_path_buf();
        if path.exists() {
            if !opts.overwrite {
                return Err(ReplayBufferError::Exists(path));
            }
            std::fs::remove_dir_all(&path).map_err(|source| ReplayBufferError::Io {
                path: path.clone(),
                source,
            })?;
        }
        write_zgroup(&path)?;
        write_zgroup(&path.join("data"))?;
        write_zgroup(&path.join("meta"))?;
        let store = Arc::new(FilesystemStore::new(&path).map_err(|e| zarr_err(&path, "", e))?);
        Ok(ReplayBufferWriter {
            path,
            store,
            opts,
            arrays: BTreeMap::new(),
            episode_ends: Vec::new(),
            n_steps: 0,
        })
    }

    /// Steps written so far.
    pub fn n_steps(&self) -> u64 {
        self.n_steps
    }

    /// Episodes written so far.
    pub fn n_episodes(&self) -> usize {
        self.episode_ends.len()
    }

    fn col_err(&self, key: &str, message: String) -> ReplayBufferError {
        ReplayBufferError::Column {
            path: self.path.clone(),
            key: format!("data/{key}"),
            message,
        }
    }

    fn write_zarray(
        &self,
        key: &str,
        shape: &[u64],
        chunks: &[u64],
        dtype: Dtype,
        compressor: &Value,
    ) -> Result<()> {
        let dir = self.path.join(key);
        std::fs::create_dir_all(&dir).map_err(|source| ReplayBufferError::Io {
            path: dir.clone(),
            source,
        })?;
        write_file(
            &dir.join(".zarray"),
            &to_python_json(&zarray_document(shape, chunks, dtype, compressor)),
        )
    }

    /// Appends one episode: every field must have the same number of rows (at least one), and
    /// after the first episode the same keys, dtypes and row shapes.
    pub fn append_episode(&mut self, fields: &[Field<'_>]) -> Result<()> {
        let rows = self.append_rows(fields)?;
        if rows == 0 {
            return Err(self.col_err(
                fields.first().map_or("", |f| f.key),
                "an episode must have at least one step".into(),
            ));
        }
        self.episode_ends.push(self.n_steps as i64);
        Ok(())
    }

    /// Appends rows without closing an episode (used by [`write_replay_buffer`]).
    fn append_rows(&mut self, fields: &[Field<'_>]) -> Result<u64> {
        if fields.is_empty() {
            return Err(self.col_err("", "no fields given".into()));
        }
        // Validate: row counts, duplicates, and consistency with existing arrays.
        let mut rows: Option<u64> = None;
        let mut seen = std::collections::BTreeSet::new();
        for f in fields {
            if f.key.is_empty() || f.key.contains('/') || f.key.starts_with('.') {
                return Err(self.col_err(f.key, "invalid key (must be a plain name)".into()));
            }
            if !seen.insert(f.key) {
                return Err(self.col_err(f.key, "given twice".into()));
            }
            let row_len = f.row_shape.iter().product::<u64>() as usize;
            if row_len == 0 || f.data.len() % row_len != 0 {
                return Err(self.col_err(
                    f.key,
                    format!(
                        "{} elements is not a whole number of rows of shape {:?}",
                        f.data.len(),
                        f.row_shape
                    ),
                ));
            }
            let r = (f.data.len() / row_len) as u64;
            match rows {
                None => rows = Some(r),
                Some(r0) if r0 != r => {
                    return Err(self.col_err(
                        f.key,
                        format!("{r} rows, but `data/{}` has {r0}", fields[0].key),
                    ))
                }
                _ => {}
            }
            if let Some(a) = self.arrays.get(f.key) {
                if a.dtype != f.data.dtype() {
                    return Err(ReplayBufferError::WrongDtype {
                        path: self.path.clone(),
                        key: format!("data/{}", f.key),
                        expected: a.dtype.zarr_str().into(),
                        found: f.data.dtype().zarr_str().into(),
                    });
                }
                if a.row_shape != f.row_shape {
                    return Err(self.col_err(
                        f.key,
                        format!(
                            "row shape {:?}, the array has {:?}",
                            f.row_shape, a.row_shape
                        ),
                    ));
                }
            } else if !self.arrays.is_empty() {
                return Err(self.col_err(f.key, "not present in the first episode".into()));
            }
        }
        if !self.arrays.is_empty() {
            if let Some(k) = self.arrays.keys().find(|k| !seen.contains(k.as_str())) {
                return Err(self.col_err(k, "missing from this episode".into()));
            }
        }
        let rows = rows.unwrap_or(0);

        // Create the arrays on first use.
        if self.arrays.is_empty() {
            let hint = self.opts.chunk_len_hint.unwrap_or(rows).max(1);
            for f in fields {
                let key = format!("data/{}", f.key);
                let mut shape = vec![hint];
                shape.extend_from_slice(f.row_shape);
                let chunks = match self
                    .opts
                    .chunks
                    .get(f.key)
                    .or_else(|| self.opts.chunks.get(&key))
                {
                    Some(c) => {
                        if c.len() != shape.len() || c.contains(&0) {
                            return Err(self.col_err(
                                f.key,
                                format!(
                                    "chunk shape {c:?} does not fit rows of shape {:?}",
                                    f.row_shape
                                ),
                            ));
                        }
                        c.clone()
                    }
                    None => get_optimal_chunks(&shape, f.data.dtype().size(), TARGET_CHUNK_BYTES),
                };
                let mut shape0 = vec![0u64];
                shape0.extend_from_slice(f.row_shape);
                let compressor = self.opts.compressor.clone();
                self.write_zarray(&key, &shape0, &chunks, f.data.dtype(), &compressor)?;
                let array = Array::open(self.store.clone(), &format!("/{key}"))
                    .map_err(|e| zarr_err(&self.path, &key, e))?;
                self.arrays.insert(
                    f.key.to_string(),
                    ArrayWriter {
                        key,
                        dtype: f.data.dtype(),
                        row_shape: f.row_shape.to_vec(),
                        chunks,
                        array,
                        pending: Pending::new(f.data.dtype()),
                        flushed_rows: 0,
                    },
                );
            }
        }

        for f in fields {
            if let Some(a) = self.arrays.get_mut(f.key) {
                a.pending.extend(&f.data);
            }
        }
        self.n_steps += rows;
        let keys: Vec<String> = self.arrays.keys().cloned().collect();
        for k in keys {
            self.flush(&k, false)?;
        }
        Ok(rows)
    }

    /// Writes whole chunks (or, with `all`, everything) of the pending rows of `key`.
    fn flush(&mut self, key: &str, all: bool) -> Result<()> {
        let path = self.path.clone();
        let n_steps = self.n_steps;
        let Some(a) = self.arrays.get_mut(key) else {
            return Ok(());
        };
        let row_len = a.row_len();
        let chunk_rows = a.chunks[0];
        let pending_rows = (a.pending.len() / row_len) as u64;
        let n_write = if all {
            pending_rows
        } else {
            pending_rows / chunk_rows * chunk_rows
        };
        if n_write == 0 {
            return Ok(());
        }
        let mut shape = vec![n_steps];
        shape.extend_from_slice(&a.row_shape);
        a.array
            .set_shape(shape)
            .map_err(|e| zarr_err(&path, &a.key, e))?;
        let start = a.flushed_rows;
        let ranges: Vec<std::ops::Range<u64>> = std::iter::once(start..start + n_write)
            .chain(a.row_shape.iter().map(|&d| 0..d))
            .collect();
        let subset = ArraySubset::new_with_ranges(&ranges);
        let n_el = n_write as usize * row_len;
        let res = match &mut a.pending {
            Pending::U8(v) => {
                let r = a.array.store_array_subset(&subset, &v[..n_el]);
                v.drain(..n_el);
                r
            }
            Pending::I64(v) => {
                let r = a.array.store_array_subset(&subset, &v[..n_el]);
                v.drain(..n_el);
                r
            }
            Pending::F32(v) => {
                let r = a.array.store_array_subset(&subset, &v[..n_el]);
                v.drain(..n_el);
                r
            }
            Pending::F64(v) => {
                let r = a.array.store_array_subset(&subset, &v[..n_el]);
                v.drain(..n_el);
                r
            }
        };
        res.map_err(|e| zarr_err(&path, &a.key, e))?;
        a.flushed_rows += n_write;
        Ok(())
    }

    /// Writes the remaining rows, the final array shapes and `meta/episode_ends`. Rows appended
    /// after the last episode end are an error.
    pub fn finish(mut self) -> Result<PathBuf> {
        let last_end = self.episode_ends.last().copied().unwrap_or(0) as u64;
        if last_end != self.n_steps {
            return Err(ReplayBufferError::EpisodeEnds {
                path: self.path.clone(),
                message: format!(
                    "{} steps written but the last episode ends at {last_end}",
                    self.n_steps
                ),
            });
        }
        let keys: Vec<String> = self.arrays.keys().cloned().collect();
        for k in &keys {
            self.flush(k, true)?;
        }
        for k in &keys {
            let a = &self.arrays[k];
            let mut shape = vec![self.n_steps];
            shape.extend_from_slice(&a.row_shape);
            let (key, chunks, dtype) = (a.key.clone(), a.chunks.clone(), a.dtype);
            let compressor = self.opts.compressor.clone();
            self.write_zarray(&key, &shape, &chunks, dtype, &compressor)?;
        }
        // meta/episode_ends: int64, uncompressed, one chunk.
        let n = self.episode_ends.len() as u64;
        self.write_zarray(EPISODE_ENDS, &[n], &[n.max(1)], Dtype::I64, &Value::Null)?;
        if n > 0 {
            let array = Array::open(self.store.clone(), &format!("/{EPISODE_ENDS}"))
                .map_err(|e| zarr_err(&self.path, EPISODE_ENDS, e))?;
            let subset = ArraySubset::new_with_ranges(std::slice::from_ref(&(0..n)));
            array
                .store_array_subset(&subset, self.episode_ends.as_slice())
                .map_err(|e| zarr_err(&self.path, EPISODE_ENDS, e))?;
        }
        Ok(self.path)
    }
}

/// Writes a whole replay buffer at once, with the chunking of an all-at-once DP write (chunks
/// from the full shapes, as the shared `pusht_expert_v0.zarr`). `episode_ends` is cumulative and
/// must end at the number of rows.
pub fn write_replay_buffer(
    path: impl AsRef<Path>,
    fields: &[Field<'_>],
    episode_ends: &[i64],
    overwrite: bool,
) -> Result<PathBuf> {
    let path = path.as_ref();
    let mut prev = 0i64;
    for (i, &e) in episode_ends.iter().enumerate() {
        if e < prev || (i == 0 && e < 0) {
            return Err(ReplayBufferError::EpisodeEnds {
                path: path.to_path_buf(),
                message: format!("not monotone: episode_ends[{i}] = {e} < {prev}"),
            });
        }
        prev = e;
    }
    let total = episode_ends.last().copied().unwrap_or(0) as u64;
    let opts = WriterOptions {
        overwrite,
        chunk_len_hint: Some(total.max(1)),
        ..WriterOptions::default()
    };
    let mut w = ReplayBufferWriter::create(path, opts)?;
    let rows = w.append_rows(fields)?;
    if rows != total {
        return Err(ReplayBufferError::EpisodeEnds {
            path: path.to_path_buf(),
            message: format!("last episode end is {total} but the data has {rows} rows"),
        });
    }
    w.episode_ends = episode_ends.to_vec();
    w.finish()
}
