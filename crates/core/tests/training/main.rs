//! Training, resuming, evaluating and exporting whole (small) runs, linked into one test binary.
//! Every test here that draws from libtorch's global generator holds `diffpolicy::torch_rng_lock`
//! (training and seeded prediction take it themselves), so tests running on parallel threads keep
//! their seeded streams.
#[path = "../common/mod.rs"]
mod common;
mod baselines;
mod checkpoints_v1;
mod lerobot_dataset_train;
mod lerobot_export;
mod obstacle_multimodal;
mod predict_own;
mod pusht_image;
mod pusht_lowdim;
mod pusht_point_cloud;
mod train_resume;
