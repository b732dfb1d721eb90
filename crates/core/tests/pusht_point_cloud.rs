//! Point-cloud Push-T (DP3) end to end on a slice of the shared demonstrations: the states of 3
//! episodes → `data/point_cloud` attached by the virtual depth camera → DP3's policy (PointNet
//! encoder + U-Net, DDIM with sample prediction) trained a few steps → exact resume → the
//! point-cloud protocol (shortened), also with the camera moved at evaluation. It checks the
//! plumbing and exactness, not success rates.
use diffpolicy::config::RunConfig;
use diffpolicy::eval::{evaluate_task, EvalOptions, TaskReport};
use diffpolicy::tasks::pusht::point_cloud_episodes;
use diffpolicy::policy::checkpoint::Checkpoint;
use diffpolicy::runtime::policy::{LoadOptions, NativePolicy};
use diffpolicy::runtime::Precision;
use diffpolicy::train::saved;
use diffpolicy_pusht::point_cloud::{attach_point_clouds, point_cloud, PointCloudConfig};
use diffpolicy_replay_buffer::{Column, Field, ReplayBuffer, ReplayBufferWriter, WriterOptions};

mod common;

/// The first `n` episodes' states and actions of the shared dataset, as a new replay buffer.
fn slice(dir: &std::path::Path, n: usize) -> std::path::PathBuf {
    let src = diffpolicy::fixtures::shared_data_dir().join("pusht_expert_v0.zarr");
    assert!(src.is_dir(), "{} is missing", src.display());
    let rb = ReplayBuffer::open(&src).unwrap();
    let out = dir.join("slice.zarr");
    let mut w = ReplayBufferWriter::create(&out, WriterOptions::default()).unwrap();
    for e in 0..n {
        let state: Vec<f32> = rb.read_episode("state", e).unwrap();
        let action: Vec<f32> = rb.read_episode("action", e).unwrap();
        w.append_episode(&[Field::new("state", &[5], Column::F32(&state)), Field::new("action", &[2], Column::F32(&action))]).unwrap();
    }
    w.finish().unwrap();
    out
}

fn tiny(dataset: &std::path::Path) -> RunConfig {
    let extra = ["task.point_cloud.num_points=64", "policy.point_cloud.num_points=64", "train.max_train_episodes=0", "train.val_ratio=0.0", "eval.videos=0"];
    common::tiny_pusht("pusht-dp3-cpu", dataset, &extra)
}

#[test]
fn dp3_trains_on_attached_point_clouds_resumes_exactly_and_evaluates_from_a_moved_camera() {
    let dir = tempfile::tempdir().unwrap();
    let plain = slice(dir.path(), 3);
    let cfg = tiny(&plain);
    cfg.validate().unwrap();
    let pc: PointCloudConfig = cfg.task.point_cloud.clone().unwrap();

    // Attached point clouds are read from the buffer (frame i drawn with seed 5 + i); without
    // them the clouds are rendered at load (frame i with seed demo_seed + i = i).
    let attached = dir.path().join("with_points.zarr");
    attach_point_clouds(&plain, &attached, &pc, 5, |_, _| {}).unwrap();
    let rendered = point_cloud_episodes(&plain, &pc, cfg.task.demo_seed).unwrap();
    let data = point_cloud_episodes(&attached, &pc, cfg.task.demo_seed).unwrap();
    assert_eq!((data.obs_dim, rendered.obs_dim), (2 + 64 * 3, 2 + 64 * 3));
    let rb = ReplayBuffer::open(&plain).unwrap();
    let state: Vec<f32> = rb.read("state").unwrap();
    let s7: [f64; 5] = std::array::from_fn(|k| state[7 * 5 + k] as f64);
    let d = data.obs_dim;
    assert_eq!(&data.obs[7 * d..7 * d + 2], &state[35..37]);
    assert_eq!(&data.obs[7 * d + 2..8 * d], point_cloud(&s7, &pc, 12).unwrap().as_slice());
    assert_eq!(&rendered.obs[7 * d + 2..8 * d], point_cloud(&s7, &pc, 7).unwrap().as_slice());
    assert_ne!(data.obs, rendered.obs, "the attached clouds are read, not re-rendered");
    // DP3's normalizer: one scale per point channel.
    let n = data.stats.as_ref().unwrap().field("obs").unwrap();
    assert_eq!(n.scale[2], n.scale[2 + 3 * 63]);
    // A wrong point count in the buffer is named.
    let e = point_cloud_episodes(&attached, &PointCloudConfig { num_points: 32, ..pc.clone() }, 0).unwrap_err();
    assert!(format!("{e:#}").contains("data/point_cloud"), "{e:#}");

    // Train, and resume exactly.
    let full = common::train_and_check_exact_resume(&cfg, &data, &dir.path().join("runs"), 3);
    let ca = Checkpoint::load(&full.checkpoint).unwrap();
    for k in ["obs_encoder.extractor.mlp.0.weight", "obs_encoder.extractor.final_projection.1.weight", "obs_encoder.state_mlp.2.weight", "ema.obs_encoder.extractor.mlp.6.weight"] {
        assert!(ca.tensors.contains_key(k), "{k} missing");
    }

    // The libtorch-free runtime runs DP3 (PointNet + U-Net, DDIM) to the sampler tolerance.
    let (policy, cfg2, _) = saved::load_policy(&full.checkpoint, true).unwrap();
    for precision in [Precision::F32, Precision::Bf16] {
        let native = NativePolicy::load(&full.checkpoint, &LoadOptions { precision, threads: 1, ..Default::default() }).unwrap();
        let b = 2;
        let obs = &data.obs[..b * cfg2.policy.n_obs_steps * d];
        let draws = common::chunk_draws(cfg2.policy.scheduler.num_train_timesteps + 1, b * cfg2.policy.horizon * 2, 3);
        let steps = cfg2.eval.num_inference_steps;
        let (want, want_left) = common::policy_chunk(&policy, obs, b, steps, &draws);
        let (got, got_left) = common::native_chunk(&native, obs, b, steps, &draws);
        assert_eq!(want_left, got_left);
        let bound = if precision == Precision::F32 { diffpolicy::fixtures::tol::SAMPLER } else { 5e-2 };
        let dev = diffpolicy::fixtures::check_close_f32(&format!("DP3 native {precision:?}"), &got, &want, bound).unwrap_or_else(|e| panic!("{e}"));
        println!("DP3 native {precision:?}: {dev}");
    }

    // The protocol on point clouds, from the training camera and from a moved one.
    let mut scores = Vec::new();
    for yaw in [None, Some(40.0)] {
        let mut c = cfg2.clone();
        if let Some(y) = yaw {
            let mut cam = pc.camera.clone();
            cam.yaw_deg = y;
            c.eval.camera = Some(cam);
        }
        let out = dir.path().join(format!("eval-{yaw:?}"));
        let opts = EvalOptions::from_config(&c, c.eval.episodes, Some(&out), true);
        let TaskReport::PushT(report) = evaluate_task(&policy, &c, &opts, &mut diffpolicy::diffusion::TorchNoise).unwrap() else { panic!("not a Push-T report") };
        assert_eq!(report.run.task, "pusht_point_cloud");
        assert_eq!(report.run.policy_calls, 2, "16 steps, 8 actions per chunk, both episodes in one call");
        assert_eq!(report.point_cloud.as_ref().unwrap().camera.yaw_deg, yaw.unwrap_or(pc.camera.yaw_deg));
        assert!(out.join("eval.json").exists());
        scores.push(report.episodes.iter().map(|e| e.max_reward).collect::<Vec<_>>());
    }
    assert!(scores.iter().flatten().all(|r| (0.0..=1.0).contains(r)));
}

#[test]
fn a_point_cloud_task_needs_matching_policy_settings() {
    let cfg = RunConfig::preset("pusht-dp3-cpu").unwrap();
    cfg.validate().unwrap();
    let e = cfg.clone().with_overrides(&["policy.point_cloud.num_points=128".into()]).unwrap_err().to_string();
    assert!(e.contains("task.point_cloud.num_points 256"), "{e}");
    let e = cfg.with_overrides(&["task.point_cloud.color=true".into()]).unwrap_err().to_string();
    assert!(e.contains("6 channels"), "{e}");
}
