//! Converting between diffusion_policy's zarr replay buffer and a LeRobot v3.0 dataset.
//!
//! Keys map by rule, so that a round trip restores them:
//!
//! | zarr `data/…` | LeRobot feature |
//! |---|---|
//! | `img` (uint8 (H, W, 3)) | `observation.image` (video) |
//! | other uint8 (H, W, 3) `K` | `observation.images.K` (video) |
//! | `action` | `action` |
//! | any other `K` | `observation.K` |
//!
//! Rows of more than one dimension (Push-T's `keypoint`, (9, 2)) are flattened for LeRobot and
//! come back as (D,); uint8 arrays that are not images are written as int64. A replay buffer
//! holds no frame rate or task text: both are options ([`ZarrToLeRobot`]). Video is lossy (AV1):
//! everything else round-trips exactly.
use std::path::{Path, PathBuf};

use diffpolicy_replay_buffer::{write_replay_buffer, ColumnData, Dtype, Field, ReplayBuffer};

use crate::dataset::{LeRobotDataset, INDEX_COLUMNS};
use crate::error::{DatasetError, Result};
use crate::table::Values;
use crate::write::{DatasetWriter, EpisodeData, FeatureSpec, WriteOptions};

/// How to write a replay buffer as a LeRobot dataset.
#[derive(Debug, Clone, PartialEq)]
pub struct ZarrToLeRobot {
    /// Frames per second (Push-T: 10).
    pub fps: f64,
    /// The task text of every episode.
    pub task: String,
    pub write: WriteOptions,
}

impl Default for ZarrToLeRobot {
    fn default() -> Self {
        Self { fps: 10.0, task: "Push the T-shaped block onto the target.".into(), write: WriteOptions::default() }
    }
}

/// The LeRobot feature for zarr array `data/<key>`.
pub fn lerobot_key(key: &str, is_image: bool) -> String {
    match (key, is_image) {
        ("img", true) => "observation.image".into(),
        (k, true) => format!("observation.images.{k}"),
        ("action", _) => "action".into(),
        (k, false) => format!("observation.{k}"),
    }
}

/// The zarr array name for LeRobot feature `key` (the inverse of [`lerobot_key`]; other names
/// keep their text with `.` and `/` turned into `_`).
pub fn zarr_key(key: &str) -> String {
    if key == "observation.image" {
        return "img".into();
    }
    let rest = key.strip_prefix("observation.images.").or_else(|| key.strip_prefix("observation.")).unwrap_or(key);
    rest.replace(['.', '/'], "_")
}

/// Writes the replay buffer at `zarr` as a LeRobot v3.0 dataset at `out`; `progress` is called
/// with (episodes done, episodes) after each episode.
///
/// # Errors
/// An unreadable buffer, no arrays, an image of odd size, a bad fps, or a write failure.
pub fn zarr_to_lerobot(zarr: &Path, out: &Path, opts: &ZarrToLeRobot, progress: &mut dyn FnMut(usize, usize)) -> Result<PathBuf> {
    let rb = ReplayBuffer::open(zarr)?;
    let mut arrays = Vec::new();
    for full in rb.data_keys() {
        let info = rb.info(full)?;
        let name = full.trim_start_matches("data/").to_string();
        let row: Vec<usize> = info.shape.iter().skip(1).map(|&d| d as usize).collect();
        let is_image = info.dtype == Dtype::U8 && matches!(row.as_slice(), [_, _, 3]);
        let (dtype, shape) = match (is_image, info.dtype) {
            (true, _) => ("video", row.clone()),
            (false, Dtype::F32) => ("float32", vec![row.iter().product()]),
            (false, Dtype::F64) => ("float64", vec![row.iter().product()]),
            (false, Dtype::I64 | Dtype::U8) => ("int64", vec![row.iter().product()]),
        };
        let spec = FeatureSpec { key: lerobot_key(&name, is_image), dtype: dtype.into(), shape, names: serde_json::Value::Null };
        arrays.push((name, spec));
    }
    if arrays.is_empty() {
        return Err(DatasetError::Format { path: zarr.join("data"), msg: "the replay buffer has no data arrays".into() });
    }
    // LeRobot's order: cameras, then the state-like features, then the action (the order
    // info.json lists, which is the order a LeRobot policy concatenates its condition in).
    arrays.sort_by_key(|(name, spec)| (spec.dtype != "video", spec.key == "action", name.clone()));
    let features: Vec<FeatureSpec> = arrays.iter().map(|(_, s)| s.clone()).collect();
    if let Some((_, s)) = arrays.iter().find(|(_, s)| INDEX_COLUMNS.contains(&s.key.as_str())) {
        return Err(DatasetError::Field { path: zarr.join("data"), field: s.key.clone(), msg: "collides with a LeRobot index column".into() });
    }
    let mut writer = DatasetWriter::create(out, opts.fps, features, &opts.write)?;
    let ranges = rb.episode_ranges();
    for (i, rows) in ranges.iter().enumerate() {
        let mut ep = EpisodeData { task: opts.task.clone(), ..EpisodeData::default() };
        for (name, spec) in &arrays {
            let data = rb.read_rows_column(name, rows.clone())?;
            match (spec.dtype.as_str(), data) {
                ("video", ColumnData::U8(v)) => {
                    ep.frames.insert(spec.key.clone(), v);
                }
                (_, ColumnData::F32(v)) => {
                    ep.columns.insert(spec.key.clone(), Values::F32(v));
                }
                (_, ColumnData::F64(v)) => {
                    ep.columns.insert(spec.key.clone(), Values::F64(v));
                }
                (_, ColumnData::I64(v)) => {
                    ep.columns.insert(spec.key.clone(), Values::I64(v));
                }
                (_, ColumnData::U8(v)) => {
                    ep.columns.insert(spec.key.clone(), Values::I64(v.into_iter().map(i64::from).collect()));
                }
            }
        }
        writer.add_episode(&ep)?;
        progress(i + 1, ranges.len());
    }
    writer.finish()
}

/// Writes the LeRobot dataset at `root` as a replay buffer at `out` (cameras decoded to uint8
/// (N, H, W, 3); the index columns left out; episodes in dataset order).
///
/// # Errors
/// An unreadable dataset or video, episodes that do not tile the frames in order, a string
/// feature, or a write failure.
pub fn lerobot_to_zarr(root: &Path, out: &Path, overwrite: bool) -> Result<PathBuf> {
    let ds = LeRobotDataset::open(root)?;
    let mut episodes: Vec<_> = ds.episodes.iter().collect();
    episodes.sort_by_key(|e| e.dataset_from_index);
    let mut ends = Vec::with_capacity(episodes.len());
    let mut at = 0i64;
    for e in &episodes {
        if e.dataset_from_index != at {
            return Err(DatasetError::Field {
                path: root.join("meta/episodes"),
                field: "dataset_from_index".into(),
                msg: format!("episode {} starts at frame {} where {at} was expected: a replay buffer needs episodes back to back", e.episode_index, e.dataset_from_index),
            });
        }
        at = e.dataset_to_index;
        ends.push(at);
    }
    let mut owned: Vec<(String, Vec<u64>, ColumnData)> = Vec::new();
    for (key, f) in ds.info.features.iter() {
        if INDEX_COLUMNS.contains(&key) {
            continue;
        }
        let name = zarr_key(key);
        if owned.iter().any(|(n, _, _)| n == &name) {
            return Err(DatasetError::Field { path: root.join("meta/info.json"), field: format!("features.{key}"), msg: format!("maps to zarr key `{name}`, as another feature does") });
        }
        if f.is_video() {
            let [c, h, w] = ds.video_shape(key)?;
            owned.push((name, vec![h as u64, w as u64, c as u64], ColumnData::U8(ds.camera_frames(key)?)));
            continue;
        }
        let Some(col) = ds.columns.get(key) else {
            return Err(DatasetError::Unsupported { path: root.join("meta/info.json"), what: format!("feature `{key}` of dtype {} in a replay buffer", f.dtype) });
        };
        let data = match &col.values {
            Values::F32(v) => ColumnData::F32(v.clone()),
            Values::F64(v) => ColumnData::F64(v.clone()),
            Values::I64(v) => ColumnData::I64(v.clone()),
            Values::Bool(v) => ColumnData::U8(v.iter().map(|&b| u8::from(b)).collect()),
        };
        owned.push((name, vec![col.width as u64], data));
    }
    let fields: Vec<Field<'_>> = owned.iter().map(|(k, shape, data)| Field::new(k, shape, data.as_column())).collect();
    Ok(write_replay_buffer(out, &fields, &ends, overwrite)?)
}
