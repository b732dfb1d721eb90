//! Evaluation on the robomimic tasks with diffusion_policy's robomimic runner's protocol:
//! `episodes` test episodes with reset seeds `seed, seed+1, …` (100000–100049 by default), at most
//! `max_steps` control steps (400 for Lift, Can and Square `ph`, 500 `mh`, 700 Transport),
//! success = `env._check_success()` at any step (an episode ends at its first success, which
//! gives the same score as running it out), absolute OSC control when the policy predicts
//! absolute actions (its 6-D rotations turned back into axis-angle before each step).
//!
//! robosuite runs in Python behind the simulator bridge ([`diffpolicy_robomimic::bridge`]):
//! `task.robomimic.workers` worker processes, each stepping its share of the episodes, with one
//! batched policy call per re-plan across all live episodes. A worker that crashes or hangs
//! stops the evaluation with an error naming the worker, its episodes' seeds and its stderr.
//!
//! A visuomotor policy's cameras (`policy.image.cameras`, robomimic's `<camera>_image` keys) are
//! rendered by the workers at the encoder's image size, upright, as `diffpolicy robomimic demos
//! --images` records them.
//!
//! Beside `eval.json`, every episode's end-effector path per arm goes into `eef_paths.json`
//! (the picture of [`super::eef_paths`]).
use std::path::{Path, PathBuf};

use anyhow::Context;
use serde::{Deserialize, Serialize};

use diffpolicy_robomimic::bridge::{Bridge, BridgeConfig, InitRequest, Observation, Timeouts, WorkerCommand};
use diffpolicy_robomimic::rotation::undo_transform_action;

use super::{eef_paths, EvalOptions, RunInfo};
use crate::atomic::write_json;
use crate::config::RobomimicConfig;
use crate::diffusion::NoiseSource;
use crate::policy::{Policy, RecedingHorizon};
use crate::progress::Progress;

/// robosuite 1.5.2 with mujoco 3.3.7, as `scripts/setup-robomimic.sh` installs it.
pub const VENV_NAME: &str = "venv-robosuite-1.5.2-mujoco-3.3.7";

/// The simulator venv: `DIFFPOLICY_ROBOSUITE_VENV`, else `~/.cache/diffpolicy/<VENV_NAME>`.
pub fn venv() -> anyhow::Result<PathBuf> {
    let v = match std::env::var_os("DIFFPOLICY_ROBOSUITE_VENV") {
        Some(p) => PathBuf::from(p),
        None => {
            let cache = std::env::var_os("DIFFPOLICY_CACHE").map(PathBuf::from).or_else(|| std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cache/diffpolicy")));
            cache.context("neither DIFFPOLICY_ROBOSUITE_VENV nor HOME is set")?.join(VENV_NAME)
        }
    };
    anyhow::ensure!(v.join("bin/python").is_file(), "no robosuite venv at {}: run scripts/setup-robomimic.sh (or ./scripts/setup.sh --robomimic) first", v.display());
    Ok(v)
}

/// The folder holding the worker's Python package (`robomimic_sim`): `DIFFPOLICY_PYTHON_DIR`, else
/// the `python/` folder of the source tree this binary was built from. An error names the folder
/// and the variable when `robomimic_sim/worker.py` is not in it (a binary copied away from its
/// source tree, or a removed clone).
pub fn python_dir() -> anyhow::Result<PathBuf> {
    let (dir, from_env) = match std::env::var_os("DIFFPOLICY_PYTHON_DIR") {
        Some(p) => (PathBuf::from(p), true),
        None => (Path::new(env!("CARGO_MANIFEST_DIR")).join("../../python"), false),
    };
    if !dir.join("robomimic_sim/worker.py").is_file() {
        let why = if from_env { "DIFFPOLICY_PYTHON_DIR points there" } else { "the source tree this binary was built from" };
        anyhow::bail!(
            "the simulator's Python sources (robomimic_sim/worker.py) are not in {} ({why}): set DIFFPOLICY_PYTHON_DIR to the `python/` folder of a diffpolicy checkout",
            dir.display()
        );
    }
    Ok(dir)
}

/// The command that starts one simulator worker: the venv's Python on `robomimic_sim.worker`,
/// single-threaded (the workers are the parallelism).
pub fn worker_command(venv: &Path) -> anyhow::Result<WorkerCommand> {
    Ok(WorkerCommand::robomimic_sim(venv, &python_dir()?).env("OMP_NUM_THREADS", "1").env("NUMBA_NUM_THREADS", "1"))
}

/// One episode's result.
#[derive(Serialize, Deserialize, Clone, Debug)]
pub struct RobomimicEpisode {
    pub seed: u64,
    pub success: bool,
    /// Control steps taken (until the first success, or `max_steps`).
    pub steps: usize,
    pub max_reward: f64,
}

/// The whole evaluation, as written to `eval.json`.
#[derive(Serialize, Deserialize, Clone, Debug)]
pub struct RobomimicReport {
    #[serde(flatten)]
    pub run: RunInfo,
    /// `lift`, `can`, `square` or `transport`.
    pub robomimic_task: String,
    pub abs_action: bool,
    pub max_steps: usize,
    pub workers: usize,
    /// The success rate (diffusion_policy's score: the maximum reward, 1 on success).
    pub mean_score: f64,
    pub success_rate: f64,
    /// Environment steps per second over the whole evaluation (policy time included).
    pub env_steps_per_s: f64,
    pub videos: Vec<String>,
    pub episodes: Vec<RobomimicEpisode>,
}

/// The low-dim observation vector of `keys`, concatenated.
fn obs_vector(obs: &Observation, keys: &[String], seed: u64) -> anyhow::Result<Vec<f32>> {
    let mut v = Vec::new();
    for k in keys {
        let a = obs.get(k).with_context(|| format!("the simulator's observation of seed {seed} has no `{k}` (it has {:?})", obs.keys().collect::<Vec<_>>()))?;
        v.extend(a.to_f64_vec().into_iter().map(|x| x as f32));
    }
    Ok(v)
}

/// Every camera's uint8 (H, W, 3) frame of `cameras`, concatenated in the policy's order.
fn camera_frames(obs: &Observation, cameras: &[String], seed: u64) -> anyhow::Result<Vec<u8>> {
    let mut v = Vec::new();
    for k in cameras {
        let a = obs.get(k).with_context(|| format!("the simulator's observation of seed {seed} has no camera `{k}` (it has {:?})", obs.keys().collect::<Vec<_>>()))?;
        v.extend_from_slice(a.as_u8().with_context(|| format!("the simulator's `{k}` of seed {seed} is {}, not uint8", a.dtype().name()))?);
    }
    Ok(v)
}

/// Runs the protocol on `cfg`'s task; writes `eval.json` and GIFs of the first `videos`
/// episodes (rendered from the task's video camera) into `opts.out_dir`.
pub fn evaluate(policy: &Policy, cfg: &RobomimicConfig, opts: &EvalOptions, noise: &mut dyn NoiseSource) -> anyhow::Result<RobomimicReport> {
    let image = policy.image_config();
    let cameras: Vec<String> = image.map(|i| i.cameras.clone()).unwrap_or_default();
    let t0 = std::time::Instant::now();
    let (n, max_steps) = (opts.episodes, opts.max_steps);
    anyhow::ensure!(n > 0, "eval.episodes must be at least 1");
    let videos = if opts.out_dir.is_some() { opts.videos.min(n) } else { 0 };
    let keys = cfg.keys();
    // Episodes alive at once: all, or waves of `max_live_episodes` on the same workers' slots.
    let live = if cfg.max_live_episodes == 0 { n } else { cfg.max_live_episodes.min(n) };
    let workers = cfg.workers.min(live).max(1);
    let command = worker_command(&venv()?)?;
    let slots_per_worker = live.div_ceil(workers);
    let mut bridge = Bridge::spawn(BridgeConfig { command, workers, slots_per_worker, timeouts: Timeouts::for_slots(slots_per_worker) })?;
    let mut init = InitRequest::new(cfg.task.name(), cfg.abs_action);
    init.video_camera = (videos > 0).then(|| cfg.task.video_camera().to_string());
    init.extra.insert("abs_ref_frame".into(), cfg.abs_frame.clone().into());
    if let Some(image) = image {
        let [c, h, w] = image.encoder.image_shape;
        anyhow::ensure!(c == 3 && h == w, "policy.image.encoder.image_shape {:?}: the simulator renders square RGB frames", image.encoder.image_shape);
        init.image_size = h as usize;
        init.cameras = cameras
            .iter()
            .map(|k| k.strip_suffix("_image").map(str::to_owned).with_context(|| format!("policy.image.cameras: `{k}` is not a robomimic camera key (`<camera>_image`, e.g. agentview_image)")))
            .collect::<anyhow::Result<_>>()?;
    }
    let info = bridge.init(&init)?;
    anyhow::ensure!(info.action_dim == cfg.task.env_action_dim(), "the simulator's {} takes {}-d actions, the task {}", cfg.task, info.action_dim, cfg.task.env_action_dim());

    let seeds: Vec<u64> = (0..n as u64).map(|i| opts.seed + i).collect();
    // One runner over all n episodes (their queues, and the policy-call and smoothness figures);
    // in a wave only its episodes are active, episode i living in bridge slot i − wave start.
    let mut runner = RecedingHorizon::new(n, policy);
    runner.set_execution(policy, opts.execution)?;
    let (mut done, mut success, mut steps, mut max_reward) = (vec![true; n], vec![false; n], vec![0usize; n], vec![0f64; n]);
    // Every episode's end-effector path per arm (the multimodality picture, eef_paths.rs).
    let arms = cfg.task.arms();
    let mut paths: Vec<Vec<eef_paths::Path3>> = vec![vec![Vec::new(); arms]; n];
    let record = |paths: &mut Vec<eef_paths::Path3>, obs: &Observation, seed: u64| -> anyhow::Result<()> {
        for (r, path) in paths.iter_mut().enumerate() {
            let p = obs_vector(obs, &[eef_paths::key(r)], seed)?;
            anyhow::ensure!(p.len() == 3, "the simulator's `{}` of seed {seed} has {} values, not 3", eef_paths::key(r), p.len());
            path.push([p[0], p[1], p[2]]);
        }
        Ok(())
    };
    let mut frames: Vec<Vec<Vec<u8>>> = vec![Vec::new(); videos];
    // Frames of the episodes that have videos (the first `videos`), by episode index.
    let grab = |bridge: &mut Bridge, first: usize, slots: &[usize], frames: &mut Vec<Vec<Vec<u8>>>| -> anyhow::Result<()> {
        let wanted: Vec<usize> = slots.iter().copied().filter(|&s| first + s < videos).collect();
        if !wanted.is_empty() {
            for f in bridge.render(&wanted)?.into_result()? {
                if let Some(px) = f.video.as_u8() {
                    frames[first + f.slot].push(px.to_vec());
                }
            }
        }
        Ok(())
    };
    let pb = Progress::new((max_steps * n.div_ceil(live)) as u64, format!("eval robomimic {} {}", cfg.task, opts.title), "env steps", opts.quiet);
    let mut env_steps = 0usize;
    for first in (0..n).step_by(live) {
        let wave = first..(first + live).min(n);
        let resets = bridge.reset(&wave.clone().map(|i| (i - first, seeds[i])).collect::<Vec<_>>())?.into_result()?;
        for r in &resets {
            let i = first + r.slot;
            done[i] = false;
            record(&mut paths[i], &r.obs, r.seed)?;
            runner.reset(i, &obs_vector(&r.obs, &keys, r.seed)?);
            if image.is_some() {
                runner.reset_images(i, &camera_frames(&r.obs, &cameras, r.seed)?);
            }
        }
        grab(&mut bridge, first, &(0..wave.len()).collect::<Vec<_>>(), &mut frames)?;
        for _ in 0..max_steps {
            let active: Vec<bool> = done.iter().map(|d| !d).collect();
            if !active.iter().any(|&a| a) {
                break;
            }
            let acts = runner.act(policy, &active, opts.num_inference_steps, noise)?;
            let mut to_step: Vec<(usize, Vec<f64>)> = Vec::new();
            for (i, a) in acts.iter().enumerate() {
                if let (true, Some(a)) = (active[i], a) {
                    let a: Vec<f64> = a.iter().map(|&v| f64::from(v)).collect();
                    let a = if cfg.abs_action { undo_transform_action(&a).with_context(|| format!("the policy's action for seed {}", seeds[i]))? } else { a };
                    to_step.push((i - first, a));
                }
            }
            let replies = bridge.step(&to_step.iter().map(|(s, a)| (*s, a.as_slice())).collect::<Vec<_>>())?.into_result()?;
            env_steps += replies.len();
            for r in &replies {
                let i = first + r.slot;
                steps[i] += 1;
                max_reward[i] = max_reward[i].max(r.reward);
                record(&mut paths[i], &r.obs, seeds[i])?;
                if r.success {
                    (success[i], done[i]) = (true, true);
                } else {
                    runner.observe(i, &obs_vector(&r.obs, &keys, seeds[i])?);
                    if image.is_some() {
                        runner.observe_images(i, &camera_frames(&r.obs, &cameras, seeds[i])?);
                    }
                }
            }
            grab(&mut bridge, first, &replies.iter().map(|r| r.slot).collect::<Vec<_>>(), &mut frames)?;
            pb.inc(1);
            pb.set_message(format!("success {}/{n}", success.iter().filter(|&&s| s).count()));
        }
        // Episodes of this wave that ran out of steps end here.
        for d in &mut done[wave] {
            *d = true;
        }
    }
    pb.finish();
    // Every episode's result is in: a worker that fails to exit cleanly is reported, and the
    // evaluation is kept.
    if let Err(e) = bridge.close() {
        tracing::warn!("closing the simulator workers: {e}");
    }
    let wall = t0.elapsed().as_secs_f64();
    let episodes: Vec<RobomimicEpisode> = (0..n).map(|i| RobomimicEpisode { seed: seeds[i], success: success[i], steps: steps[i], max_reward: if success[i] { 1.0 } else { max_reward[i] } }).collect();
    let rate = episodes.iter().filter(|e| e.success).count() as f64 / n as f64;
    let mut report = RobomimicReport {
        run: RunInfo::new("robomimic", policy, opts, &runner, wall)?,
        robomimic_task: cfg.task.name().into(),
        abs_action: cfg.abs_action,
        max_steps,
        workers,
        mean_score: episodes.iter().map(|e| e.max_reward).sum::<f64>() / n as f64,
        success_rate: rate,
        env_steps_per_s: env_steps as f64 / wall.max(1e-9),
        videos: Vec::new(),
        episodes,
    };
    if let Some(dir) = opts.out_dir {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
        for (i, f) in frames.iter().enumerate() {
            if f.is_empty() {
                continue;
            }
            let path = dir.join(format!("episode_seed{}.gif", seeds[i]));
            write_gif(&path, f, init.video_size, 10)?;
            report.videos.push(path.display().to_string());
        }
        let episodes = report.episodes.iter().zip(paths).map(|(e, arms)| eef_paths::EpisodePath { seed: e.seed, success: e.success, arms }).collect();
        write_json(&dir.join(eef_paths::FILE), &eef_paths::EefPaths { task: cfg.task.name().into(), episodes })?;
        write_json(&dir.join("eval.json"), &report)?;
    }
    Ok(report)
}

/// Square RGB frames (every second one, at `fps`) as a looping GIF.
fn write_gif(path: &Path, frames: &[Vec<u8>], size: usize, fps: u32) -> anyhow::Result<()> {
    use image::codecs::gif::{GifEncoder, Repeat};
    let file = std::fs::File::create(path).with_context(|| format!("cannot write {}", path.display()))?;
    let mut enc = GifEncoder::new_with_speed(std::io::BufWriter::new(file), 10);
    enc.set_repeat(Repeat::Infinite)?;
    let delay = image::Delay::from_numer_denom_ms(1000, fps);
    for f in frames.iter().step_by(2) {
        let rgba: Vec<u8> = f.chunks_exact(3).flat_map(|p| [p[0], p[1], p[2], 255]).collect();
        let img = image::RgbaImage::from_raw(size as u32, size as u32, rgba).with_context(|| format!("{}: a frame of {} bytes is not {size}x{size} RGB", path.display(), f.len()))?;
        enc.encode_frame(image::Frame::from_parts(img, 0, 0, delay))?;
    }
    Ok(())
}
