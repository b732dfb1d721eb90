//! Plumbing of keypoint Push-T end to end: the shared zarr → 20-d keypoint windows → a tiny
//! diffusion policy → the 300-step protocol on our environment → eval.json and GIFs.
use diffpolicy::config::RunConfig;
use diffpolicy::jobs::pusht::train_and_evaluate;
use diffpolicy::train::TrainOptions;

#[test]
fn tiny_pusht_run_trains_and_evaluates() {
    let zarr = diffpolicy::fixtures::shared_data_dir().join("pusht_expert_v0.zarr");
    assert!(zarr.is_dir(), "{} is missing", zarr.display());
    let cfg = RunConfig::preset("pusht-lowdim-cpu")
        .unwrap()
        .with_overrides(&[
            format!("task.dataset=\"{}\"", zarr.display()),
            "train.steps=40".into(),
            "train.batch_size=32".into(),
            "train.log_every=10".into(),
            "train.lr=1e-3".into(),
            "train.lr_warmup_steps=5".into(),
            "policy.unet.down_dims=[16, 32]".into(),
            "policy.unet.diffusion_step_embed_dim=16".into(),
            "policy.scheduler.sampler=\"ddim\"".into(),
            "eval.num_inference_steps=4".into(),
            "eval.episodes=3".into(),
            "eval.max_steps=24".into(),
            "eval.videos=1".into(),
        ])
        .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let report = train_and_evaluate(&cfg, dir.path(), &TrainOptions { quiet: true, ..Default::default() }).unwrap();
    assert_eq!(report.run.n_episodes, 3);
    assert!(report.episodes.iter().all(|e| (0.0..=1.0).contains(&e.max_reward) && e.steps > 0));
    assert_eq!(report.run.policy_calls, 3, "24 steps at T_e = 8 is 3 batched plans");
    let records = diffpolicy::train::metrics::read(&dir.path().join("metrics.jsonl")).unwrap();
    assert!(records.iter().all(|r| r.train_loss.is_finite()));
    assert!(records.last().unwrap().train_loss < records[0].train_loss, "loss did not fall: {records:?}");
    let json: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dir.path().join("eval/eval.json")).unwrap()).unwrap();
    assert_eq!(json["episodes"].as_array().unwrap().len(), 3);
    assert!(json["config_hash"].is_string() && json["checkpoint"].is_string());
    assert!(dir.path().join("eval/episode_seed100000.gif").exists());
}

#[test]
fn keypoint_observation_matches_the_reference_layout() {
    let zarr = diffpolicy::fixtures::shared_data_dir().join("pusht_expert_v0.zarr");
    let data = diffpolicy::tasks::pusht::keypoint_episodes(&zarr).unwrap();
    assert_eq!((data.obs_dim, data.action_dim, data.n_episodes(), data.len()), (20, 2, 200, 17_913));
    // The first observation is the 9 world keypoints then the agent position of the reset state,
    // as our environment computes them.
    let mut env = diffpolicy_pusht::PushTEnv::default();
    env.reset(0);
    let kp = env.keypoint_obs();
    for (i, (&a, &b)) in data.obs[..20].iter().zip(kp.iter()).enumerate() {
        assert!((a as f64 - b).abs() < 1e-3, "obs[{i}]: dataset {a}, env {b}");
    }
}
