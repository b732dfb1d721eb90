//! Training from a LeRobot v3.0 dataset (`task.name = "lerobot"`): the fixture's low-dimensional
//! features become episodes, the min-max normalizer fitted to them equals `meta/stats.json`'s
//! global min/max, the cameras are refused for a low-dimensional policy unless skipped, decoded
//! exactly as `window` decodes them for an image policy, and tiny runs (low-dim and image) train
//! to checkpoints that predict.
use diffpolicy::config::{RunConfig, VideoLoading};
use diffpolicy::data::{FrameStore, WindowDataset};
use diffpolicy::data::normalizer::FieldNormalizer;
use diffpolicy::tasks::lerobot::episodes;
use diffpolicy_lerobot_dataset::{LeRobotDataset, Values, Window};
use diffpolicy::train::{train, TrainOptions};

fn root() -> std::path::PathBuf {
    diffpolicy::fixtures::fixture("lerobot_dataset_v3/dataset").expect("fixture lerobot_dataset_v3")
}

#[test]
fn lowdim_episodes_follow_the_dataset_and_its_stats() {
    let e = episodes(&root(), false, None, false, VideoLoading::Auto).unwrap_err();
    assert!(format!("{e:#}").contains("observation.image") && format!("{e:#}").contains("task.skip_video"), "{e:#}");

    let data = episodes(&root(), true, None, false, VideoLoading::Auto).unwrap();
    assert_eq!((data.obs_dim, data.action_dim, data.len()), (2, 2, 313));
    assert_eq!(data.episode_ends.len(), 3);
    assert_eq!(*data.episode_ends.last().unwrap(), 313);

    let stats: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(root().join("meta/stats.json")).unwrap()).unwrap();
    let from_stats = data.stats.as_ref().expect("meta/stats.json's normalizer by default");
    for (key, field, values, dim) in [("observation.state", "obs", &data.obs, data.obs_dim), ("action", "action", &data.action, data.action_dim)] {
        let fitted = FieldNormalizer::fit_limits(key, values, dim).unwrap();
        for (which, got) in [("min", &fitted.input_stats.min), ("max", &fitted.input_stats.max)] {
            let want: Vec<f32> = stats[key][which].as_array().unwrap().iter().map(|x| x.as_f64().unwrap() as f32).collect();
            assert_eq!(got, &want, "{key} {which}: fitted vs meta/stats.json");
        }
        // So the stats.json normalizer maps exactly as the fitted one.
        let s = from_stats.field(field).unwrap();
        assert_eq!((&s.scale, &s.offset), (&fitted.scale, &fitted.offset), "{key}");
    }
    assert!(episodes(&root(), true, None, true, VideoLoading::Auto).unwrap().stats.is_none(), "recompute_stats fits instead");
}

/// libtorch's random generator is global to the process and tests run on parallel threads:
/// tests that train hold this, so that a run's draws are its own (and two runs can be compared).
static TORCH_RNG: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn memory(f: &FrameStore) -> &[u8] {
    match f {
        FrameStore::Memory(d) => d,
        FrameStore::Stream(_) => panic!("frames of the fixture are decoded into memory by default"),
    }
}

fn copy_dir(from: &std::path::Path, to: &std::path::Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let dst = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &dst);
        } else {
            std::fs::copy(e.path(), &dst).unwrap();
        }
    }
}

#[test]
fn the_normalizer_follows_stats_json_unless_recomputed() {
    let tmp = tempfile::tempdir().unwrap();
    copy_dir(&root(), tmp.path());
    let path = tmp.path().join("meta/stats.json");
    let mut stats: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    stats["action"]["max"] = serde_json::json!([600.0, 650.0]);
    std::fs::write(&path, stats.to_string()).unwrap();
    let data = episodes(tmp.path(), true, None, false, VideoLoading::Auto).unwrap();
    let a = data.stats.as_ref().unwrap().field("action").unwrap();
    assert_eq!(a.input_stats.max, vec![600.0, 650.0]);
    assert_eq!(a.scale[0], 2.0 / (600.0 - a.input_stats.min[0]));
    // A key missing from stats.json is named, with the way out.
    stats.as_object_mut().unwrap().remove("observation.state");
    std::fs::write(&path, stats.to_string()).unwrap();
    let e = format!("{:#}", episodes(tmp.path(), true, None, false, VideoLoading::Auto).unwrap_err());
    assert!(e.contains("observation.state.min") && e.contains("recompute_stats"), "{e}");
    assert!(episodes(tmp.path(), true, None, true, VideoLoading::Auto).is_ok());
}

#[test]
fn the_tiny_preset_trains_to_a_checkpoint_that_predicts() {
    let root = root();
    let cfg = RunConfig::preset("lerobot-lowdim-tiny")
        .unwrap()
        .with_overrides(&[format!("task.dataset=\"{}\"", root.display()), "train.steps=20".into(), "train.checkpoint_every=10".into()])
        .unwrap();
    let data = diffpolicy::tasks::episodes_for(&cfg).unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let _rng = TORCH_RNG.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
    let out = train(&cfg, &data, tmp.path(), &TrainOptions { quiet: true, ..Default::default() }).unwrap();
    assert_eq!(out.step, 20);
    assert!(out.final_loss.is_finite());
    let ck = tmp.path().join("checkpoints/latest.safetensors");
    let policy = diffpolicy::interop::LoadedPolicy::load(&ck, tch::Device::Cpu, Some(4)).unwrap();
    let obs = tch::Tensor::from_slice(&data.obs[..4]).reshape([1, 2, 2]);
    let inputs = std::collections::BTreeMap::from([("obs".to_string(), obs)]);
    let p = policy.predict(&inputs, &mut diffpolicy::diffusion::TorchNoise).unwrap();
    assert_eq!(p.action.size(), [1, 8, 2]);
    assert!(p.action.isfinite().all().int64_value(&[]) == 1);
}

#[test]
fn cameras_become_image_observations() {
    let cfg = RunConfig::preset("lerobot-image-tiny").unwrap();
    let img = cfg.policy.image.as_ref().unwrap();
    let data = episodes(&root(), false, Some(img), false, VideoLoading::Auto).unwrap();
    assert_eq!((data.obs_dim, data.len(), data.images.len()), (2, 313, 1));
    let cam = &data.images[0];
    assert_eq!((cam.name.as_str(), cam.shape, memory(&cam.frames).len()), ("observation.image", [3, 96, 96], 313 * 96 * 96 * 3));
    // Frame i is what `window` decodes at offset 0 (HWC bytes against CHW floats).
    let ds = LeRobotDataset::open(&root()).unwrap();
    for i in [0usize, 64, 65, 200, 312] {
        let v = ds.window(i as i64, "observation.image", &Window::frames(vec![0])).unwrap();
        let Values::F32(chw) = v.values else { panic!("float images") };
        let frame = &memory(&cam.frames)[i * 27648..(i + 1) * 27648];
        for (p, px) in frame.chunks_exact(3).enumerate() {
            for c in 0..3 {
                assert_eq!(f32::from(px[c]) / 255.0, chw[c * 9216 + p], "frame {i} pixel {p} channel {c}");
            }
        }
    }
    // A camera the dataset lacks, and a wrong image shape, are named.
    let mut bad = img.clone();
    bad.cameras = vec!["observation.images.wrist".into()];
    let e = format!("{:#}", episodes(&root(), false, Some(&bad), false, VideoLoading::Auto).unwrap_err());
    assert!(e.contains("observation.images.wrist") && e.contains("observation.image"), "{e}");
    let mut bad = img.clone();
    bad.encoder.image_shape = [3, 84, 84];
    let e = format!("{:#}", episodes(&root(), false, Some(&bad), false, VideoLoading::Auto).unwrap_err());
    assert!(e.contains("image_shape"), "{e}");
}

#[test]
fn the_image_preset_trains_to_a_checkpoint_that_predicts_from_the_camera() {
    let root = root();
    let cfg = RunConfig::preset("lerobot-image-tiny")
        .unwrap()
        .with_overrides(&[format!("task.dataset=\"{}\"", root.display()), "train.steps=4".into(), "train.checkpoint_every=2".into(), "train.batch_size=4".into()])
        .unwrap();
    let data = diffpolicy::tasks::episodes_for(&cfg).unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let _rng = TORCH_RNG.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
    let out = train(&cfg, &data, tmp.path(), &TrainOptions { quiet: true, ..Default::default() }).unwrap();
    assert_eq!(out.step, 4);
    let ck = tmp.path().join("checkpoints/latest.safetensors");
    let policy = diffpolicy::interop::LoadedPolicy::load(&ck, tch::Device::Cpu, Some(4)).unwrap();
    let obs = tch::Tensor::from_slice(&data.obs[..4]).reshape([1, 2, 2]);
    let image = tch::Tensor::from_slice(&memory(&data.images[0].frames)[..2 * 27648]).reshape([1, 2, 96, 96, 3]).permute([0, 1, 4, 2, 3]).to_kind(tch::Kind::Float) / 255.0;
    let inputs = std::collections::BTreeMap::from([("obs".to_string(), obs), ("observation.image".to_string(), image)]);
    let p = policy.predict(&inputs, &mut diffpolicy::diffusion::TorchNoise).unwrap();
    assert_eq!(p.action.size(), [1, 8, 2]);
    assert!(p.action.isfinite().all().int64_value(&[]) == 1);
}

#[test]
fn streamed_frames_give_the_same_batches_and_training_as_frames_in_memory() {
    let root = root();
    let base = RunConfig::preset("lerobot-image-tiny")
        .unwrap()
        .with_overrides(&[format!("task.dataset=\"{}\"", root.display()), "train.steps=4".into(), "train.checkpoint_every=2".into(), "train.batch_size=4".into()])
        .unwrap();
    let streamed_cfg = base.clone().with_overrides(&["task.video_loading=\"stream\"".into()]).unwrap();
    let mem = diffpolicy::tasks::episodes_for(&base).unwrap();
    let streamed = diffpolicy::tasks::episodes_for(&streamed_cfg).unwrap();
    assert!(matches!(mem.images[0].frames, FrameStore::Memory(_)));
    assert!(matches!(streamed.images[0].frames, FrameStore::Stream(_)), "{:?}", streamed.images[0].frames);
    // The same windows, frame for frame, including windows padded at episode edges.
    let mask = vec![true; mem.n_episodes()];
    let (a, b) = (WindowDataset::new(&mem, &mask, 16, 1, 7).unwrap(), WindowDataset::new(&streamed, &mask, 16, 1, 7).unwrap());
    let idx: Vec<usize> = vec![0, 1, 57, 58, 59, 200, a.len() - 1];
    b.prefetch(&idx);
    let (x, y) = (a.batch(&idx).unwrap(), b.batch(&idx).unwrap());
    assert!(x.images.as_ref().unwrap().equal(y.images.as_ref().unwrap()));
    assert!(x.obs.equal(&y.obs) && x.action.equal(&y.action));
    // And training on them ends with the same loss.
    let (t1, t2) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
    let _rng = TORCH_RNG.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
    let o1 = train(&base, &mem, t1.path(), &TrainOptions { quiet: true, ..Default::default() }).unwrap();
    let o2 = train(&streamed_cfg, &streamed, t2.path(), &TrainOptions { quiet: true, ..Default::default() }).unwrap();
    assert_eq!(o1.final_loss, o2.final_loss);
    // A decoding failure reaches the batch as an error naming the video, not a panic.
    let tmp = tempfile::tempdir().unwrap();
    copy_dir(&root, tmp.path());
    let broken = streamed_cfg.clone().with_overrides(&[format!("task.dataset=\"{}\"", tmp.path().display())]).unwrap();
    let data = diffpolicy::tasks::episodes_for(&broken).unwrap();
    std::fs::remove_file(tmp.path().join("videos/observation.image/chunk-000/file-000.mp4")).unwrap();
    let w = WindowDataset::new(&data, &mask, 16, 1, 7).unwrap();
    let e = w.batch(&[0]).err().expect("the video is gone").to_string();
    assert!(e.contains("file-000.mp4"), "{e}");
}
