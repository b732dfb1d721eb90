//! Training data from a LeRobot v3.0 dataset (`task.name = "lerobot"`).
//!
//! The observation is every non-video `observation.*` feature of `meta/info.json`, concatenated
//! per frame in the file's order (LeRobot's `observation.state` before
//! `observation.environment_state` when it lists them so); the action is `action`; episodes are
//! `meta/episodes`' frame ranges. The min-max normalizer takes `meta/stats.json`'s min and max
//! (each observation feature's, concatenated like the observation), or with `recompute_stats` is
//! fitted to the frames, which for a dataset whose stats LeRobot computed gives the same values
//! (checked in the tests).
//!
//! Cameras (video features) become the policy's image observations when it has
//! `[policy.image]`: `policy.image.cameras` must name them (the order is the policy's choice,
//! e.g. `["observation.image"]`), and `policy.image.encoder.image_shape` must equal their
//! (3, H, W). Frames are decoded once up front into memory (uint8, N·H·W·3 bytes per camera), or
//! streamed: decoded per batch on all cores through a bounded cache, the next batch prefetched
//! ([`VideoLoading`]; `auto` streams past 4 GiB of frames). A dataset with cameras and a
//! low-dimensional policy is refused unless `task.skip_video`.
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use anyhow::Context;
use diffpolicy_lerobot_dataset::LeRobotDataset;

use crate::config::VideoLoading;
use crate::data::normalizer::{FieldNormalizer, LinearNormalizer};
use crate::data::{CameraFrames, EpisodeData, FrameSource, FrameStore};
use crate::policy::image_obs::ImageObsConfig;

/// `auto` decodes into memory up to this many bytes of frames.
const MEMORY_LIMIT_BYTES: usize = 4 << 30;
/// The decoded-frame cache of a streamed dataset.
const STREAM_CACHE_BYTES: usize = 512 << 20;

/// One camera of a LeRobot dataset, decoded on demand.
struct StreamedCamera {
    ds: Arc<LeRobotDataset>,
    key: String,
    threads: usize,
    /// A prefetch is running (at most one at a time, so a slow decoder never piles them up).
    busy: Arc<AtomicBool>,
}

impl FrameSource for StreamedCamera {
    fn len(&self) -> usize {
        self.ds.len()
    }

    fn read(&self, rows: &[usize]) -> Result<Vec<u8>, String> {
        let rows: Vec<i64> = rows.iter().map(|&r| r as i64).collect();
        self.ds.frames_at(&self.key, &rows, self.threads).map_err(|e| e.to_string())
    }

    fn prefetch(self: Arc<Self>, rows: Vec<usize>) {
        if self.busy.swap(true, Ordering::AcqRel) {
            return;
        }
        std::thread::spawn(move || {
            // Errors surface when the batch itself is read.
            let _ = self.read(&rows);
            self.busy.store(false, Ordering::Release);
        });
    }
}

/// Reads the LeRobot dataset at `root` as episodes: low-dimensional, or with the cameras that
/// `image` names, loaded as `video` says.
pub fn episodes(root: &Path, skip_video: bool, image: Option<&ImageObsConfig>, recompute_stats: bool, video: VideoLoading) -> anyhow::Result<EpisodeData> {
    let mut ds = LeRobotDataset::open(root)?;
    let videos: Vec<String> = ds.info.features.iter().filter(|(_, f)| f.is_video() || f.dtype == "image").map(|(k, _)| k.to_string()).collect();
    anyhow::ensure!(
        videos.is_empty() || skip_video || image.is_some(),
        "{}: the dataset has cameras ({}) but the policy has no [policy.image]: use an image preset (lerobot-image-tiny shows the layout), \
         or set task.skip_video = true to train on the low-dimensional features alone",
        root.display(),
        videos.join(", ")
    );
    let obs_keys: Vec<String> = ds
        .info
        .features
        .iter()
        .filter(|(k, f)| k.starts_with("observation.") && !f.is_video() && f.dtype != "image")
        .map(|(k, _)| k.to_string())
        .collect();
    anyhow::ensure!(!obs_keys.is_empty(), "{}: no low-dimensional observation.* feature in meta/info.json", root.display());
    let float = |key: &str| -> anyhow::Result<(Vec<f32>, usize)> {
        let col = ds.columns.get(key).with_context(|| format!("{}: feature `{key}` is not in the data", root.display()))?;
        Ok((col.values.clone().into_f32(), col.width))
    };
    let n = ds.len();
    let cols = obs_keys.iter().map(|k| float(k)).collect::<anyhow::Result<Vec<_>>>()?;
    let obs_dim: usize = cols.iter().map(|(_, w)| w).sum();
    let mut obs = Vec::with_capacity(n * obs_dim);
    for i in 0..n {
        for (v, w) in &cols {
            obs.extend_from_slice(&v[i * w..(i + 1) * w]);
        }
    }
    let (action, action_dim) = float("action")?;
    let mut episode_ends: Vec<usize> = ds.episodes.iter().map(|e| e.dataset_to_index as usize).collect();
    episode_ends.sort_unstable();
    let mut images = Vec::new();
    let cameras: &[String] = image.filter(|_| !skip_video).map_or(&[], |i| &i.cameras);
    let frame_bytes: usize = cameras.iter().map(|c| ds.video_shape(c).map_or(0, |s| s.iter().product::<usize>())).sum();
    let stream = match video {
        VideoLoading::Memory => false,
        VideoLoading::Stream => true,
        VideoLoading::Auto => frame_bytes * ds.len() > MEMORY_LIMIT_BYTES,
    };
    if stream && frame_bytes > 0 {
        ds.set_frame_cache((STREAM_CACHE_BYTES / frame_bytes).max(256) * cameras.len());
    }
    let ds = Arc::new(ds);
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    if let Some(img) = image.filter(|_| !skip_video) {
        for cam in &img.cameras {
            anyhow::ensure!(
                videos.contains(cam),
                "policy.image.cameras: `{cam}` is not a video feature of {} (it has {})",
                root.display(),
                if videos.is_empty() { "none".to_string() } else { videos.join(", ") }
            );
            let shape = ds.video_shape(cam)?;
            let want = img.encoder.image_shape.map(|v| v as usize);
            anyhow::ensure!(shape == want, "policy.image.encoder.image_shape is {want:?} but {cam} is {shape:?} (C, H, W) in {}", root.display());
            let frames = if stream {
                tracing::info!("streaming {cam} ({} frames, decoded per batch)", ds.len());
                FrameStore::Stream(Arc::new(StreamedCamera { ds: ds.clone(), key: cam.clone(), threads, busy: Arc::default() }))
            } else {
                tracing::info!("decoding every frame of {cam} ({} frames)", ds.len());
                FrameStore::Memory(ds.camera_frames(cam)?)
            };
            images.push(CameraFrames { name: cam.clone(), shape, frames });
        }
    }
    let stats = if recompute_stats { None } else { Some(stats_normalizer(&ds, root, &obs_keys.iter().map(String::as_str).collect::<Vec<_>>())?) };
    let data = EpisodeData { origin: format!("{} ({})", root.display(), obs_keys.join(" + ")), obs, obs_dim, action, action_dim, episode_ends, images, stats };
    data.validate().with_context(|| format!("LeRobot dataset {}", root.display()))?;
    Ok(data)
}

/// The min-max normalizer of `meta/stats.json`: field `obs` from the observation features'
/// stats concatenated in `obs_keys` order, field `action` from `action`'s.
fn stats_normalizer(ds: &LeRobotDataset, root: &Path, obs_keys: &[&str]) -> anyhow::Result<LinearNormalizer> {
    let path = root.join("meta/stats.json");
    let stat = |key: &str, which: &str| -> anyhow::Result<Vec<f32>> {
        let v = ds.stats.get(key).and_then(|s| s.get(which)).and_then(|a| a.as_array()).with_context(|| {
            format!("{}: no `{key}.{which}` (set task.recompute_stats = true to fit the normalizer to the frames)", path.display())
        })?;
        v.iter()
            .flat_map(|x| x.as_array().cloned().unwrap_or_else(|| vec![x.clone()]))
            .map(|x| x.as_f64().map(|f| f as f32).with_context(|| format!("{}: `{key}.{which}` holds {x}, not a number", path.display())))
            .collect()
    };
    let field = |name: &str, keys: &[&str]| -> anyhow::Result<FieldNormalizer> {
        let (mut min, mut max, mut mean, mut std) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for k in keys {
            min.extend(stat(k, "min")?);
            max.extend(stat(k, "max")?);
            mean.extend(stat(k, "mean")?);
            std.extend(stat(k, "std")?);
        }
        anyhow::ensure!(
            [max.len(), mean.len(), std.len()].iter().all(|&l| l == min.len()),
            "{}: the min/max/mean/std of {} have different lengths",
            path.display(),
            keys.join(" + ")
        );
        // The limits normalizer of a two-row table [min; max] has exactly these limits.
        let rows: Vec<f32> = min.iter().chain(&max).copied().collect();
        let mut f = FieldNormalizer::fit_limits(name, &rows, min.len())?;
        (f.input_stats.mean, f.input_stats.std) = (mean, std);
        Ok(f)
    };
    let mut n = LinearNormalizer::new();
    n.insert("obs", field("obs", obs_keys)?);
    n.insert("action", field("action", &["action"])?);
    Ok(n)
}
