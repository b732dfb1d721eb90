//! `diffpolicy pusht`: the Push-T environment's tools (replay, expert, demos, renders, point clouds).
use super::*;

pub(crate) fn pusht(command: PushtCommand) -> anyhow::Result<()> {
    use diffpolicy_pusht as pt;
    match command {
        PushtCommand::Diff { recordings, tolerance, out } => {
            let mut files = Vec::new();
            for r in &recordings {
                if r.is_dir() {
                    let mut found: Vec<PathBuf> = std::fs::read_dir(r)
                        .with_context(|| format!("cannot read {}", r.display()))?
                        .filter_map(|e| e.ok().map(|e| e.path()))
                        .filter(|p| p.extension().is_some_and(|x| x == "safetensors"))
                        .collect();
                    found.sort();
                    anyhow::ensure!(!found.is_empty(), "{}: no .safetensors recordings", r.display());
                    files.extend(found);
                } else {
                    files.push(r.clone());
                }
            }
            let pb = Progress::new(0, "compare with gym-pusht", "episodes", false);
            let report = pt::differential::compare_files(&files, tolerance, |n| pb.set_position(n as u64))?;
            pb.finish();
            write_json(&out, &report)?;
            println!(
                "{} episodes, {} steps: {} ({:.1}%) within {tolerance:e} px at every substep; worst deviation {:.3e} px, worst final {:.3e} px",
                report.episodes,
                report.steps,
                report.exact_episodes,
                100.0 * report.exact_episodes as f64 / report.episodes.max(1) as f64,
                report.worst_deviation_px,
                report.worst_final_deviation_px
            );
            let share = |n: usize| 100.0 * n as f64 / report.substeps.max(1) as f64;
            println!(
                "  {} substeps: {:.1}% with a contact in the reference, {:.2}% with two or more contact pairs",
                report.substeps,
                share(report.contact_substeps),
                share(report.multi_contact_substeps)
            );
            for (class, n) in &report.classes {
                println!("  {n:5}  {class}");
            }
            println!("wrote {}", out.display());
        }
        PushtCommand::Replay { input, output, episode } => {
            let summary = if input.is_dir() {
                pt::replay_zarr(&input, episode, &output)?
            } else {
                anyhow::ensure!(episode.is_none(), "--episode applies to a zarr replay buffer; {} is a file", input.display());
                pt::replay_safetensors(&input, &output)?
            };
            let successes = summary.first_success.iter().filter(|s| s.is_some()).count();
            println!(
                "replayed {} episodes ({} steps); {} reach coverage > 0.95; wrote {}",
                summary.episodes.len(),
                summary.steps,
                successes,
                output.display()
            );
        }
        PushtCommand::AttachPointClouds { input, output, overrides, seed } => {
            let cfg = point_cloud_config(&overrides)?;
            let pb = Progress::new(0, "attach point clouds", "frames", false);
            let summary = pt::point_cloud::attach_point_clouds(&input, &output, &cfg, seed, |done, total| {
                pb.set_length(total as u64);
                pb.set_position(done as u64);
            })?;
            pb.finish();
            println!(
                "{} episodes, {} frames: data/point_cloud ({}, {}, {}) beside {}; {}–{} points survived the crop per frame (mean {:.0}); {:.1} s; wrote {}",
                summary.n_episodes,
                summary.n_steps,
                summary.n_steps,
                summary.num_points,
                summary.channels,
                summary.copied_keys.join(", "),
                summary.cropped_min,
                summary.cropped_max,
                summary.cropped_mean,
                summary.wall_s,
                output.display()
            );
        }
        PushtCommand::PointCloud { input, frame, yaws, overrides, output } => {
            let cfg = point_cloud_config(&overrides)?;
            let rb = diffpolicy_replay_buffer::ReplayBuffer::open(&input)?;
            anyhow::ensure!(frame < rb.n_steps(), "--frame {frame}: {} has {} frames", input.display(), rb.n_steps());
            let s: Vec<f32> = rb.read_rows("state", frame..frame + 1)?;
            anyhow::ensure!(s.len() == 5, "{}: data/state rows have {} values, expected 5", input.display(), s.len());
            let state: [f64; 5] = std::array::from_fn(|k| s[k] as f64);
            let views: Vec<(String, pt::point_cloud::PointCloudConfig)> = yaws
                .iter()
                .map(|&y| {
                    let mut c = cfg.clone();
                    c.camera.yaw_deg = y;
                    (format!("{} points, camera yaw {y}°, elevation {}°", c.num_points, c.camera.elevation_deg), c)
                })
                .collect();
            diffpolicy::eval::point_cloud_plot::point_cloud_views(&output, &state, &views, frame as u64)?;
            println!("wrote {} ({} views of frame {frame})", output.display(), views.len());
        }
        PushtCommand::Video { input, episode, output, resimulate, size } => {
            let (mut states, actions) = pt::demos::read_episode(&input, episode)?;
            if resimulate {
                let first = *states.first().context("empty episode")?;
                states = pt::replay_actions(first, &actions).0;
            }
            pt::video::write_episode_gif(&output, &states, &actions, 10.0, size)?;
            println!("wrote {} ({} frames)", output.display(), states.len());
        }
        PushtCommand::Expert { episodes, start_seed, expert_seed, max_steps, videos, out } => {
            std::fs::create_dir_all(&out).with_context(|| format!("cannot create {}", out.display()))?;
            let mut env = pt::PushTEnv::new(pt::EnvConfig { max_episode_steps: max_steps, ..Default::default() });
            let mut expert = pt::PushTExpert::new(expert_seed);
            let pb = Progress::new(episodes as u64, "expert", "episodes", false);
            let mut rows = Vec::with_capacity(episodes);
            for (k, seed) in (start_seed..start_seed + episodes as u64).enumerate() {
                let ep = pt::expert::record_episode(&mut env, &mut expert, seed, max_steps);
                if k < videos {
                    pt::video::write_episode_gif(&out.join(format!("episode_seed{seed}.gif")), &ep.states, &ep.actions, 10.0, 256)?;
                }
                rows.push(serde_json::json!({"seed": seed, "success": ep.success, "steps": ep.actions.len(), "max_reward": ep.max_reward()}));
                pb.inc(1);
            }
            pb.finish();
            let n_ok = rows.iter().filter(|r| r["success"] == true).count();
            let mean: f64 = rows.iter().filter_map(|r| r["max_reward"].as_f64()).sum::<f64>() / episodes.max(1) as f64;
            let report = serde_json::json!({"policy": "scripted expert", "expert_seed": expert_seed, "episodes": episodes,
                "success_rate": n_ok as f64 / episodes.max(1) as f64, "mean_max_reward": mean, "per_episode": rows});
            write_json(&out.join("eval.json"), &report)?;
            println!("expert: {n_ok}/{episodes} succeeded, mean max reward {mean:.3}; wrote {}/eval.json and {} GIFs", out.display(), videos.min(episodes));
        }
        PushtCommand::Demos { n, output, start_seed, expert_seed, no_images, overwrite } => {
            let opts = pt::DemoOptions { n_episodes: n, start_seed, expert_seed, with_images: !no_images, overwrite, ..Default::default() };
            let pb = Progress::new(n as u64, "demos", "episodes", false);
            let summary = pt::generate_demos(&output, &opts, |k| pb.set_position(k as u64))?;
            pb.finish();
            write_json(&output.join("generation.json"), &summary)?;
            println!(
                "{} episodes, {} steps ({} failed seeds skipped) in {:.1} s; wrote {}",
                summary.n_episodes,
                summary.n_steps,
                summary.failed_seeds.len(),
                summary.wall_s,
                output.display()
            );
        }
    }
    Ok(())
}

/// A `task.point_cloud` table from `key=value` overrides of its defaults.
pub(crate) fn point_cloud_config(overrides: &[String]) -> anyhow::Result<diffpolicy_pusht::point_cloud::PointCloudConfig> {
    let mut cfg = RunConfig::preset("pusht-dp3-cpu")?;
    cfg.task.point_cloud = Some(Default::default());
    let prefixed: Vec<String> = overrides.iter().map(|o| format!("task.point_cloud.{o}")).collect();
    Ok(cfg.with_overrides(&prefixed)?.task.point_cloud.unwrap_or_default())
}
