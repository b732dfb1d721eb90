//! Training from a LeRobot v3.0 dataset (`task.name = "lerobot"`): the fixture's low-dimensional
//! features become episodes, the min-max normalizer fitted to them equals `meta/stats.json`'s
//! global min/max, the cameras are refused unless skipped, and a tiny run trains to a checkpoint
//! that predicts.
use diffpolicy::config::RunConfig;
use diffpolicy::data::normalizer::FieldNormalizer;
use diffpolicy::tasks::lerobot::lowdim_episodes;
use diffpolicy::train::{train, TrainOptions};

fn root() -> std::path::PathBuf {
    diffpolicy::fixtures::fixture("lerobot_dataset_v3/dataset").expect("fixture lerobot_dataset_v3")
}

#[test]
fn lowdim_episodes_follow_the_dataset_and_its_stats() {
    let e = lowdim_episodes(&root(), false).unwrap_err();
    assert!(format!("{e:#}").contains("observation.image") && format!("{e:#}").contains("task.skip_video"), "{e:#}");

    let data = lowdim_episodes(&root(), true).unwrap();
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
