//! Tasks: where a run's demonstrations come from, and how the data is laid out for training.
pub mod lerobot;
pub mod obstacle;
pub mod pusht;
pub mod robomimic;

use crate::config::{RunConfig, TaskName};
use crate::data::EpisodeData;

/// The training data of `cfg.task`: generated demonstrations (`obstacle`), a replay buffer on
/// disk (`pusht_lowdim`, `pusht_image`, `pusht_point_cloud`, `task.dataset`), a LeRobot dataset root (`lerobot`, `task.dataset`) or a robomimic hdf5 file (`robomimic`).
pub fn episodes_for(cfg: &RunConfig) -> anyhow::Result<EpisodeData> {
    let t = &cfg.task;
    match t.name {
        TaskName::Obstacle => Ok(obstacle::demo_episodes(&t.obstacle, t.n_demos, t.demo_seed)),
        TaskName::PushtLowdim => pusht::keypoint_episodes(std::path::Path::new(&t.dataset)),
        TaskName::PushtImage => pusht::image_episodes(std::path::Path::new(&t.dataset)),
        TaskName::PushtPointCloud => pusht::point_cloud_episodes(std::path::Path::new(&t.dataset), &t.point_cloud.clone().unwrap_or_default(), t.demo_seed),
        TaskName::Lerobot => lerobot::episodes(std::path::Path::new(&t.dataset), t.skip_video, cfg.policy.image.as_ref(), t.recompute_stats, t.video_loading),
        TaskName::Robomimic => {
            let r = t.robomimic.as_ref().ok_or_else(|| anyhow::anyhow!("task `robomimic` needs [task.robomimic]"))?;
            robomimic::episodes(std::path::Path::new(&t.dataset), r, cfg.policy.image.as_ref())
        }
    }
}
