//! Training from a LeRobot v3.0 dataset (`task.name = "lerobot"`): the fixture's low-dimensional
//! features become episodes, the min-max normalizer fitted to them equals `meta/stats.json`'s
//! global min/max, the cameras are refused for a low-dimensional policy unless skipped, decoded
//! exactly as `window` decodes them for an image policy, and tiny runs (low-dim and image) train
//! to checkpoints that predict.
use diffpolicy::config::RunConfig;
use diffpolicy::data::normalizer::FieldNormalizer;
use diffpolicy::tasks::lerobot::episodes;
use diffpolicy_lerobot_dataset::{LeRobotDataset, Values, Window};
use diffpolicy::train::{train, TrainOptions};

fn root() -> std::path::PathBuf {
    diffpolicy::fixtures::fixture("lerobot_dataset_v3/dataset").expect("fixture lerobot_dataset_v3")
}

#[test]
fn lowdim_episodes_follow_the_dataset_and_its_stats() {
    let e = episodes(&root(), false, None).unwrap_err();
    assert!(format!("{e:#}").contains("observation.image") && format!("{e:#}").contains("task.skip_video"), "{e:#}");

    let data = episodes(&root(), true, None).unwrap();
    assert_eq!((data.obs_dim, data.action_dim, data.len()), (2, 2, 313));
    assert_eq!(data.episode_ends.len(), 3);
    assert_eq!(*data.episode_ends.last().unwrap(), 313);

    let stats: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(root().join("meta/stats.json")).unwrap()).unwrap();
    for (key, values, dim) in [("observation.state", &data.obs, data.obs_dim), ("action", &data.action, data.action_dim)] {
        let fitted = FieldNormalizer::fit_limits(key, values, dim).unwrap();
        for (which, got) in [("min", &fitted.input_stats.min), ("max", &fitted.input_stats.max)] {
            let want: Vec<f32> = stats[key][which].as_array().unwrap().iter().map(|x| x.as_f64().unwrap() as f32).collect();
            assert_eq!(got, &want, "{key} {which}: fitted vs meta/stats.json");
        }
    }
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
    let data = episodes(&root(), false, Some(img)).unwrap();
    assert_eq!((data.obs_dim, data.len(), data.images.len()), (2, 313, 1));
    let cam = &data.images[0];
    assert_eq!((cam.name.as_str(), cam.shape, cam.data.len()), ("observation.image", [3, 96, 96], 313 * 96 * 96 * 3));
    // Frame i is what `window` decodes at offset 0 (HWC bytes against CHW floats).
    let ds = LeRobotDataset::open(&root()).unwrap();
    for i in [0usize, 64, 65, 200, 312] {
        let v = ds.window(i as i64, "observation.image", &Window::frames(vec![0])).unwrap();
        let Values::F32(chw) = v.values else { panic!("float images") };
        let frame = &cam.data[i * 27648..(i + 1) * 27648];
        for (p, px) in frame.chunks_exact(3).enumerate() {
            for c in 0..3 {
                assert_eq!(f32::from(px[c]) / 255.0, chw[c * 9216 + p], "frame {i} pixel {p} channel {c}");
            }
        }
    }
    // A camera the dataset lacks, and a wrong image shape, are named.
    let mut bad = img.clone();
    bad.cameras = vec!["observation.images.wrist".into()];
    let e = format!("{:#}", episodes(&root(), false, Some(&bad)).unwrap_err());
    assert!(e.contains("observation.images.wrist") && e.contains("observation.image"), "{e}");
    let mut bad = img.clone();
    bad.encoder.image_shape = [3, 84, 84];
    let e = format!("{:#}", episodes(&root(), false, Some(&bad)).unwrap_err());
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
    let out = train(&cfg, &data, tmp.path(), &TrainOptions { quiet: true, ..Default::default() }).unwrap();
    assert_eq!(out.step, 4);
    let ck = tmp.path().join("checkpoints/latest.safetensors");
    let policy = diffpolicy::interop::LoadedPolicy::load(&ck, tch::Device::Cpu, Some(4)).unwrap();
    let obs = tch::Tensor::from_slice(&data.obs[..4]).reshape([1, 2, 2]);
    let image = tch::Tensor::from_slice(&data.images[0].data[..2 * 27648]).reshape([1, 2, 96, 96, 3]).permute([0, 1, 4, 2, 3]).to_kind(tch::Kind::Float) / 255.0;
    let inputs = std::collections::BTreeMap::from([("obs".to_string(), obs), ("observation.image".to_string(), image)]);
    let p = policy.predict(&inputs, &mut diffpolicy::diffusion::TorchNoise).unwrap();
    assert_eq!(p.action.size(), [1, 8, 2]);
    assert!(p.action.isfinite().all().int64_value(&[]) == 1);
}
