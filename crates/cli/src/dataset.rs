//! `diffpolicy dataset`: LeRobot datasets (info, items, conversion, the loader benchmark) and
//! robomimic hdf5 files (info, conversion); `diffpolicy robomimic`: the simulator side's tools.
use super::*;

pub(crate) fn dataset(command: DatasetCommand) -> anyhow::Result<()> {
    use diffpolicy_lerobot_dataset as lr;
    match command {
        DatasetCommand::Info { path, root } => {
            let path = path.or(root).context("dataset info: give the dataset root")?;
            if is_hdf5(&path) {
                print!("{}", diffpolicy_robomimic::RobomimicFile::open(&path)?.info()?);
                return Ok(());
            }
            let ds = lr::LeRobotDataset::open(&path)?;
            let i = &ds.info;
            println!("{}: LeRobot {} dataset, {} episodes, {} frames at {} fps", path.display(), i.codebase_version, ds.episodes.len(), ds.len(), i.fps);
            let lengths: Vec<i64> = ds.episodes.iter().map(|e| e.length).collect();
            if let (Some(min), Some(max)) = (lengths.iter().min(), lengths.iter().max()) {
                println!("episode length: min {min}, max {max}, mean {:.1}", lengths.iter().sum::<i64>() as f64 / lengths.len() as f64);
            }
            println!("\n| feature | dtype | shape | min | max | mean | std |\n|---|---|---|---|---|---|---|");
            for (key, f) in i.features.iter() {
                let st = &ds.stats[key];
                let fmt = |name: &str| match &st[name] {
                    serde_json::Value::Array(a) if a.iter().all(serde_json::Value::is_number) => {
                        format!("[{}]", a.iter().map(|x| format!("{:.4}", x.as_f64().unwrap_or(f64::NAN))).collect::<Vec<_>>().join(", "))
                    }
                    serde_json::Value::Null => "-".into(),
                    _ => "(per channel)".into(),
                };
                println!("| {key} | {} | {:?} | {} | {} | {} | {} |", f.dtype, f.shape, fmt("min"), fmt("max"), fmt("mean"), fmt("std"));
            }
        }
        DatasetCommand::Items { root, obs_offsets, action_offsets, indices, output, skip_video } => {
            let ds = lr::LeRobotDataset::open(&root)?;
            let fps = ds.info.fps;
            let parse = |flag: &str, t: &str| lr::parse_offsets(t, fps, lr::DEFAULT_TOLERANCE_S).map_err(|e| anyhow::anyhow!("{flag}: {e}"));
            let indices = indices
                .split(',')
                .map(|x| x.trim().parse::<i64>().map_err(|_| anyhow::anyhow!("--indices: `{x}` is not an integer")))
                .collect::<anyhow::Result<Vec<_>>>()?;
            let req = lr::ItemsRequest {
                obs: lr::Window::frames(parse("--obs-offsets", &obs_offsets)?),
                action: lr::Window::frames(parse("--action-offsets", &action_offsets)?),
                indices,
                skip_video,
            };
            let items = lr::items(&ds, &req)?;
            lr::write_items(&items, &output)?;
            println!("wrote {} windows of {} frames to {}", items.len(), req.indices.len(), output.display());
        }
        DatasetCommand::Convert { input, output, filter, fps, task, quantizer, speed, threads, overwrite } => {
            let t0 = std::time::Instant::now();
            anyhow::ensure!(filter.is_none() || is_hdf5(&input), "--filter selects the demos of a robomimic .hdf5 file's mask");
            if is_hdf5(&input) {
                let pb = Progress::new(0, "convert", "demos", false);
                let out = diffpolicy_robomimic::convert::hdf5_to_zarr(&input, &output, filter.as_deref(), overwrite, &mut |done, total| {
                    pb.set_length(total as u64);
                    pb.set_position(done as u64);
                });
                pb.finish();
                let out = out?;
                println!("wrote replay buffer {} ({} episodes, {} steps; data/{}) in {:.1} s", out.output.display(), out.episodes, out.steps, out.keys.join(", data/"), t0.elapsed().as_secs_f64());
            } else if input.join("meta").join("info.json").is_file() {
                let out = lr::convert::lerobot_to_zarr(&input, &output, overwrite)?;
                println!("wrote replay buffer {} in {:.1} s", out.display(), t0.elapsed().as_secs_f64());
            } else if input.join(".zgroup").is_file() {
                let video = lr::write::av1::Av1Options { quantizer, speed, threads: threads.get(), ..Default::default() };
                let opts = lr::convert::ZarrToLeRobot { fps, task, write: lr::WriteOptions { overwrite, video } };
                let pb = Progress::new(0, "convert", "episodes", false);
                let out = lr::convert::zarr_to_lerobot(&input, &output, &opts, &mut |done, total| {
                    pb.set_length(total as u64);
                    pb.set_position(done as u64);
                });
                pb.finish();
                let out = out?;
                let ds = lr::LeRobotDataset::open(&out)?;
                println!("wrote LeRobot v3.0 dataset {} ({} episodes, {} frames at {fps} fps) in {:.1} s", out.display(), ds.episodes.len(), ds.len(), t0.elapsed().as_secs_f64());
            } else {
                anyhow::bail!("{}: neither a LeRobot dataset (meta/info.json) nor a zarr replay buffer (.zgroup)", input.display());
            }
        }
        DatasetCommand::Bench { root, obs_offsets, action_offsets, batch_size, workers, batches, frame_cache, seed, json } => {
            let mut ds = lr::LeRobotDataset::open(&root)?;
            ds.set_frame_cache(frame_cache);
            let fps = ds.info.fps;
            let parse = |flag: &str, t: &str| lr::parse_offsets(t, fps, lr::DEFAULT_TOLERANCE_S).map_err(|e| anyhow::anyhow!("{flag}: {e}"));
            let (obs, act) = (lr::Window::frames(parse("--obs-offsets", &obs_offsets)?), lr::Window::frames(parse("--action-offsets", &action_offsets)?));
            anyhow::ensure!(batch_size > 0 && batches > 0, "--batch-size and --batches must be at least 1");
            anyhow::ensure!(!ds.is_empty(), "{}: the dataset has no frames", root.display());
            let windows = ds.feature_windows(&obs, &act, false);
            let ds = std::sync::Arc::new(ds);
            let cfg = lr::LoaderConfig { batch_size, workers, prefetch: 2 * workers.max(1), seed, windows };
            let (samples, secs) = lr::throughput(&ds, &cfg, batches)?;
            let rate = samples as f64 / secs;
            println!("{rate:.0} samples/s ({samples} samples in {secs:.2} s; batch {batch_size}, {workers} workers, frame cache {frame_cache})");
            if let Some(path) = json {
                write_json(&path, &serde_json::json!({"samples_per_s": rate, "samples": samples, "seconds": secs, "batch_size": batch_size, "workers": workers, "frame_cache": frame_cache}))?;
            }
        }
    }
    Ok(())
}

/// A robomimic file, by its extension (`.hdf5`, `.h5`).
fn is_hdf5(path: &Path) -> bool {
    path.is_file() && matches!(path.extension().and_then(|e| e.to_str()), Some("hdf5" | "h5"))
}

/// `diffpolicy robomimic …`: the Python tools of `python/robomimic_sim`, in the robosuite venv.
pub(crate) fn robomimic(command: RobomimicCommand) -> anyhow::Result<()> {
    use diffpolicy::eval::robomimic::{python_dir, venv};
    let mut args: Vec<String> = Vec::new();
    match command {
        RobomimicCommand::Paths { demos, runs, episodes, max_demos, title, out } => return plot_paths(&demos, &runs, episodes, max_demos, title, &out),
        RobomimicCommand::Bench { task, workers, episodes, steps } => return bench_bridge(&venv()?, task, &workers, episodes, steps),
        RobomimicCommand::Expert { task, style, episodes, seed } => {
            args.extend(["-m", "robomimic_sim.experts", "--task", task.name(), "--style", style.as_str()].map(String::from));
            args.extend(["--episodes".into(), episodes.to_string(), "--seed".into(), seed.to_string()]);
        }
        RobomimicCommand::Demos { task, style, episodes, seed, out, images } => {
            args.extend(["-m", "robomimic_sim.demos", "--task", task.name(), "--style", style.as_str()].map(String::from));
            args.extend(["--episodes".into(), episodes.to_string(), "--seed".into(), seed.to_string(), "--out".into()]);
            args.push(std::path::absolute(&out)?.display().to_string());
            if images {
                args.push("--images".into());
            }
        }
        RobomimicCommand::Replay { file, demo } => {
            args.extend(["-m".into(), "robomimic_sim.replay".into(), std::path::absolute(&file)?.display().to_string(), "--demo".into(), demo]);
        }
    }
    let (dir, venv) = (python_dir()?, venv()?);
    let status = std::process::Command::new(venv.join("bin/python"))
        .args(&args)
        .current_dir(&dir)
        .status()
        .with_context(|| format!("cannot run {} in {}", venv.join("bin/python").display(), dir.display()))?;
    anyhow::ensure!(status.success(), "robomimic_sim ({}) failed: {status}", args[1]);
    Ok(())
}

/// `robomimic paths`: the demonstrations' end-effector paths under each evaluation's.
fn plot_paths(demos: &Path, runs: &[String], episodes: usize, max_demos: usize, title: Option<String>, out: &Path) -> anyhow::Result<()> {
    use diffpolicy::eval::eef_paths::{self, EefPaths};
    anyhow::ensure!(episodes > 0 && max_demos > 0, "--episodes and --max-demos must be at least 1");
    let rows = runs
        .iter()
        .map(|r| {
            let (label, dir) = r.split_once('=').with_context(|| format!("--run `{r}`: expected LABEL=DIR"))?;
            Ok((label.to_owned(), EefPaths::read(Path::new(dir))?))
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    let demo_paths = eef_paths::demo_paths(demos, max_demos)?;
    let title = title.unwrap_or_else(|| format!("{}: {} demonstrations (grey) and each policy's rollouts", demos.display(), demo_paths.len()));
    eef_paths::plot(out, &title, &demo_paths, &rows, episodes)?;
    println!("wrote {}", out.display());
    Ok(())
}

/// `robomimic bench`: env steps/s of the bridge with each worker count (one batched `step` per
/// control step over all episodes, small seeded random delta actions, no policy).
fn bench_bridge(venv: &Path, task: diffpolicy_robomimic::Task, workers: &[usize], episodes: usize, steps: usize) -> anyhow::Result<()> {
    use diffpolicy_robomimic::bridge::{Bridge, BridgeConfig, InitRequest, Timeouts};
    anyhow::ensure!(episodes > 0 && steps > 0 && workers.iter().all(|&w| w > 0), "--episodes, --steps and every --workers count must be at least 1");
    println!("CPU: {}", diffpolicy::runtime::cpu::CpuFeatures::detect().describe());
    println!("\n| task | workers | episodes | env steps/s | vs 1 worker |\n|---|---:|---:|---:|---:|");
    let mut base = None;
    for &w in workers {
        let w = w.min(episodes);
        let command = diffpolicy::eval::robomimic::worker_command(venv)?;
        let mut bridge = Bridge::spawn(BridgeConfig { command, workers: w, slots_per_worker: episodes.div_ceil(w), timeouts: Timeouts::for_slots(episodes.div_ceil(w)) })?;
        let mut init = InitRequest::new(task.name(), false);
        init.video_camera = None;
        bridge.init(&init)?;
        bridge.reset(&(0..episodes).map(|i| (i, 100_000 + i as u64)).collect::<Vec<_>>())?.into_result()?;
        let da = task.env_action_dim();
        let mut state = 0x2545_F491_4F6C_DD1Du64;
        let mut draw = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 11) as f64 / (1u64 << 53) as f64 * 0.4 - 0.2
        };
        let mut run = |n: usize, bridge: &mut Bridge| -> anyhow::Result<()> {
            for _ in 0..n {
                let acts: Vec<Vec<f64>> = (0..episodes).map(|_| (0..da).map(|_| draw()).collect()).collect();
                bridge.step(&acts.iter().enumerate().map(|(i, a)| (i, a.as_slice())).collect::<Vec<_>>())?.into_result()?;
            }
            Ok(())
        };
        run(10, &mut bridge)?;
        let t0 = std::time::Instant::now();
        run(steps, &mut bridge)?;
        let rate = (steps * episodes) as f64 / t0.elapsed().as_secs_f64();
        bridge.close()?;
        let b = *base.get_or_insert(rate);
        println!("| {task} | {w} | {episodes} | {rate:.1} | {:.2}x |", rate / b);
    }
    Ok(())
}
