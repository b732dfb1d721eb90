//! Low-dimensional training data from a LeRobot v3.0 dataset (`task.name = "lerobot"`).
//!
//! The observation is every non-video `observation.*` feature of `meta/info.json`, concatenated
//! per frame in the file's order (LeRobot's `observation.state` before
//! `observation.environment_state` when it lists them so); the action is `action`; episodes are
//! `meta/episodes`' frame ranges. Video features are refused unless `task.skip_video` (image
//! policies train from zarr-free LeRobot data once the image pipeline lands); the min-max
//! normalizer is then fitted to the data, which for `min`/`max` gives exactly `meta/stats.json`'s
//! global values (checked in the tests).
use std::path::Path;

use anyhow::Context;
use diffpolicy_lerobot_dataset::{LeRobotDataset, Values};

use crate::data::EpisodeData;

/// Reads the LeRobot dataset at `root` as low-dimensional episodes.
pub fn lowdim_episodes(root: &Path, skip_video: bool) -> anyhow::Result<EpisodeData> {
    let ds = LeRobotDataset::open(root)?;
    let videos: Vec<&str> = ds.info.features.iter().filter(|(_, f)| f.is_video() || f.dtype == "image").map(|(k, _)| k).collect();
    anyhow::ensure!(
        videos.is_empty() || skip_video,
        "{}: the camera features {} cannot be trained on yet (image-conditioned training is not implemented; LeRobot image checkpoints do run with `predict` and `serve`); \
         set task.skip_video = true to train on the low-dimensional features alone",
        root.display(),
        videos.join(", ")
    );
    let obs_keys: Vec<&str> =
        ds.info.features.iter().filter(|(k, f)| k.starts_with("observation.") && !f.is_video() && f.dtype != "image").map(|(k, _)| k).collect();
    anyhow::ensure!(!obs_keys.is_empty(), "{}: no low-dimensional observation.* feature in meta/info.json", root.display());
    let float = |key: &str| -> anyhow::Result<(Vec<f32>, usize)> {
        let col = ds.columns.get(key).with_context(|| format!("{}: feature `{key}` is not in the data", root.display()))?;
        let v = match &col.values {
            Values::F32(v) => v.clone(),
            Values::F64(v) => v.iter().map(|&x| x as f32).collect(),
            Values::I64(v) => v.iter().map(|&x| x as f32).collect(),
            Values::Bool(v) => v.iter().map(|&x| f32::from(u8::from(x))).collect(),
        };
        Ok((v, col.width))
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
    let data = EpisodeData { origin: format!("{} ({})", root.display(), obs_keys.join(" + ")), obs, obs_dim, action, action_dim, episode_ends };
    data.validate().with_context(|| format!("LeRobot dataset {}", root.display()))?;
    Ok(data)
}
