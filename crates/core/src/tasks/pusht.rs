//! Push-T training data from a diffusion_policy zarr replay buffer.
//!
//! Keypoint Push-T (`pusht_lowdim`): the observation is diffusion_policy's 20-d keypoint vector,
//! the 9 block keypoints (`data/keypoint`, flattened x0, y0, …, x8, y8) followed by the agent
//! position (`data/state[:, :2]`), exactly as `PushTLowdimDataset` builds it.
//!
//! Image Push-T (`pusht_image`): the observation is the agent position (`data/state[:, :2]`,
//! diffusion_policy's `agent_pos`) and the 96×96 RGB camera frame (`data/img`, uint8 HWC), as
//! `PushTImageDataset`.
//!
//! Point-cloud Push-T (`pusht_point_cloud`, DP3): the observation is the agent position and a
//! point cloud of the scene seen by a virtual depth camera (`diffpolicy_pusht::point_cloud`),
//! from the buffer's `data/point_cloud` or rendered from `data/state`.
//!
//! The action is `data/action` (absolute target positions) in both.
use std::path::Path;

use anyhow::Context;
use diffpolicy_pusht::point_cloud::{point_cloud, PointCloudConfig};
use diffpolicy_replay_buffer::ReplayBuffer;

use crate::data::{CameraFrames, EpisodeData, FrameStore};
use crate::policy::point_cloud_obs::point_cloud_dataset_normalizer;

/// Observation width of the keypoint observation.
pub const KEYPOINT_OBS_DIM: usize = 20;

/// Reads `path` (a zarr replay buffer with `data/{keypoint,state,action}`) as keypoint episodes.
pub fn keypoint_episodes(path: &Path) -> anyhow::Result<EpisodeData> {
    let rb = ReplayBuffer::open(path)?;
    let keypoint: Vec<f32> = rb.read("keypoint")?;
    let state: Vec<f32> = rb.read("state")?;
    let action: Vec<f32> = rb.read("action")?;
    let n = rb.n_steps();
    anyhow::ensure!(
        keypoint.len() == n * 18 && state.len() == n * 5 && action.len() == n * 2,
        "{}: expected data/keypoint (N, 9, 2), data/state (N, 5) and data/action (N, 2) for N = {n}",
        path.display()
    );
    let mut obs = Vec::with_capacity(n * KEYPOINT_OBS_DIM);
    for i in 0..n {
        obs.extend_from_slice(&keypoint[i * 18..(i + 1) * 18]);
        obs.extend_from_slice(&state[i * 5..i * 5 + 2]);
    }
    let data = EpisodeData {
        origin: path.display().to_string(),
        obs,
        obs_dim: KEYPOINT_OBS_DIM,
        action,
        action_dim: 2,
        episode_ends: rb.episode_ends().iter().map(|&e| e as usize).collect(),
        images: Vec::new(),
        stats: None,
    };
    data.validate().with_context(|| format!("replay buffer {}", path.display()))?;
    Ok(data)
}

/// Side of the camera frames of image Push-T.
pub const IMAGE_SIZE: usize = 96;

/// Reads `path` (a zarr replay buffer with `data/{img,state,action}`) as image episodes: the
/// agent position as the state, `data/img` as camera `image`.
pub fn image_episodes(path: &Path) -> anyhow::Result<EpisodeData> {
    let rb = ReplayBuffer::open(path)?;
    let state: Vec<f32> = rb.read("state")?;
    let action: Vec<f32> = rb.read("action")?;
    let img: Vec<u8> = rb.read("img").with_context(|| format!("{}: image Push-T needs data/img (N, 96, 96, 3) uint8", path.display()))?;
    let n = rb.n_steps();
    let frame = IMAGE_SIZE * IMAGE_SIZE * 3;
    anyhow::ensure!(
        img.len() == n * frame && state.len() == n * 5 && action.len() == n * 2,
        "{}: expected data/img (N, 96, 96, 3), data/state (N, 5) and data/action (N, 2) for N = {n}",
        path.display()
    );
    let obs = (0..n).flat_map(|i| [state[i * 5], state[i * 5 + 1]]).collect();
    let data = EpisodeData {
        origin: path.display().to_string(),
        obs,
        obs_dim: 2,
        action,
        action_dim: 2,
        episode_ends: rb.episode_ends().iter().map(|&e| e as usize).collect(),
        images: vec![CameraFrames { name: "image".into(), shape: [3, IMAGE_SIZE, IMAGE_SIZE], frames: FrameStore::Memory(img) }],
        stats: None,
    };
    data.validate().with_context(|| format!("replay buffer {}", path.display()))?;
    Ok(data)
}

/// Reads `path` (a zarr replay buffer with `data/{state,action}`) as point-cloud episodes (DP3):
/// per step `[agent position ‖ point cloud]`, the points (`num_points` × 3 or 6, point-major)
/// taken from `data/point_cloud` when the buffer has one (DP3's layout, e.g. written by
/// `diffpolicy pusht attach-point-clouds`), otherwise rendered from `data/state` by the virtual
/// depth camera of `pc` (frame i with FPS seed `seed + i`, as attaching does). The normalizer is
/// DP3's: per state dimension and per point channel.
pub fn point_cloud_episodes(path: &Path, pc: &PointCloudConfig, seed: u64) -> anyhow::Result<EpisodeData> {
    let rb = ReplayBuffer::open(path)?;
    let state: Vec<f32> = rb.read("state")?;
    let action: Vec<f32> = rb.read("action")?;
    let n = rb.n_steps();
    anyhow::ensure!(
        state.len() == n * 5 && action.len() == n * 2,
        "{}: expected data/state (N, 5) and data/action (N, 2) for N = {n}",
        path.display()
    );
    let per_frame = pc.num_points * pc.channels();
    let points: Vec<f32> = if rb.data_keys().contains(&"data/point_cloud") {
        let p: Vec<f32> = rb.read("point_cloud")?;
        anyhow::ensure!(
            p.len() == n * per_frame,
            "{}: data/point_cloud holds {} values, expected (N = {n}, {}, {}) as task.point_cloud says",
            path.display(),
            p.len(),
            pc.num_points,
            pc.channels()
        );
        p
    } else {
        let pb = crate::progress::Progress::new(n as u64, "render point clouds", "frames", false);
        let mut out = Vec::with_capacity(n * per_frame);
        for i in 0..n {
            let s: [f64; 5] = std::array::from_fn(|k| state[i * 5 + k] as f64);
            out.extend(point_cloud(&s, pc, seed + i as u64).with_context(|| format!("{}: rendering the point cloud of frame {i}", path.display()))?);
            pb.inc(1);
        }
        pb.finish();
        out
    };
    let mut obs = Vec::with_capacity(n * (2 + per_frame));
    for i in 0..n {
        obs.extend_from_slice(&state[i * 5..i * 5 + 2]);
        obs.extend_from_slice(&points[i * per_frame..(i + 1) * per_frame]);
    }
    let stats = point_cloud_dataset_normalizer(&obs, 2, pc.num_points, pc.channels(), &action, 2)?;
    let data = EpisodeData {
        origin: path.display().to_string(),
        obs,
        obs_dim: 2 + per_frame,
        action,
        action_dim: 2,
        episode_ends: rb.episode_ends().iter().map(|&e| e as usize).collect(),
        images: Vec::new(),
        stats: Some(stats),
    };
    data.validate().with_context(|| format!("replay buffer {}", path.display()))?;
    Ok(data)
}
