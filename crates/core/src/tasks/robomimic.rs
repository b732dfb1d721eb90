//! robomimic training data (`task.name = "robomimic"`): a robomimic hdf5 file (robomimic's
//! released datasets, or the ones `diffpolicy robomimic demos` generates), read in Rust.
//!
//! As diffusion_policy's `RobomimicReplayLowdimDataset`: the observation is the concatenation of
//! `obs/<key>` for the task's low-dim keys (`object`, `robot0_eef_pos`, `robot0_eef_quat`,
//! `robot0_gripper_qpos`, and robot1's for Transport), and the action either robomimic's delta
//! action (`actions`) or, with `abs_action`, the controller's absolute goal (`actions_abs`:
//! position, axis-angle, gripper per arm) with its rotation turned into diffusion_policy's 6-D
//! representation (10-d, 20-d for two arms; [`diffpolicy_robomimic::rotation`]). Demos in
//! robomimic's order; the validation split is the trainer's own (`train.val_ratio`).
//!
//! With `[policy.image]`, each of `policy.image.cameras` (robomimic's key names:
//! `agentview_image`, `robot0_eye_in_hand_image`; Transport `shouldercamera0_image`, ...) is read
//! from `obs/<camera>` as uint8 (N, H, W, 3) frames and must match
//! `policy.image.encoder.image_shape` (3, 84, 84 for robomimic's datasets). The low-dim keys are
//! then the state beside the images (diffusion_policy's image configs use the robot's
//! `robot0_eef_pos`, `robot0_eef_quat`, `robot0_gripper_qpos`, without `object`). Frames are taken
//! as stored: ours are upright, as the simulator bridge returns them; robosuite 1.2's (robomimic's
//! released image datasets) are upside down, so a policy trained on those must be evaluated on
//! frames flipped the same way.
use std::path::Path;

use anyhow::Context;
use diffpolicy_robomimic::rotation::transform_actions;
use diffpolicy_robomimic::{DemoRead, RobomimicFile};

use crate::config::RobomimicConfig;
use crate::data::dataset::{CameraFrames, FrameStore};
use crate::data::EpisodeData;
use crate::policy::image_obs::ImageObsConfig;

/// The action width a policy of `cfg` predicts: 10 per arm absolute, 7 per arm delta.
pub fn action_dim(cfg: &RobomimicConfig) -> usize {
    if cfg.abs_action {
        10 * cfg.task.arms()
    } else {
        cfg.task.env_action_dim()
    }
}

/// Reads `path` as episodes of `cfg`'s layout, with `image`'s cameras when given.
pub fn episodes(path: &Path, cfg: &RobomimicConfig, image: Option<&ImageObsConfig>) -> anyhow::Result<EpisodeData> {
    let file = RobomimicFile::open(path)?;
    let env = &file.env_args().env_name;
    if diffpolicy_robomimic::Task::from_env_name(env) != Some(cfg.task) {
        anyhow::bail!("{}: env_args.env_name is `{env}`, but task.robomimic.task is `{}` ({})", path.display(), cfg.task, cfg.task.env_name());
    }
    let keys = cfg.keys();
    let cameras: &[String] = image.map_or(&[], |i| &i.cameras);
    let want_shape = image.map(|i| i.encoder.image_shape.map(|v| v as usize));
    let read = DemoRead { obs_keys: Some(keys.iter().chain(cameras).cloned().collect()), next_obs: false, states: false };
    let (mut obs, mut action, mut episode_ends) = (Vec::new(), Vec::new(), Vec::new());
    let mut frames: Vec<Vec<u8>> = vec![Vec::new(); cameras.len()];
    let mut obs_dim = 0;
    let da = cfg.task.env_action_dim();
    for name in file.demos() {
        let demo = file.read_demo_with(name, &read)?;
        let n = demo.num_samples;
        let cols: Vec<Vec<f64>> = keys
            .iter()
            .map(|k| demo.obs.get(k).map(|a| a.to_f64_vec()).with_context(|| format!("{}: data/{name}/obs/{k} is missing", path.display())))
            .collect::<anyhow::Result<_>>()?;
        let widths: Vec<usize> = cols.iter().map(|c| c.len() / n.max(1)).collect();
        let width: usize = widths.iter().sum();
        if obs_dim == 0 {
            obs_dim = width;
        }
        anyhow::ensure!(width == obs_dim, "{}: data/{name}: the observation keys {keys:?} are {widths:?} wide, {width} in all, where the first demo's are {obs_dim}", path.display());
        for t in 0..n {
            for (c, w) in cols.iter().zip(&widths) {
                obs.extend(c[t * w..(t + 1) * w].iter().map(|&v| v as f32));
            }
        }
        for (cam, store) in cameras.iter().zip(frames.iter_mut()) {
            let a = demo.obs.get(cam).with_context(|| format!("{}: data/{name}/obs/{cam} is missing (policy.image.cameras; record images with `diffpolicy robomimic demos --images`)", path.display()))?;
            let px = a.as_u8().with_context(|| format!("{}: data/{name}/obs/{cam} is {}, camera frames must be uint8", path.display(), a.dtype().name()))?;
            let hwc = match a.shape() {
                [rows, h, w, c] if *rows == n => [*c, *h, *w],
                other => anyhow::bail!("{}: data/{name}/obs/{cam} has shape {other:?}, expected ({n}, H, W, 3)", path.display()),
            };
            if let Some(want) = want_shape {
                anyhow::ensure!(hwc == want, "{}: data/{name}/obs/{cam} holds {:?} (C, H, W) frames, but policy.image.encoder.image_shape is {want:?}", path.display(), hwc);
            }
            store.extend_from_slice(px);
        }
        let raw = if cfg.abs_action {
            demo.actions_abs.as_ref().with_context(|| format!("{}: data/{name}/actions_abs is missing: absolute actions need the controller's goals (set task.robomimic.abs_action = false for the delta actions)", path.display()))?
        } else {
            &demo.actions
        };
        let raw = raw.to_f64_vec();
        anyhow::ensure!(raw.len() == n * da, "{}: data/{name}: {} action values for {n} steps of a {da}-d action ({})", path.display(), raw.len(), cfg.task);
        let a = if cfg.abs_action { transform_actions(&raw, da).with_context(|| format!("{}: data/{name}", path.display()))? } else { raw };
        action.extend(a.iter().map(|&v| v as f32));
        episode_ends.push(obs.len() / obs_dim.max(1));
    }
    let images = cameras
        .iter()
        .zip(frames)
        .map(|(cam, px)| CameraFrames { name: cam.clone(), shape: want_shape.unwrap_or([3, 84, 84]), frames: FrameStore::Memory(px) })
        .collect();
    let data = EpisodeData { origin: path.display().to_string(), obs, obs_dim, action, action_dim: action_dim(cfg), episode_ends, images, stats: None };
    data.validate().with_context(|| format!("robomimic file {}", path.display()))?;
    Ok(data)
}
