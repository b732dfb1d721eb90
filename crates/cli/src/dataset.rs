//! `diffpolicy dataset`: LeRobot datasets (info, items, conversion, the loader benchmark).
use super::*;

pub(crate) fn dataset(command: DatasetCommand) -> anyhow::Result<()> {
    use diffpolicy_lerobot_dataset as lr;
    match command {
        DatasetCommand::Info { path, root } => {
            let path = path.or(root).context("dataset info: give the dataset root")?;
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
        DatasetCommand::Convert { input, output, fps, task, quantizer, speed, threads, overwrite } => {
            let t0 = std::time::Instant::now();
            if input.join("meta").join("info.json").is_file() {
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
