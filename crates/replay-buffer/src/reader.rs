//! Reading diffusion_policy's replay-buffer layout from a zarr v2 directory store.
//!
//! Layout (`diffusion_policy/common/replay_buffer.py`): a root group with a `data` group of
//! arrays sharing their first dimension (time steps) and a `meta` group with `episode_ends`, the
//! cumulative end index of every episode (int64). Episode `i` spans rows
//! `episode_ends[i-1]..episode_ends[i]` (from 0 for the first).
//!
//! [`ReplayBuffer::open`] validates the layout up front: every `data/*` array has the same first
//! dimension, `episode_ends` is int64, 1-D, non-decreasing, non-negative, and its last value is
//! that length. Array contents are decoded on demand with `zarrs` (Blosc and uncompressed
//! chunks).

use std::collections::BTreeMap;
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use zarrs::array::{Array, ArraySubset};
use zarrs::filesystem::FilesystemStore;

use crate::dtype::BufferElement;
use crate::error::{zarr_err, ReplayBufferError, Result};
use crate::meta::{read_zarray, ArrayInfo};

/// Key of the episode index array.
pub const EPISODE_ENDS: &str = "meta/episode_ends";

/// An opened, validated replay buffer.
#[derive(Debug)]
pub struct ReplayBuffer {
    path: PathBuf,
    store: Arc<FilesystemStore>,
    arrays: BTreeMap<String, ArrayInfo>,
    episode_ends: Vec<u64>,
    n_steps: u64,
}

/// Reads a whole array with zarrs, checking the element type first.
pub(crate) fn read_array<T: BufferElement>(
    path: &Path,
    store: &Arc<FilesystemStore>,
    info: &ArrayInfo,
    rows: Range<u64>,
) -> Result<Vec<T>> {
    if info.dtype != T::DTYPE {
        return Err(ReplayBufferError::WrongDtype {
            path: path.to_path_buf(),
            key: info.key.clone(),
            expected: T::DTYPE.zarr_str().to_string(),
            found: info.dtype.zarr_str().to_string(),
        });
    }
    if info.shape.is_empty() {
        return Err(ReplayBufferError::Shape {
            path: path.to_path_buf(),
            key: info.key.clone(),
            message: "0-dimensional arrays are not supported".into(),
        });
    }
    if rows.is_empty() {
        return Ok(Vec::new());
    }
    // zarr reads a chunk file that is not there as the fill value: a deleted or lost chunk
    // would become zeros (a normalizer fitted on min = max = 0) without a word. Every chunk the
    // rows need must be on disk (our writer and diffusion_policy's write them all).
    let dir = path.join(&info.key);
    // A Blosc chunk's header states its uncompressed size, which the decoder allocates: it must
    // be the chunk's own size (zarr stores edge chunks whole), or a 100-byte file could claim
    // gigabytes (found by `diffpolicy-fuzz zarr`). One walk over the chunks checks both.
    let blosc = info.compressor.get("id").and_then(serde_json::Value::as_str) == Some("blosc");
    let want = info.chunks.iter().product::<u64>() * info.dtype.size() as u64;
    let header_ok = |k: &str| {
        let mut head = [0u8; 16];
        let read = std::fs::File::open(dir.join(k)).and_then(|mut f| std::io::Read::read_exact(&mut f, &mut head)).is_ok();
        read && u32::from_le_bytes([head[4], head[5], head[6], head[7]]) as u64 == want
    };
    if let Some(chunk) = info.first_missing_chunk(rows.clone(), |k| dir.join(k).is_file() && (!blosc || header_ok(k))) {
        if !dir.join(&chunk).is_file() {
            return Err(ReplayBufferError::MissingChunk { path: path.to_path_buf(), key: info.key.clone(), chunk });
        }
        return Err(ReplayBufferError::Shape {
            path: path.to_path_buf(),
            key: info.key.clone(),
            message: format!("chunk `{}/{chunk}`: its Blosc header does not state the chunk's {want} uncompressed bytes (or the file is shorter than a header)", info.key),
        });
    }
    let array = Array::open(store.clone(), &format!("/{}", info.key))
        .map_err(|e| zarr_err(path, &info.key, e))?;
    let ranges: Vec<Range<u64>> = std::iter::once(rows)
        .chain(info.shape.iter().skip(1).map(|&d| 0..d))
        .collect();
    let subset = ArraySubset::new_with_ranges(&ranges);
    array
        .retrieve_array_subset::<Vec<T>>(&subset)
        .map_err(|e| zarr_err(path, &info.key, e))
}

impl ReplayBuffer {
    /// Opens and validates the store at `path` (a directory with `.zgroup`, `data/`, `meta/`).
    pub fn open(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref().to_path_buf();
        if !path.is_dir() {
            return Err(ReplayBufferError::Io {
                path: path.clone(),
                source: std::io::Error::new(
                    std::io::ErrorKind::NotFound,
                    "not a directory (expected a zarr v2 DirectoryStore)",
                ),
            });
        }
        for group in ["data", "meta"] {
            if !path.join(group).join(".zgroup").is_file() {
                return Err(ReplayBufferError::MissingKey {
                    path: path.clone(),
                    key: group.to_string(),
                });
            }
        }
        let store = Arc::new(FilesystemStore::new(&path).map_err(|e| zarr_err(&path, "", e))?);

        let data_dir = path.join("data");
        let entries = std::fs::read_dir(&data_dir).map_err(|source| ReplayBufferError::Io {
            path: data_dir.clone(),
            source,
        })?;
        let mut arrays = BTreeMap::new();
        for entry in entries {
            let entry = entry.map_err(|source| ReplayBufferError::Io {
                path: data_dir.clone(),
                source,
            })?;
            if entry.path().join(".zarray").is_file() {
                let name = entry.file_name().to_string_lossy().into_owned();
                let key = format!("data/{name}");
                let info = read_zarray(&path, &key)?;
                arrays.insert(key, info);
            }
        }

        // Episode ends.
        let ends_info = read_zarray(&path, EPISODE_ENDS)?;
        if ends_info.shape.len() != 1 {
            return Err(ReplayBufferError::Shape {
                path: path.clone(),
                key: EPISODE_ENDS.into(),
                message: format!("must be 1-D, found shape {:?}", ends_info.shape),
            });
        }
        let raw: Vec<i64> = read_array(&path, &store, &ends_info, 0..ends_info.shape[0])?;
        let mut episode_ends = Vec::with_capacity(raw.len());
        let mut prev = 0i64;
        for (i, &e) in raw.iter().enumerate() {
            if e < prev {
                return Err(ReplayBufferError::EpisodeEnds {
                    path: path.clone(),
                    message: format!("not monotone: episode_ends[{i}] = {e} < {prev}"),
                });
            }
            prev = e;
            episode_ends.push(e as u64);
        }
        let n_steps = episode_ends.last().copied().unwrap_or(0);

        for info in arrays.values() {
            let Some(&len) = info.shape.first() else {
                return Err(ReplayBufferError::Shape {
                    path: path.clone(),
                    key: info.key.clone(),
                    message: "0-dimensional data arrays are not supported".into(),
                });
            };
            if len != n_steps {
                return Err(ReplayBufferError::EpisodeEnds {
                    path: path.clone(),
                    message: format!(
                        "last episode end is {n_steps} but `{}` has {len} rows (shape {:?})",
                        info.key, info.shape
                    ),
                });
            }
        }
        arrays.insert(EPISODE_ENDS.to_string(), ends_info);
        Ok(ReplayBuffer {
            path,
            store,
            arrays,
            episode_ends,
            n_steps,
        })
    }

    /// The store's path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Total number of steps (rows of every `data/*` array).
    pub fn n_steps(&self) -> usize {
        self.n_steps as usize
    }

    /// Number of episodes.
    pub fn n_episodes(&self) -> usize {
        self.episode_ends.len()
    }

    /// The cumulative episode ends (`meta/episode_ends`).
    pub fn episode_ends(&self) -> &[u64] {
        &self.episode_ends
    }

    /// Row range of episode `i`.
    pub fn episode_range(&self, i: usize) -> Result<Range<usize>> {
        let end = *self
            .episode_ends
            .get(i)
            .ok_or_else(|| ReplayBufferError::OutOfRange {
                path: self.path.clone(),
                key: EPISODE_ENDS.into(),
                message: format!(
                    "episode {i} requested, the buffer has {}",
                    self.episode_ends.len()
                ),
            })?;
        let start = if i == 0 { 0 } else { self.episode_ends[i - 1] };
        Ok(start as usize..end as usize)
    }

    /// Row ranges of all episodes.
    pub fn episode_ranges(&self) -> Vec<Range<usize>> {
        let mut start = 0usize;
        self.episode_ends
            .iter()
            .map(|&e| {
                let r = start..e as usize;
                start = e as usize;
                r
            })
            .collect()
    }

    /// Episode lengths.
    pub fn episode_lengths(&self) -> Vec<usize> {
        self.episode_ranges().iter().map(|r| r.len()).collect()
    }

    /// Keys of the `data/*` arrays, sorted (e.g. `data/action`, `data/img`, …).
    pub fn data_keys(&self) -> Vec<&str> {
        self.arrays
            .keys()
            .filter(|k| k.starts_with("data/"))
            .map(String::as_str)
            .collect()
    }

    /// Shape, chunks and dtype of an array (`data/<name>` or `meta/episode_ends`; a bare
    /// name is looked up under `data/`).
    pub fn info(&self, key: &str) -> Result<&ArrayInfo> {
        let full = normalize_key(key);
        self.arrays
            .get(&full)
            .ok_or_else(|| ReplayBufferError::MissingKey {
                path: self.path.clone(),
                key: full,
            })
    }

    /// Reads a whole array as a flat row-major `Vec<T>`.
    pub fn read<T: BufferElement>(&self, key: &str) -> Result<Vec<T>> {
        let info = self.info(key)?;
        read_array(&self.path, &self.store, info, 0..info.rows() as u64)
    }

    /// Reads rows `rows` (first-dimension range) of an array, flat row-major.
    pub fn read_rows<T: BufferElement>(&self, key: &str, rows: Range<usize>) -> Result<Vec<T>> {
        let info = self.info(key)?;
        if rows.start > rows.end || rows.end > info.rows() {
            return Err(ReplayBufferError::OutOfRange {
                path: self.path.clone(),
                key: info.key.clone(),
                message: format!(
                    "rows {}..{} requested, the array has {}",
                    rows.start,
                    rows.end,
                    info.rows()
                ),
            });
        }
        read_array(
            &self.path,
            &self.store,
            info,
            rows.start as u64..rows.end as u64,
        )
    }

    /// Rows `rows` of an array in its own dtype (for copying arrays whatever they hold).
    pub fn read_rows_column(&self, key: &str, rows: Range<usize>) -> Result<crate::ColumnData> {
        use crate::{ColumnData, Dtype};
        Ok(match self.info(key)?.dtype {
            Dtype::U8 => ColumnData::U8(self.read_rows(key, rows)?),
            Dtype::I64 => ColumnData::I64(self.read_rows(key, rows)?),
            Dtype::F32 => ColumnData::F32(self.read_rows(key, rows)?),
            Dtype::F64 => ColumnData::F64(self.read_rows(key, rows)?),
        })
    }

    /// Reads the rows of episode `i` of an array.
    pub fn read_episode<T: BufferElement>(&self, key: &str, i: usize) -> Result<Vec<T>> {
        let r = self.episode_range(i)?;
        self.read_rows(key, r)
    }
}

fn normalize_key(key: &str) -> String {
    let k = key.trim_matches('/');
    if k.contains('/') {
        k.to_string()
    } else {
        format!("data/{k}")
    }
}
