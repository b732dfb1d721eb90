//! The built-in obstacle task (crate `diffpolicy-obstacle`) as training data.
use diffpolicy_obstacle::{generate_demos, Demo, ObstacleConfig, ACTION_DIM, OBS_DIM};

use crate::data::EpisodeData;

/// Flattens scripted demonstrations into an [`EpisodeData`].
pub fn demos_to_episodes(demos: &[Demo], origin: &str) -> EpisodeData {
    let mut data = EpisodeData {
        origin: origin.to_string(),
        obs: Vec::new(),
        obs_dim: OBS_DIM,
        action: Vec::new(),
        action_dim: ACTION_DIM,
        episode_ends: Vec::with_capacity(demos.len()),
        images: Vec::new(),
        stats: None,
    };
    for d in demos {
        data.obs.extend(d.obs.iter().flatten());
        data.action.extend(d.actions.iter().flatten());
        data.episode_ends.push(data.obs.len() / OBS_DIM);
    }
    data
}

/// Generates `n` seeded demonstrations and returns them as training data.
pub fn demo_episodes(cfg: &ObstacleConfig, n: usize, seed: u64) -> EpisodeData {
    let demos = generate_demos(cfg, n, seed);
    demos_to_episodes(&demos, &format!("obstacle demos (n={n}, seed={seed})"))
}
