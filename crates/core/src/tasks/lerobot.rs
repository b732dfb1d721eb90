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
//! e.g. `["observation.image"]`), every frame is decoded once up front into memory (uint8, N·H·W·3
//! bytes per camera), and `policy.image.encoder.image_shape` must equal their (3, H, W). A
//! dataset with cameras and a low-dimensional policy is refused unless `task.skip_video`.
use std::path::Path;

use anyhow::Context;
use diffpolicy_lerobot_dataset::LeRobotDataset;

use crate::data::normalizer::{FieldNormalizer, LinearNormalizer};
use crate::data::{CameraFrames, EpisodeData};
use crate::policy::image_obs::ImageObsConfig;

/// Reads the LeRobot dataset at `root` as episodes: low-dimensional, or with the cameras that
/// `image` names.
pub fn episodes(root: &Path, skip_video: bool, image: Option<&ImageObsConfig>, recompute_stats: bool) -> anyhow::Result<EpisodeData> {
    let ds = LeRobotDataset::open(root)?;
    let videos: Vec<&str> = ds.info.features.iter().filter(|(_, f)| f.is_video() || f.dtype == "image").map(|(k, _)| k).collect();
    anyhow::ensure!(
        videos.is_empty() || skip_video || image.is_some(),
        "{}: the dataset has cameras ({}) but the policy has no [policy.image]: use an image preset (lerobot-image-tiny shows the layout), \
         or set task.skip_video = true to train on the low-dimensional features alone",
        root.display(),
        videos.join(", ")
    );
    let obs_keys: Vec<&str> =
        ds.info.features.iter().filter(|(k, f)| k.starts_with("observation.") && !f.is_video() && f.dtype != "image").map(|(k, _)| k).collect();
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
    if let Some(img) = image.filter(|_| !skip_video) {
        for cam in &img.cameras {
            anyhow::ensure!(
                videos.contains(&cam.as_str()),
                "policy.image.cameras: `{cam}` is not a video feature of {} (it has {})",
                root.display(),
                if videos.is_empty() { "none".to_string() } else { videos.join(", ") }
            );
            let shape = ds.video_shape(cam)?;
            let want = img.encoder.image_shape.map(|v| v as usize);
            anyhow::ensure!(shape == want, "policy.image.encoder.image_shape is {want:?} but {cam} is {shape:?} (C, H, W) in {}", root.display());
            tracing::info!("decoding every frame of {cam} ({} frames)", ds.len());
            images.push(CameraFrames { name: cam.clone(), shape, data: ds.camera_frames(cam)? });
        }
    }
    let stats = if recompute_stats { None } else { Some(stats_normalizer(&ds, root, &obs_keys)?) };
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
