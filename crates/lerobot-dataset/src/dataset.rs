//! [`LeRobotDataset`]: a v3.0 or v2.1 dataset's episodes and frames, and the windowed items
//! `lerobot.datasets.lerobot_dataset.LeRobotDataset(root, delta_timestamps)[i]` returns.
//!
//! v2.1 (lerobot < 0.4) differs only in where things are: one data parquet and one video per
//! episode (video time starting at 0), `meta/episodes.jsonl` with each episode's length (its
//! frames are the next `length` global indices, episodes in index order, as LeRobot 2.1's
//! `episode_data_index`), and no `meta/stats.json`: the global stats are aggregated from
//! `meta/episodes_stats.jsonl` as LeRobot's `aggregate_stats` does.
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crate::error::{DatasetError, Result};
use crate::info::Info;
use crate::table::{read_columns, Column, Values};
use crate::window::Window;

/// Where one episode's frames of one camera sit in its (concatenated) video file.
#[derive(Debug, Clone, PartialEq)]
pub struct VideoSpan {
    pub chunk_index: i64,
    pub file_index: i64,
    pub from_timestamp: f64,
    pub to_timestamp: f64,
}

/// One row of `meta/episodes/*/*.parquet`.
#[derive(Debug, Clone, PartialEq)]
pub struct Episode {
    pub episode_index: i64,
    pub length: i64,
    /// Global frame indices `[dataset_from_index, dataset_to_index)`.
    pub dataset_from_index: i64,
    pub dataset_to_index: i64,
    pub data_chunk_index: i64,
    pub data_file_index: i64,
    /// By video feature.
    pub videos: BTreeMap<String, VideoSpan>,
}

/// One windowed feature of an item: `offsets.len()` frames, with LeRobot's edge padding.
#[derive(Debug, Clone, PartialEq)]
pub struct WindowValue {
    /// (T, …feature shape).
    pub shape: Vec<usize>,
    pub values: Values,
    /// `{key}_is_pad`: frame t lies outside the episode (its value repeats the edge frame).
    pub is_pad: Vec<bool>,
}

/// A LeRobot v3.0 dataset: its frames in memory, its videos demuxed on first use and decoded on
/// demand through a bounded frame cache. Safe to share between threads.
#[derive(Debug)]
pub struct LeRobotDataset {
    pub root: PathBuf,
    pub info: Info,
    /// In episode order.
    pub episodes: Vec<Episode>,
    /// Every non-video column of the data files, by name, concatenated in global index order.
    pub columns: BTreeMap<String, Column>,
    /// `meta/stats.json`, as written.
    pub stats: serde_json::Value,
    /// How far a video frame may be from its query timestamp (LeRobot's `tolerance_s`).
    pub tolerance_s: f64,
    /// Demuxed video files, opened on first use.
    videos: std::sync::Mutex<BTreeMap<PathBuf, std::sync::Arc<crate::video::VideoFile>>>,
    /// Decoded frames, bounded ([`Self::set_frame_cache`]).
    frame_cache: crate::video::FrameCache,
}

/// Decoded frames kept by default (about 27 MiB of 96×96 RGB).
pub const DEFAULT_FRAME_CACHE: usize = 1024;

/// Columns every data file has (`timestamp` float32, the others int64), after the features.
pub const INDEX_COLUMNS: [&str; 5] = ["timestamp", "frame_index", "episode_index", "index", "task_index"];

impl LeRobotDataset {
    /// Opens the dataset at `root` (a folder with `meta/info.json`).
    ///
    /// # Errors
    /// Not a v3.0 or v2.x dataset; an unreadable or truncated metadata or data file; a feature of
    /// `info.json` missing from the data; frame counts or indices that disagree.
    pub fn open(root: &Path) -> Result<Self> {
        let info = Info::read(root)?;
        if !info.codebase_version.starts_with("v3") && !info.is_v2() {
            return Err(DatasetError::Unsupported {
                path: root.join("meta/info.json"),
                what: format!("codebase_version {} (this reader reads v3.0 and v2.x datasets)", info.codebase_version),
            });
        }
        let episodes = if info.is_v2() { read_episodes_v2(root, &info)? } else { read_episodes(root, &info)? };
        let mut files: Vec<(i64, i64)> = episodes.iter().map(|e| (e.data_chunk_index, e.data_file_index)).collect();
        files.sort_unstable();
        files.dedup();
        let wanted: Vec<&str> = info.features.iter().filter(|(_, f)| !f.is_video() && f.dtype != "string").map(|(k, _)| k).collect();
        let mut columns: BTreeMap<String, Column> = BTreeMap::new();
        for (chunk, file) in files {
            let path = root.join(info.data_file(chunk, file));
            if !path.is_file() {
                return Err(DatasetError::Format {
                    path,
                    msg: format!("missing: the data file of chunk {chunk}, file {file} (meta/episodes), by meta/info.json's data_path {:?}", info.data_path),
                });
            }
            let present = read_columns(&path, None)?;
            for key in &wanted {
                if !present.contains_key(*key) {
                    return Err(DatasetError::MissingFeature { path: path.clone(), feature: (*key).to_string() });
                }
            }
            for (k, c) in present {
                match columns.get_mut(&k) {
                    Some(acc) => {
                        if acc.width != c.width || !acc.values.extend(c.values) {
                            return Err(DatasetError::Field { path: path.clone(), field: k, msg: "differs in type or width from the previous data file".into() });
                        }
                    }
                    None => {
                        columns.insert(k, c);
                    }
                }
            }
        }
        let stats = match read_stats(root)? {
            serde_json::Value::Null if info.is_v2() => aggregate_episode_stats(root)?,
            s => s,
        };
        let ds = Self {
            root: root.to_path_buf(),
            stats,
            info,
            episodes,
            columns,
            tolerance_s: crate::window::DEFAULT_TOLERANCE_S,
            videos: std::sync::Mutex::new(BTreeMap::new()),
            frame_cache: crate::video::FrameCache::new(DEFAULT_FRAME_CACHE),
        };
        ds.check()?;
        Ok(ds)
    }

    fn check(&self) -> Result<()> {
        let data = self.root.join("data");
        for k in INDEX_COLUMNS {
            if !self.columns.contains_key(k) {
                return Err(DatasetError::MissingFeature { path: data.clone(), feature: k.into() });
            }
        }
        let n = self.len();
        for (k, c) in &self.columns {
            if c.rows() != n {
                return Err(DatasetError::Field { path: data.clone(), field: k.clone(), msg: format!("{} rows, but `index` has {n}", c.rows()) });
            }
            // info.json's shape must describe the values the data files hold, or every window of
            // the feature would be cut wrongly.
            if let Some(f) = self.info.features.get(k).filter(|f| !f.is_video()) {
                let declared: usize = f.shape.iter().product();
                if declared != c.width {
                    return Err(DatasetError::Field {
                        path: self.root.join("meta/info.json"),
                        field: format!("features.{k}.shape"),
                        msg: format!("{:?} ({declared} values per frame), but the data files hold {} per frame", f.shape, c.width),
                    });
                }
            }
        }
        if n != self.info.total_frames {
            return Err(DatasetError::Format {
                path: self.root.join("meta/info.json"),
                msg: format!("total_frames is {} but the data files hold {n} frames", self.info.total_frames),
            });
        }
        let index = self.columns["index"].as_i64().unwrap_or(&[]);
        if let Some(i) = (0..n).find(|&i| index.get(i) != Some(&(i as i64))) {
            return Err(DatasetError::Field { path: data, field: "index".into(), msg: format!("row {i} holds {:?}, not {i}", index.get(i)) });
        }
        Ok(())
    }

    /// Keeps at most `frames` decoded frames (0: decode every time).
    pub fn set_frame_cache(&mut self, frames: usize) {
        self.frame_cache = crate::video::FrameCache::new(frames);
    }

    /// The demuxed video file at `path` (opened once).
    fn video(&self, path: &Path) -> Result<std::sync::Arc<crate::video::VideoFile>> {
        if let Some(v) = self.videos.lock().ok().and_then(|m| m.get(path).cloned()) {
            return Ok(v);
        }
        let v = std::sync::Arc::new(crate::video::VideoFile::open(path)?);
        if let Ok(mut m) = self.videos.lock() {
            m.insert(path.to_path_buf(), v.clone());
        }
        Ok(v)
    }

    /// Number of frames.
    pub fn len(&self) -> usize {
        self.columns.get("index").map_or(0, Column::rows)
    }

    /// Whether the dataset has no frames.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The episode that frame `index` belongs to.
    ///
    /// # Errors
    /// `index` is outside the dataset, or its `episode_index` is not in `meta/episodes`.
    pub fn episode_of(&self, index: i64) -> Result<&Episode> {
        let n = self.len();
        if index < 0 || index as usize >= n {
            return Err(DatasetError::IndexOutOfRange { index, len: n });
        }
        let ep = self.columns["episode_index"].as_i64().map_or(-1, |v| v[index as usize]);
        self.episodes.iter().find(|e| e.episode_index == ep).ok_or_else(|| DatasetError::Field {
            path: self.root.join("meta/episodes"),
            field: "episode_index".into(),
            msg: format!("frame {index} belongs to episode {ep}, which meta/episodes does not list"),
        })
    }

    /// The windowed values of feature `key` around frame `index`, as LeRobot's
    /// `_get_query_indices`: frame `index + offset`, clamped into the episode, padded where it
    /// falls outside.
    ///
    /// # Errors
    /// An index out of range, an unknown feature, a missing or undecodable video, or a video
    /// frame further than `tolerance_s` from its timestamp.
    pub fn window(&self, index: i64, key: &str, window: &Window) -> Result<WindowValue> {
        let ep = self.episode_of(index)?;
        let feature = self.info.features.get(key).ok_or_else(|| DatasetError::Field {
            path: self.root.join("meta/info.json"),
            field: key.into(),
            msg: format!("no such feature (the dataset has {})", self.info.features.iter().map(|(k, _)| k).collect::<Vec<_>>().join(", ")),
        })?;
        let (rows, is_pad) = window.query(index, ep.dataset_from_index, ep.dataset_to_index);
        if feature.is_video() {
            let frames = self.video_frames(ep, key, &rows)?;
            let [c, h, w] = self.video_shape(key)?;
            let mut values = Vec::with_capacity(frames.len() * c * h * w);
            for fr in &frames {
                // HWC uint8 → CHW float in [0, 1].
                for ch in 0..c {
                    values.extend((0..h * w).map(|p| f32::from(fr.rgb[p * 3 + ch]) / 255.0));
                }
            }
            return Ok(WindowValue { shape: vec![frames.len(), c, h, w], values: Values::F32(values), is_pad });
        }
        let col = self.columns.get(key).ok_or_else(|| DatasetError::MissingFeature { path: self.root.join("data"), feature: key.into() })?;
        let w = col.width;
        let values = match &col.values {
            Values::F32(v) => Values::F32(pick_rows(v, &rows, w)),
            Values::F64(v) => Values::F64(pick_rows(v, &rows, w)),
            Values::I64(v) => Values::I64(pick_rows(v, &rows, w)),
            Values::Bool(v) => Values::Bool(pick_rows(v, &rows, w)),
        };
        // (T, …shape); a scalar feature (shape [1]) windows to (T,), as LeRobot stacks scalars.
        let mut shape = vec![rows.len()];
        if !(w == 1 && feature.shape == [1]) {
            shape.extend(&feature.shape);
        }
        Ok(WindowValue { shape, values, is_pad })
    }
}

impl LeRobotDataset {
    /// The window of every feature a policy reads, in info.json's order: `obs` for each
    /// `observation.*` feature (video ones unless `skip_video`), `action` for `action`.
    pub fn feature_windows(&self, obs: &Window, action: &Window, skip_video: bool) -> Vec<(String, Window)> {
        self.info
            .features
            .iter()
            .filter(|(_, f)| !(skip_video && f.is_video()))
            .filter_map(|(k, _)| match k {
                "action" => Some((k.to_string(), action.clone())),
                k if k.starts_with("observation.") => Some((k.to_string(), obs.clone())),
                _ => None,
            })
            .collect()
    }

    /// (C, H, W) of video feature `key`, from info.json's (H, W, C).
    pub fn video_shape(&self, key: &str) -> Result<[usize; 3]> {
        let bad = |msg: String| DatasetError::Field { path: self.root.join("meta/info.json"), field: format!("features.{key}.shape"), msg };
        let feature = self.info.features.get(key).ok_or_else(|| bad("no such feature".into()))?;
        match feature.shape.as_slice() {
            &[h, w, 3] if feature.is_video() => Ok([3, h, w]),
            other => Err(bad(format!("an RGB video feature's shape is (H, W, 3); got {other:?}"))),
        }
    }

    /// The decoded frames of video feature `key` at dataset rows `rows` of episode `ep`, found
    /// as LeRobot's `_query_videos`: the frames' own timestamps, shifted by where the episode
    /// starts in the concatenated file; each checked against info.json's size.
    fn video_frames(&self, ep: &Episode, key: &str, rows: &[i64]) -> Result<Vec<std::sync::Arc<crate::video::RgbFrame>>> {
        let span = ep.videos.get(key);
        let file = span.and_then(|s| self.info.video_file(key, s.chunk_index, s.file_index)).map(|f| self.root.join(f));
        let (Some(f), Some(span)) = (file, span) else {
            return Err(DatasetError::Field {
                path: self.root.join("meta/episodes"),
                field: format!("videos/{key}/chunk_index"),
                msg: format!("missing for episode {}", ep.episode_index),
            });
        };
        if !f.is_file() {
            return Err(DatasetError::Io { path: f, source: std::io::Error::new(std::io::ErrorKind::NotFound, "video file missing") });
        }
        let ts = &self.columns["timestamp"];
        let query: Vec<f64> = rows.iter().map(|&r| span.from_timestamp + ts.row_f64(r as usize)[0]).collect();
        let video = self.video(&f)?;
        let frames = self.frame_cache.frames(&video, &query, self.tolerance_s)?;
        let [_, h, w] = self.video_shape(key)?;
        if let Some(fr) = frames.iter().find(|fr| (fr.height, fr.width) != (h, w)) {
            return Err(DatasetError::Format { path: f, msg: format!("frames are {}x{}, info.json says {h}x{w}", fr.height, fr.width) });
        }
        Ok(frames)
    }

    /// The frames of video feature `key` at global indices `rows` (any order, repeats allowed),
    /// as uint8 (len, H, W, 3), decoded through the frame cache, split over `threads` threads.
    ///
    /// # Errors
    /// An index out of range, or a missing or undecodable video.
    pub fn frames_at(&self, key: &str, rows: &[i64], threads: usize) -> Result<Vec<u8>> {
        let [c, h, w] = self.video_shape(key)?;
        let frame = c * h * w;
        let part = rows.len().div_ceil(threads.max(1)).max(1);
        let decode = |rows: &[i64]| -> Result<Vec<u8>> {
            let mut out = Vec::with_capacity(rows.len() * frame);
            // Runs of rows from one episode are decoded together.
            let mut i = 0;
            while i < rows.len() {
                let ep = self.episode_of(rows[i])?;
                let mut j = i + 1;
                while j < rows.len() && (ep.dataset_from_index..ep.dataset_to_index).contains(&rows[j]) {
                    j += 1;
                }
                for fr in self.video_frames(ep, key, &rows[i..j])? {
                    out.extend_from_slice(&fr.rgb);
                }
                i = j;
            }
            Ok(out)
        };
        if threads <= 1 || rows.len() <= part {
            return decode(rows);
        }
        let parts: Vec<Result<Vec<u8>>> = std::thread::scope(|s| {
            let handles: Vec<_> = rows.chunks(part).map(|r| s.spawn(move || decode(r))).collect();
            handles.into_iter().map(|h| h.join().unwrap_or_else(|_| Err(DatasetError::WorkerStopped { worker: 0, batch: 0 }))).collect()
        });
        let mut out = Vec::with_capacity(rows.len() * frame);
        for p in parts {
            out.extend(p?);
        }
        Ok(out)
    }

    /// Every frame of video feature `key`, in dataset order, as uint8 (N, H, W, 3): what an
    /// image policy trains on when the dataset fits in memory (N·H·W·3 bytes).
    pub fn camera_frames(&self, key: &str) -> Result<Vec<u8>> {
        let [c, h, w] = self.video_shape(key)?;
        let mut out = Vec::with_capacity(self.len() * c * h * w);
        let mut episodes: Vec<&Episode> = self.episodes.iter().collect();
        episodes.sort_by_key(|e| e.dataset_from_index);
        for ep in episodes {
            // In slices, so that a long episode never needs more than the cache holds at once.
            let rows: Vec<i64> = (ep.dataset_from_index..ep.dataset_to_index).collect();
            for part in rows.chunks(256) {
                for fr in self.video_frames(ep, key, part)? {
                    out.extend_from_slice(&fr.rgb);
                }
            }
        }
        Ok(out)
    }
}

/// Rows `rows` (of `w` values each) of `v`.
fn pick_rows<T: Copy>(v: &[T], rows: &[i64], w: usize) -> Vec<T> {
    rows.iter().flat_map(|&r| v[r as usize * w..(r as usize + 1) * w].iter().copied()).collect()
}

/// `meta/stats.json` (absent: `null`).
fn read_stats(root: &Path) -> Result<serde_json::Value> {
    let path = root.join("meta").join("stats.json");
    if !path.is_file() {
        return Ok(serde_json::Value::Null);
    }
    let text = std::fs::read_to_string(&path).map_err(|source| DatasetError::Io { path: path.clone(), source })?;
    serde_json::from_str(&text).map_err(|e| DatasetError::Format { path, msg: format!("not valid JSON: {e}") })
}

/// The lines of a JSON-lines file, parsed, each error naming the file and line.
fn read_jsonl(path: &Path) -> Result<Vec<serde_json::Value>> {
    let text = std::fs::read_to_string(path).map_err(|source| DatasetError::Io { path: path.to_path_buf(), source })?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| serde_json::from_str(l).map_err(|e| DatasetError::Format { path: path.to_path_buf(), msg: format!("line {}: not JSON: {e}", i + 1) }))
        .collect()
}

/// v2.x: `meta/episodes.jsonl` (`episode_index`, `length`), the episodes laid back to back in
/// index order; episode e's data and videos are file e of chunk e / `chunks_size`.
fn read_episodes_v2(root: &Path, info: &Info) -> Result<Vec<Episode>> {
    let path = root.join("meta").join("episodes.jsonl");
    let chunks = info.chunks_size.unwrap_or(1000).max(1) as i64;
    let videos: Vec<&str> = info.features.iter().filter(|(_, f)| f.is_video()).map(|(k, _)| k).collect();
    let mut rows = Vec::new();
    for (line, v) in read_jsonl(&path)?.into_iter().enumerate() {
        let int = |name: &str| {
            v[name].as_i64().filter(|&x| x >= 0).ok_or_else(|| DatasetError::Field { path: path.clone(), field: name.into(), msg: format!("line {}: missing, or not a non-negative integer", line + 1) })
        };
        rows.push((int("episode_index")?, int("length")?));
    }
    rows.sort_unstable();
    if let Some(w) = rows.windows(2).find(|w| w[0].0 == w[1].0) {
        return Err(DatasetError::Field { path, field: "episode_index".into(), msg: format!("episode {} is listed twice", w[0].0) });
    }
    let mut from = 0;
    let mut episodes = Vec::with_capacity(rows.len());
    for (index, length) in rows {
        let spans = videos
            .iter()
            .map(|k| (k.to_string(), VideoSpan { chunk_index: index / chunks, file_index: index, from_timestamp: 0.0, to_timestamp: length as f64 / info.fps }))
            .collect();
        episodes.push(Episode {
            episode_index: index,
            length,
            dataset_from_index: from,
            dataset_to_index: from + length,
            data_chunk_index: index / chunks,
            data_file_index: index,
            videos: spans,
        });
        from += length;
    }
    if episodes.len() != info.total_episodes {
        return Err(DatasetError::Format {
            path: root.join("meta/info.json"),
            msg: format!("total_episodes is {} but meta/episodes.jsonl lists {}", info.total_episodes, episodes.len()),
        });
    }
    Ok(episodes)
}

/// v2.1's global stats: LeRobot's `aggregate_stats` over `meta/episodes_stats.jsonl` (min of
/// mins, max of maxes, count-weighted mean, and the pooled std
/// √(Σ nᵢ(σᵢ² + (μᵢ − μ)²) / Σ nᵢ)), element by element of nested arrays. `null` without the file.
fn aggregate_episode_stats(root: &Path) -> Result<serde_json::Value> {
    use serde_json::Value;
    let path = root.join("meta").join("episodes_stats.jsonl");
    if !path.is_file() {
        return Ok(Value::Null);
    }
    let lines = read_jsonl(&path)?;
    let mut features: Vec<String> = Vec::new();
    for l in &lines {
        for k in l["stats"].as_object().into_iter().flat_map(|m| m.keys()) {
            if !features.contains(k) {
                features.push(k.clone());
            }
        }
    }
    let mut out = serde_json::Map::new();
    for key in features {
        let eps: Vec<&Value> = lines.iter().map(|l| &l["stats"][&key]).filter(|v| v.is_object()).collect();
        let bad = |stat: &str| DatasetError::Field { path: path.clone(), field: format!("stats.{key}.{stat}"), msg: "missing, not numeric, or of unequal shapes across episodes".into() };
        let count: Vec<f64> = eps.iter().map(|e| e["count"][0].as_f64().unwrap_or(0.0)).collect();
        let total: f64 = count.iter().sum();
        if total <= 0.0 {
            return Err(bad("count"));
        }
        // Each statistic as (episode, leaf) numbers, with the first episode's nesting as template.
        let flat = |stat: &str| -> Result<(Vec<Vec<f64>>, &Value)> {
            let rows: Vec<Vec<f64>> = eps.iter().map(|e| leaves(&e[stat])).collect::<Option<_>>().ok_or_else(|| bad(stat))?;
            let width = rows.first().map_or(0, Vec::len);
            if width == 0 || rows.iter().any(|r| r.len() != width) {
                return Err(bad(stat));
            }
            Ok((rows, &eps[0][stat]))
        };
        let (mins, template) = flat("min")?;
        let (maxs, _) = flat("max")?;
        let (means, _) = flat("mean")?;
        let (stds, _) = flat("std")?;
        let width = mins[0].len();
        if [&maxs, &means, &stds].iter().any(|r| r[0].len() != width) {
            return Err(bad("mean"));
        }
        let per_leaf = |f: &dyn Fn(usize) -> f64| rebuild(template, &mut (0..width).map(f));
        let mu = |j: usize| means.iter().zip(&count).map(|(m, n)| m[j] * n).sum::<f64>() / total;
        let sd = |j: usize| {
            let m = mu(j);
            (means.iter().zip(&stds).zip(&count).map(|((a, s), n)| n * (s[j] * s[j] + (a[j] - m) * (a[j] - m))).sum::<f64>() / total).sqrt()
        };
        let stats = serde_json::json!({
            "min": per_leaf(&|j| mins.iter().map(|r| r[j]).fold(f64::INFINITY, f64::min)),
            "max": per_leaf(&|j| maxs.iter().map(|r| r[j]).fold(f64::NEG_INFINITY, f64::max)),
            "mean": per_leaf(&mu),
            "std": per_leaf(&sd),
            "count": [total as i64],
        });
        out.insert(key.clone(), stats);
    }
    Ok(Value::Object(out))
}

/// The numbers of nested arrays, depth first (`None` if a leaf is not a number).
fn leaves(v: &serde_json::Value) -> Option<Vec<f64>> {
    match v {
        serde_json::Value::Array(a) => a.iter().map(leaves).collect::<Option<Vec<_>>>().map(|v| v.concat()),
        x => x.as_f64().map(|f| vec![f]),
    }
}

/// `template`'s nesting with its numbers replaced, depth first, by `values`.
fn rebuild(template: &serde_json::Value, values: &mut dyn Iterator<Item = f64>) -> serde_json::Value {
    match template {
        serde_json::Value::Array(a) => serde_json::Value::Array(a.iter().map(|t| rebuild(t, values)).collect()),
        _ => values.next().and_then(serde_json::Number::from_f64).map_or(serde_json::Value::Null, serde_json::Value::Number),
    }
}

/// Every row of `meta/episodes/chunk-*/file-*.parquet`, in episode order.
fn read_episodes(root: &Path, info: &Info) -> Result<Vec<Episode>> {
    let dir = root.join("meta").join("episodes");
    let mut files = Vec::new();
    let read_dir = |d: &Path| std::fs::read_dir(d).map_err(|source| DatasetError::Io { path: d.to_path_buf(), source });
    for chunk in read_dir(&dir)? {
        let chunk = chunk.map_err(|source| DatasetError::Io { path: dir.clone(), source })?.path();
        if chunk.is_dir() {
            for f in read_dir(&chunk)? {
                let f = f.map_err(|source| DatasetError::Io { path: chunk.clone(), source })?.path();
                if f.extension().is_some_and(|e| e == "parquet") {
                    files.push(f);
                }
            }
        }
    }
    files.sort();
    if files.is_empty() {
        return Err(DatasetError::Format { path: dir, msg: "no episode metadata files (chunk-*/file-*.parquet)".into() });
    }
    let videos: Vec<&str> = info.features.iter().filter(|(_, f)| f.is_video()).map(|(k, _)| k).collect();
    let mut episodes = Vec::new();
    for path in files {
        let cols = read_columns(&path, None)?;
        let int = |name: &str| -> Result<&[i64]> {
            cols.get(name).and_then(Column::as_i64).ok_or_else(|| DatasetError::Field { path: path.clone(), field: name.into(), msg: "missing, or not an integer column".into() })
        };
        let float = |name: &str| -> Result<Vec<f64>> {
            let c = cols.get(name).ok_or_else(|| DatasetError::Field { path: path.clone(), field: name.into(), msg: "missing".into() })?;
            Ok((0..c.rows()).map(|i| c.row_f64(i)[0]).collect())
        };
        let (idx, len, from, to) = (int("episode_index")?, int("length")?, int("dataset_from_index")?, int("dataset_to_index")?);
        let (chunk, file) = (int("data/chunk_index")?, int("data/file_index")?);
        let mut spans = BTreeMap::new();
        for key in &videos {
            let c = int(&format!("videos/{key}/chunk_index"))?;
            let f = int(&format!("videos/{key}/file_index"))?;
            let a = float(&format!("videos/{key}/from_timestamp"))?;
            let b = float(&format!("videos/{key}/to_timestamp"))?;
            spans.insert(*key, (c.to_vec(), f.to_vec(), a, b));
        }
        for r in 0..idx.len() {
            if to[r] - from[r] != len[r] {
                return Err(DatasetError::Field {
                    path: path.clone(),
                    field: "length".into(),
                    msg: format!("episode {}: length {} but [{}, {}) spans {}", idx[r], len[r], from[r], to[r], to[r] - from[r]),
                });
            }
            let videos = spans
                .iter()
                .map(|(k, (c, f, a, b))| (k.to_string(), VideoSpan { chunk_index: c[r], file_index: f[r], from_timestamp: a[r], to_timestamp: b[r] }))
                .collect();
            episodes.push(Episode {
                episode_index: idx[r],
                length: len[r],
                dataset_from_index: from[r],
                dataset_to_index: to[r],
                data_chunk_index: chunk[r],
                data_file_index: file[r],
                videos,
            });
        }
    }
    episodes.sort_by_key(|e| e.episode_index);
    if episodes.len() != info.total_episodes {
        return Err(DatasetError::Format {
            path: root.join("meta/info.json"),
            msg: format!("total_episodes is {} but meta/episodes lists {}", info.total_episodes, episodes.len()),
        });
    }
    Ok(episodes)
}
