//! Evaluation on Push-T with diffusion_policy's protocol: `episodes` test episodes with reset
//! seeds `seed, seed+1, …` (100000–100049 by default), gym-pusht's reset, at most 300 env steps,
//! per-episode score = the maximum reward reached, success = coverage > 0.95 at any step. All
//! environments are stepped together, with one batched policy call per re-plan.
//!
//! Keypoint Push-T observes the 20-d keypoint vector; image Push-T observes the agent position
//! and the 96×96 frame of the reference's observation renderer (`PushTImageEnv`); point-cloud
//! Push-T (DP3) observes the agent position and the virtual depth camera's point cloud
//! (`opts.point_cloud`), whose FPS seed at env step k of the episode with reset seed s is
//! `1000·s + k`.

use anyhow::Context;
use crate::progress::Progress;
use serde::{Deserialize, Serialize};

use diffpolicy_pusht::{EnvConfig, VecPushT};

use super::{EvalOptions, RunInfo};
use crate::diffusion::NoiseSource;
use crate::atomic::write_json;
use crate::policy::{Policy, RecedingHorizon};

/// One episode's result.
#[derive(Serialize, Deserialize, Clone, Debug)]
pub struct PushTEpisode {
    pub seed: u64,
    pub max_reward: f64,
    pub success: bool,
    pub steps: usize,
}

/// The whole evaluation, as written to `eval.json`.
#[derive(Serialize, Deserialize, Clone, Debug)]
pub struct PushTReport {
    #[serde(flatten)]
    pub run: RunInfo,
    /// Mean over episodes of the per-episode maximum reward.
    pub mean_score: f64,
    pub success_rate: f64,
    pub videos: Vec<String>,
    /// Point-cloud Push-T: the point clouds observed, with the evaluation camera.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub point_cloud: Option<diffpolicy_pusht::point_cloud::PointCloudConfig>,
    pub episodes: Vec<PushTEpisode>,
}

/// Runs the protocol; writes `eval.json` and GIFs of the first `videos` episodes to `out_dir`.
pub fn evaluate(policy: &Policy, opts: &EvalOptions, noise: &mut dyn NoiseSource) -> anyhow::Result<PushTReport> {
    let pixels = policy.is_visuomotor();
    let point_cloud = match (&policy.cfg.point_cloud, &opts.point_cloud) {
        (Some(_), Some(pc)) => Some(pc.clone()),
        (Some(_), None) => anyhow::bail!("a point-cloud policy needs the task's point-cloud settings (task.name = \"pusht_point_cloud\")"),
        (None, _) => None,
    };
    let t0 = std::time::Instant::now();
    let (n, max_steps, videos) = (opts.episodes, opts.max_steps, opts.videos);
    let seeds: Vec<u64> = (0..n as u64).map(|i| opts.seed + i).collect();
    let mut env = VecPushT::new(n, EnvConfig { max_episode_steps: max_steps, ..Default::default() });
    env.reset(&seeds)?;
    let mut runner = RecedingHorizon::new(n, policy);
    runner.set_execution(policy, opts.execution)?;
    let mut renderer = diffpolicy_pusht::render::Renderer::new();
    let keypoint_obs = |env: &VecPushT, i: usize| -> anyhow::Result<Vec<f32>> {
        Ok(match env.env(i) {
            Some(e) if pixels => e.raw_state()[..2].iter().map(|&v| v as f32).collect(),
            Some(e) => match &point_cloud {
                Some(pc) => {
                    let s = e.raw_state();
                    let mut o = vec![s[0] as f32, s[1] as f32];
                    o.extend(diffpolicy_pusht::point_cloud::point_cloud(&s, pc, 1000 * seeds[i] + e.elapsed_steps() as u64)?);
                    o
                }
                None => e.keypoint_obs().iter().map(|&v| v as f32).collect(),
            },
            None => Vec::new(),
        })
    };
    let yaw = opts.image_yaw_deg;
    let mut frame = |env: &VecPushT, i: usize| -> Vec<u8> {
        let f = env.env(i).map(|e| renderer.render_obs_96(&e.raw_state())).unwrap_or_default();
        if yaw == 0.0 || f.is_empty() { f } else { rotate_frame(&f, diffpolicy_pusht::render::OBS_SIZE, yaw) }
    };
    for i in 0..n {
        runner.reset(i, &keypoint_obs(&env, i)?);
        if pixels {
            runner.reset_images(i, &frame(&env, i));
        }
    }
    let mut steps = vec![0usize; n];
    let mut tracks: Vec<(Vec<[f64; 5]>, Vec<[f64; 2]>)> = (0..videos.min(n))
        .map(|i| (vec![env.raw_states()[i]], Vec::new()))
        .collect();
    let pb = Progress::new(max_steps as u64, format!("eval pusht {}", opts.title), "env steps", opts.quiet);
    for _ in 0..max_steps {
        let active: Vec<bool> = env.done().iter().map(|d| !d).collect();
        if !active.iter().any(|&a| a) {
            break;
        }
        let acts = runner.act(policy, &active, opts.num_inference_steps, noise)?;
        let actions: Vec<[f64; 2]> = acts.iter().map(|a| a.as_ref().map(|v| [v[0] as f64, v[1] as f64]).unwrap_or([0.0; 2])).collect();
        env.step(&actions)?;
        let states = if tracks.is_empty() { Vec::new() } else { env.raw_states() };
        for i in 0..n {
            if active[i] {
                steps[i] += 1;
                runner.observe(i, &keypoint_obs(&env, i)?);
                if pixels {
                    runner.observe_images(i, &frame(&env, i));
                }
                if let Some(t) = tracks.get_mut(i) {
                    t.0.push(states[i]);
                    t.1.push(actions[i]);
                }
            }
        }
        pb.inc(1);
        pb.set_message(format!("mean max reward {:.3}", env.max_reward().iter().sum::<f64>() / n as f64));
    }
    pb.finish();
    let episodes: Vec<PushTEpisode> = (0..n)
        .map(|i| PushTEpisode { seed: seeds[i], max_reward: env.max_reward()[i], success: env.success()[i], steps: steps[i] })
        .collect();
    let mut report = PushTReport {
        run: RunInfo::new(if pixels { "pusht_image" } else if point_cloud.is_some() { "pusht_point_cloud" } else { "pusht_lowdim" }, policy, opts, &runner, t0.elapsed().as_secs_f64())?,
        mean_score: episodes.iter().map(|e| e.max_reward).sum::<f64>() / n.max(1) as f64,
        success_rate: episodes.iter().filter(|e| e.success).count() as f64 / n.max(1) as f64,
        videos: Vec::new(),
        point_cloud,
        episodes,
    };
    if let Some(dir) = opts.out_dir {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
        for (i, (states, actions)) in tracks.iter().enumerate() {
            let path = dir.join(format!("episode_seed{}.gif", seeds[i]));
            diffpolicy_pusht::video::write_episode_gif(&path, states, actions, 10.0, 256)?;
            report.videos.push(path.display().to_string());
        }
        write_json(&dir.join("eval.json"), &report)?;
    }
    Ok(report)
}

/// A square HWC RGB frame as seen by a top-down camera turned by `yaw_deg` about the vertical
/// axis through its centre: the image rotated by −yaw, bilinear, with the renderer's white
/// background where the turned camera sees beyond the frame. (A few lines of resampling; no
/// image crate rotates by an arbitrary angle with a chosen fill.)
pub fn rotate_frame(frame: &[u8], size: usize, yaw_deg: f64) -> Vec<u8> {
    let (s, c) = (-yaw_deg.to_radians()).sin_cos();
    let mid = (size as f64 - 1.0) / 2.0;
    let px = |x: i64, y: i64, ch: usize| -> f64 {
        if x < 0 || y < 0 || x >= size as i64 || y >= size as i64 {
            255.0
        } else {
            frame[(y as usize * size + x as usize) * 3 + ch] as f64
        }
    };
    let mut out = vec![255u8; size * size * 3];
    for y in 0..size {
        for x in 0..size {
            // The source pixel that lands at (x, y): rotate back by the inverse map.
            let (dx, dy) = (x as f64 - mid, y as f64 - mid);
            let (sx, sy) = (c * dx + s * dy + mid, -s * dx + c * dy + mid);
            let (x0, y0) = (sx.floor(), sy.floor());
            let (fx, fy) = (sx - x0, sy - y0);
            let (x0, y0) = (x0 as i64, y0 as i64);
            for ch in 0..3 {
                let v = px(x0, y0, ch) * (1.0 - fx) * (1.0 - fy) + px(x0 + 1, y0, ch) * fx * (1.0 - fy) + px(x0, y0 + 1, ch) * (1.0 - fx) * fy + px(x0 + 1, y0 + 1, ch) * fx * fy;
                out[(y * size + x) * 3 + ch] = v.round().clamp(0.0, 255.0) as u8;
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::rotate_frame;

    #[test]
    fn rotating_a_frame_turns_it_about_its_centre() {
        // A 5×5 frame with one dark pixel right of the centre.
        let mut f = vec![255u8; 5 * 5 * 3];
        f[(2 * 5 + 4) * 3] = 0;
        assert_eq!(rotate_frame(&f, 5, 0.0), f);
        // A camera turned by 90° sees the scene turned by −90°: (4, 2) moves to (2, 0) (y down).
        let r = rotate_frame(&f, 5, 90.0);
        assert_eq!(r[(0 * 5 + 2) * 3], 0, "{:?}", r.chunks(3).map(|p| p[0]).collect::<Vec<_>>());
        assert_eq!(r[(2 * 5 + 4) * 3], 255);
        // Four quarter turns give the frame back.
        let back = (0..4).fold(f.clone(), |acc, _| rotate_frame(&acc, 5, 90.0));
        assert_eq!(back, f);
    }
}
