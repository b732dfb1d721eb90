//! Writing LeRobot v3.0 datasets that lerobot itself opens (docs/INTEROP.md, "LeRobot datasets"):
//!
//! ```text
//! meta/info.json                          codebase_version v3.0, fps, features, path templates
//! meta/stats.json                         per feature over all frames (see [`stats`])
//! meta/tasks.parquet                      task_index, with the task text as pandas' index
//! meta/episodes/chunk-000/file-000.parquet   one row per episode: length, index range, data and
//!                                         video file, video time range, per-episode stats
//! data/chunk-000/file-000.parquet         every frame: features + timestamp, frame_index,
//!                                         episode_index, index, task_index
//! videos/{key}/chunk-000/file-000.mp4     each camera as AV1, episodes concatenated ([`av1`])
//! ```
//!
//! One data file and one video file per camera: lerobot reads any chunk/file split that
//! `meta/episodes` names, and one file keeps the writer simple (lerobot's own writer starts a new
//! file past `data_files_size_in_mb` / `video_files_size_in_mb`). The dataset is written into a
//! hidden sibling folder and renamed into place by [`DatasetWriter::finish`], so a crash leaves
//! no half-written dataset under the final name.
pub mod av1;
pub mod stats;
mod tables;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde_json::{json, Value};

use self::av1::{Av1Options, Av1Writer};
use self::stats::{FeatureStats, ImageHistogram, StatValue};
use crate::dataset::INDEX_COLUMNS;
use crate::error::{DatasetError, Result};
use crate::table::Values;

/// A feature to write.
#[derive(Debug, Clone, PartialEq)]
pub struct FeatureSpec {
    pub key: String,
    /// `float32`, `float64`, `int64`, `bool`, or `video` (RGB frames, shape (H, W, 3)).
    pub dtype: String,
    pub shape: Vec<usize>,
    /// `names` as info.json holds them (free-form; `null` for none).
    pub names: Value,
}

impl FeatureSpec {
    /// Values per frame.
    pub fn width(&self) -> usize {
        self.shape.iter().product()
    }

    fn is_video(&self) -> bool {
        self.dtype == "video"
    }
}

/// The columns every data file ends with ([`INDEX_COLUMNS`]: written by the writer, not given by
/// callers), as features: `timestamp` float32, the others int64, each of shape (1,).
fn index_features() -> Vec<FeatureSpec> {
    INDEX_COLUMNS
        .iter()
        .map(|&k| FeatureSpec { key: k.into(), dtype: if k == "timestamp" { "float32" } else { "int64" }.into(), shape: vec![1], names: Value::Null })
        .collect()
}

/// One episode's frames: every non-video feature in `columns` (`length · width` values), every
/// camera in `frames` (`length · H · W · 3` bytes, HWC).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct EpisodeData {
    pub task: String,
    pub columns: BTreeMap<String, Values>,
    pub frames: BTreeMap<String, Vec<u8>>,
}

/// How to write.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct WriteOptions {
    /// Replace a dataset already at the root.
    pub overwrite: bool,
    pub video: Av1Options,
}

/// One row of the episode table.
#[derive(Debug, Clone)]
struct EpisodeRow {
    task: String,
    length: i64,
    from: i64,
    /// By camera: (from_timestamp, to_timestamp) in its video file.
    video_spans: BTreeMap<String, (f64, f64)>,
    /// By feature (every feature, the index columns included), in feature order.
    stats: Vec<(String, FeatureStats)>,
}

/// A LeRobot v3.0 dataset being written, episode by episode.
#[derive(Debug)]
pub struct DatasetWriter {
    root: PathBuf,
    partial: PathBuf,
    overwrite: bool,
    fps: f64,
    features: Vec<FeatureSpec>,
    /// Non-video columns so far, by feature key, the index columns included.
    columns: BTreeMap<String, Values>,
    videos: BTreeMap<String, Av1Writer>,
    histograms: BTreeMap<String, ImageHistogram>,
    tasks: Vec<String>,
    episodes: Vec<EpisodeRow>,
}

impl DatasetWriter {
    /// Starts a dataset at `root` with `features` (in the order info.json will list them, which
    /// is the order LeRobot builds a policy's condition in) at `fps` frames per second.
    ///
    /// # Errors
    /// `root` exists (without `overwrite`); a feature named like an index column, repeated, of
    /// an unknown dtype, or a camera whose shape is not (H, W, 3) with even sides; an fps that
    /// is not a positive whole number (the video time base).
    pub fn create(root: &Path, fps: f64, features: Vec<FeatureSpec>, opts: &WriteOptions) -> Result<Self> {
        let field = |field: String, msg: String| DatasetError::Field { path: root.join("meta/info.json"), field, msg };
        if root.exists() && !opts.overwrite {
            return Err(DatasetError::Format { path: root.to_path_buf(), msg: "already exists (pass overwrite to replace it)".into() });
        }
        if !(fps > 0.0 && fps.fract() == 0.0) {
            return Err(field("fps".into(), format!("must be a positive whole number; got {fps}")));
        }
        let mut seen = std::collections::BTreeSet::new();
        for f in &features {
            let at = format!("features.{}", f.key);
            if INDEX_COLUMNS.contains(&f.key.as_str()) || !seen.insert(f.key.clone()) {
                return Err(field(at, "is an index column or repeated".into()));
            }
            match (f.dtype.as_str(), f.shape.as_slice()) {
                ("video", &[h, w, 3]) if h > 0 && w > 0 && h % 2 == 0 && w % 2 == 0 => {}
                ("video", s) => return Err(field(at, format!("a camera's shape is (H, W, 3) with even H and W; got {s:?}"))),
                ("float32" | "float64" | "int64" | "bool", s) if !s.is_empty() && s.iter().all(|&d| d > 0) => {}
                (d, s) => return Err(field(at, format!("dtype {d} with shape {s:?} is not supported (float32, float64, int64, bool or video)"))),
            }
        }
        let name = root.file_name().map_or_else(|| "dataset".into(), |n| n.to_string_lossy().into_owned());
        let partial = root.with_file_name(format!(".{name}.partial"));
        if partial.exists() {
            std::fs::remove_dir_all(&partial).map_err(|source| DatasetError::Io { path: partial.clone(), source })?;
        }
        let mut videos = BTreeMap::new();
        for f in features.iter().filter(|f| f.is_video()) {
            let dir = partial.join("videos").join(&f.key).join("chunk-000");
            std::fs::create_dir_all(&dir).map_err(|source| DatasetError::Io { path: dir.clone(), source })?;
            videos.insert(f.key.clone(), Av1Writer::create(&dir.join("file-000.mp4"), f.shape[1], f.shape[0], fps, &opts.video)?);
        }
        let index = index_features();
        let columns = features.iter().filter(|f| !f.is_video()).chain(&index).map(|f| (f.key.clone(), empty_like(&f.dtype))).collect();
        Ok(Self { root: root.to_path_buf(), partial, overwrite: opts.overwrite, fps, features, columns, videos, histograms: BTreeMap::new(), tasks: vec![], episodes: vec![] })
    }

    /// Frames written so far.
    pub fn frames(&self) -> i64 {
        self.episodes.iter().map(|e| e.length).sum()
    }

    /// Appends one episode.
    ///
    /// # Errors
    /// A feature missing or extra, of the wrong dtype, or with a length that disagrees with the
    /// others; an empty episode; an encoder failure. Nothing of a refused episode is written.
    pub fn add_episode(&mut self, ep: &EpisodeData) -> Result<()> {
        let index = self.episodes.len() as i64;
        let bad = |field: &str, msg: String| DatasetError::Field { path: self.partial.join("data"), field: field.to_string(), msg: format!("episode {index}: {msg}") };
        let mut length: Option<usize> = None;
        for f in &self.features {
            // Values given for the feature (bytes, for a camera).
            let total = if f.is_video() {
                ep.frames.get(&f.key).ok_or_else(|| bad(&f.key, "camera frames missing".into()))?.len()
            } else {
                let v = ep.columns.get(&f.key).ok_or_else(|| bad(&f.key, "values missing".into()))?;
                if v.dtype() != f.dtype {
                    return Err(bad(&f.key, format!("values are {}, the feature is {}", v.dtype(), f.dtype)));
                }
                v.len()
            };
            let n = total / f.width();
            if total != n * f.width() || length.is_some_and(|l| l != n) {
                return Err(bad(&f.key, format!("{total} values is not {} frames of {} (shape {:?})", length.unwrap_or(n), f.width(), f.shape)));
            }
            length = Some(n);
        }
        if let Some(k) = ep.columns.keys().chain(ep.frames.keys()).find(|k| !self.features.iter().any(|f| &&f.key == k)) {
            return Err(bad(k, "not a feature of this dataset".into()));
        }
        let len = length.unwrap_or(0);
        if len == 0 {
            return Err(bad("length", "has no frames".into()));
        }
        let task_index = match self.tasks.iter().position(|t| t == &ep.task) {
            Some(i) => i,
            None => {
                self.tasks.push(ep.task.clone());
                self.tasks.len() - 1
            }
        } as i64;
        let from = self.frames();
        let mut stats = Vec::new();
        let mut video_spans = BTreeMap::new();
        for f in &self.features {
            if f.is_video() {
                let frames = &ep.frames[&f.key];
                let Some(writer) = self.videos.get_mut(&f.key) else { continue };
                let start = writer.frames() as f64 / self.fps;
                writer.push(frames)?;
                video_spans.insert(f.key.clone(), (start, start + len as f64 / self.fps));
                let mut h = ImageHistogram::default();
                h.add(frames);
                stats.push((f.key.clone(), FeatureStats::of_image_histogram(&h, len as i64)));
                self.histograms.entry(f.key.clone()).or_default().merge(&h);
            } else {
                let v = &ep.columns[&f.key];
                stats.push((f.key.clone(), FeatureStats::of_rows(&v.clone().into_f64(), f.width())));
                if let Some(acc) = self.columns.get_mut(&f.key) {
                    acc.extend(v.clone());
                }
            }
        }
        let frame_index: Vec<i64> = (0..len as i64).collect();
        let index_values: [(&str, Values); 5] = [
            ("timestamp", Values::F32(frame_index.iter().map(|&i| (i as f64 / self.fps) as f32).collect())),
            ("frame_index", Values::I64(frame_index.clone())),
            ("episode_index", Values::I64(vec![index; len])),
            ("index", Values::I64((from..from + len as i64).collect())),
            ("task_index", Values::I64(vec![task_index; len])),
        ];
        for (k, v) in index_values {
            stats.push((k.to_string(), FeatureStats::of_rows(&v.clone().into_f64(), 1)));
            if let Some(acc) = self.columns.get_mut(k) {
                acc.extend(v);
            }
        }
        self.episodes.push(EpisodeRow { task: ep.task.clone(), length: len as i64, from, video_spans, stats });
        Ok(())
    }

    /// Writes the tables and metadata, closes the videos and moves the dataset into place.
    ///
    /// # Errors
    /// No episodes; a write failure (the partial folder is left for inspection, the root is
    /// untouched).
    pub fn finish(mut self) -> Result<PathBuf> {
        if self.episodes.is_empty() {
            return Err(DatasetError::Format { path: self.root.clone(), msg: "no episodes were added".into() });
        }
        let total = self.frames();
        for (key, w) in std::mem::take(&mut self.videos) {
            let n = w.finish()?;
            if n != total as u64 {
                return Err(DatasetError::Format { path: self.partial.join("videos").join(key), msg: format!("{n} frames encoded for {} in the data", self.episodes.len()) });
            }
        }
        let dir = |p: PathBuf| std::fs::create_dir_all(&p).map_err(|source| DatasetError::Io { path: p.clone(), source }).map(|()| p);
        let data_dir = dir(self.partial.join("data/chunk-000"))?;
        let meta = dir(self.partial.join("meta"))?;
        let ep_dir = dir(meta.join("episodes/chunk-000"))?;

        // data/chunk-000/file-000.parquet
        let mut data_cols = Vec::new();
        let mut hf = serde_json::Map::new();
        let index = index_features();
        let non_video: Vec<&FeatureSpec> = self.features.iter().filter(|f| !f.is_video()).chain(&index).collect();
        for f in &non_video {
            let scalar = f.shape.as_slice() == [1];
            data_cols.push((f.key.clone(), tables::values_array(&self.columns[&f.key], f.width(), scalar)));
            let value = json!({"dtype": f.dtype, "_type": "Value"});
            hf.insert(f.key.clone(), if scalar { value } else { json!({"feature": value, "length": f.width(), "_type": "List"}) });
        }
        let hf_meta = json!({"info": {"features": hf}}).to_string();
        tables::write_parquet(&data_dir.join("file-000.parquet"), data_cols, Some(("huggingface", hf_meta)))?;

        // meta/episodes/chunk-000/file-000.parquet
        let eps = &self.episodes;
        let n = eps.len();
        let ints = |f: &dyn Fn(usize, &EpisodeRow) -> i64| tables::i64_array(eps.iter().enumerate().map(|(i, e)| f(i, e)).collect());
        let mut cols = vec![
            ("episode_index".to_string(), ints(&|i, _| i as i64)),
            ("tasks".into(), tables::string_list_array(&eps.iter().map(|e| vec![e.task.clone()]).collect::<Vec<_>>())),
            ("length".into(), ints(&|_, e| e.length)),
            ("data/chunk_index".into(), tables::i64_array(vec![0; n])),
            ("data/file_index".into(), tables::i64_array(vec![0; n])),
            ("dataset_from_index".into(), ints(&|_, e| e.from)),
            ("dataset_to_index".into(), ints(&|_, e| e.from + e.length)),
        ];
        for key in self.features.iter().filter(|f| f.is_video()).map(|f| &f.key) {
            let span = |e: &EpisodeRow| e.video_spans.get(key).copied().unwrap_or((0.0, 0.0));
            cols.push((format!("videos/{key}/chunk_index"), tables::i64_array(vec![0; n])));
            cols.push((format!("videos/{key}/file_index"), tables::i64_array(vec![0; n])));
            cols.push((format!("videos/{key}/from_timestamp"), tables::f64_array(eps.iter().map(|e| span(e).0).collect())));
            cols.push((format!("videos/{key}/to_timestamp"), tables::f64_array(eps.iter().map(|e| span(e).1).collect())));
        }
        for (fi, (key, _)) in eps[0].stats.iter().enumerate() {
            let named: Vec<Vec<(&str, StatValue)>> = eps.iter().map(|e| e.stats[fi].1.named()).collect();
            for (si, (stat, _)) in named[0].iter().enumerate() {
                let rows: Vec<StatValue> = named.iter().map(|r| r[si].1.clone()).collect();
                let array = tables::stat_array(&rows).map_err(|msg| DatasetError::Field { path: ep_dir.clone(), field: format!("stats/{key}/{stat}"), msg })?;
                cols.push((format!("stats/{key}/{stat}"), array));
            }
        }
        cols.push(("meta/episodes/chunk_index".into(), tables::i64_array(vec![0; n])));
        cols.push(("meta/episodes/file_index".into(), tables::i64_array(vec![0; n])));
        tables::write_parquet(&ep_dir.join("file-000.parquet"), cols, None)?;

        // meta/tasks.parquet: a pandas frame indexed by the task text.
        let pandas = json!({
            "index_columns": ["__index_level_0__"],
            "column_indexes": [{"name": null, "field_name": null, "pandas_type": "unicode", "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
            "columns": [
                {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": null},
                {"name": null, "field_name": "__index_level_0__", "pandas_type": "unicode", "numpy_type": "object", "metadata": null}
            ],
            "attributes": {}, "creator": {"library": "diffpolicy", "version": env!("CARGO_PKG_VERSION")}, "pandas_version": "2.2.3"
        });
        let task_cols = vec![
            ("task_index".to_string(), tables::i64_array((0..self.tasks.len() as i64).collect())),
            ("__index_level_0__".to_string(), tables::large_string_array(&self.tasks)),
        ];
        tables::write_parquet(&meta.join("tasks.parquet"), task_cols, Some(("pandas", pandas.to_string())))?;

        // meta/stats.json: over all frames.
        let mut all_stats = serde_json::Map::new();
        for f in &non_video {
            all_stats.insert(f.key.clone(), FeatureStats::of_rows(&self.columns[&f.key].clone().into_f64(), f.width()).to_json());
        }
        for (key, h) in &self.histograms {
            all_stats.insert(key.clone(), FeatureStats::of_image_histogram(h, total).to_json());
        }
        write_json(&meta.join("stats.json"), &Value::Object(all_stats))?;

        // meta/info.json
        let mut features = serde_json::Map::new();
        for f in self.features.iter().chain(&index) {
            let mut v = json!({"dtype": f.dtype, "shape": f.shape, "names": f.names});
            if f.is_video() {
                v["info"] = json!({
                    "video.height": f.shape[0], "video.width": f.shape[1], "video.codec": "av1", "video.pix_fmt": "yuv420p",
                    "video.is_depth_map": false, "video.fps": self.fps as i64, "video.channels": 3, "has_audio": false
                });
            }
            features.insert(f.key.clone(), v);
        }
        let has_video = self.features.iter().any(FeatureSpec::is_video);
        let info = json!({
            "codebase_version": "v3.0",
            "robot_type": null,
            "total_episodes": n,
            "total_frames": total,
            "total_tasks": self.tasks.len(),
            "chunks_size": 1000,
            "data_files_size_in_mb": 100,
            "video_files_size_in_mb": 200,
            "fps": self.fps as i64,
            "splits": {"train": format!("0:{n}")},
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            "video_path": if has_video { json!("videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4") } else { Value::Null },
            "features": features,
        });
        write_json(&meta.join("info.json"), &info)?;

        if self.root.exists() {
            if !self.overwrite {
                return Err(DatasetError::Format { path: self.root.clone(), msg: "appeared while writing; the new dataset is left in the partial folder".into() });
            }
            std::fs::remove_dir_all(&self.root).map_err(|source| DatasetError::Io { path: self.root.clone(), source })?;
        }
        std::fs::rename(&self.partial, &self.root).map_err(|source| DatasetError::Io { path: self.root.clone(), source })?;
        Ok(self.root)
    }
}

fn empty_like(dtype: &str) -> Values {
    match dtype {
        "float64" => Values::F64(vec![]),
        "int64" => Values::I64(vec![]),
        "bool" => Values::Bool(vec![]),
        _ => Values::F32(vec![]),
    }
}

/// Pretty JSON with 4-space indents, as LeRobot writes its metadata.
fn write_json(path: &Path, value: &Value) -> Result<()> {
    use serde::Serialize;
    let mut out = Vec::new();
    let mut ser = serde_json::Serializer::with_formatter(&mut out, serde_json::ser::PrettyFormatter::with_indent(b"    "));
    value.serialize(&mut ser).map_err(|e| DatasetError::Format { path: path.to_path_buf(), msg: format!("JSON: {e}") })?;
    std::fs::write(path, out).map_err(|source| DatasetError::Io { path: path.to_path_buf(), source })
}
