//! Plumbing of the keypoint Push-T comparison end to end, for each of the four policies: the
//! shared zarr → 20-d keypoint windows → a tiny network trained for a few hundred steps with
//! in-loop evaluation → the 300-step protocol (shortened) on our environment → eval.json,
//! evals.jsonl, plots and GIFs. It checks the plumbing, not success rates.
use diffpolicy::config::RunConfig;
use diffpolicy::jobs::{train_and_evaluate, TaskReport};
use diffpolicy::train::metrics::{self, EvalRecord, Record};
use diffpolicy::train::TrainOptions;

/// Trains `preset`, shrunk by `overrides`, on 12 training episodes and evaluates 3 episodes.
fn plumbing(preset: &str, overrides: &[&str], calls_per_24_steps: usize) -> tempfile::TempDir {
    let zarr = diffpolicy::fixtures::shared_data_dir().join("pusht_expert_v0.zarr");
    assert!(zarr.is_dir(), "{} is missing", zarr.display());
    let mut all: Vec<String> = vec![
        format!("task.dataset=\"{}\"", zarr.display()),
        "train.steps=200".into(),
        "train.batch_size=32".into(),
        "train.max_train_episodes=12".into(),
        "train.log_every=20".into(),
        "train.checkpoint_every=100".into(),
        "train.lr=1e-3".into(),
        "train.lr_warmup_steps=5".into(),
        "train.eval_every=100".into(),
        "train.eval_episodes=2".into(),
        "eval.episodes=3".into(),
        "eval.max_steps=24".into(),
        "eval.videos=1".into(),
        "train.threads=1".into(),
    ];
    all.extend(overrides.iter().map(|s| s.to_string()));
    let cfg = RunConfig::preset(preset).unwrap().with_overrides(&all).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let (outcome, report) = train_and_evaluate(&cfg, dir.path(), &TrainOptions { quiet: true, ..Default::default() }).unwrap();
    assert_eq!(outcome.step, 200);
    let TaskReport::PushT(report) = report else { panic!("{preset}: not a Push-T report") };
    assert_eq!(report.run.n_episodes, 3);
    assert_eq!(report.run.policy_kind, cfg.policy.kind.name());
    assert!(report.episodes.iter().all(|e| (0.0..=1.0).contains(&e.max_reward) && e.steps == 24), "{preset}: {:?}", report.episodes);
    assert_eq!(report.run.policy_calls, calls_per_24_steps, "{preset}: batched policy calls in 24 steps");
    assert!(report.run.policy_s > 0.0 && report.run.policy_s <= report.run.wall_s);

    let records: Vec<Record> = metrics::read(&dir.path().join("metrics.jsonl")).unwrap();
    assert_eq!(records.len(), 10, "{preset}: one record per 20 steps");
    assert!(records.iter().all(|r| r.train_loss.is_finite() && r.val_loss.is_some_and(f64::is_finite)), "{preset}: {records:?}");
    let (first, last) = (records[0].train_loss, records.last().unwrap().train_loss);
    assert!(last < first, "{preset}: loss did not fall: {first} → {last}");
    let evals: Vec<EvalRecord> = metrics::read(&dir.path().join("evals.jsonl")).unwrap();
    assert_eq!(evals.iter().map(|e| e.step).collect::<Vec<_>>(), vec![100, 200], "{preset}: in-loop evaluations");
    assert!(evals.iter().all(|e| (0.0..=1.0).contains(&e.mean_score) && e.episodes == 2));
    for f in ["loss.png", "score.png", "eval/episode_seed100000.gif", "checkpoints/latest.safetensors"] {
        assert!(dir.path().join(f).exists(), "{preset}: {f} missing");
    }

    let json: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dir.path().join("eval/eval.json")).unwrap()).unwrap();
    assert_eq!(json["episodes"].as_array().unwrap().len(), 3);
    assert_eq!(json["episodes"][0]["seed"], 100000);
    assert!(json["config_hash"].is_string() && json["checkpoint"].is_string() && json["mean_score"].is_number());
    dir
}

#[test]
fn diffusion_policy_plumbing() {
    let net = ["policy.unet.down_dims=[16, 32]", "policy.unet.diffusion_step_embed_dim=16", "policy.scheduler.sampler=\"ddim\"", "eval.num_inference_steps=4"];
    let _ = plumbing("pusht-dp-cpu", &net, 3); // 24 steps at T_e = 8
}

#[test]
fn diffusion_transformer_plumbing() {
    let net = ["policy.transformer.n_layer=1", "policy.transformer.n_emb=32", "policy.scheduler.sampler=\"ddim\"", "eval.num_inference_steps=4", "train.lr_warmup_steps=5"];
    let _ = plumbing("pusht-dpt-cpu", &net, 3);
}

#[test]
fn edm_teacher_and_consistency_student_plumbing() {
    let net = ["policy.unet.down_dims=[16, 32]", "policy.unet.diffusion_step_embed_dim=16", "eval.num_inference_steps=4"];
    let teacher = plumbing("pusht-edm-cpu", &net, 3);
    let ckpt = teacher.path().join("checkpoints/latest.safetensors");
    let from = format!("policy.consistency.teacher_checkpoint=\"{}\"", ckpt.display());
    let student = ["policy.unet.down_dims=[16, 32]", "policy.unet.diffusion_step_embed_dim=16", "eval.num_inference_steps=0", from.as_str()];
    plumbing("pusht-cp-cpu", &student, 3);
}

#[test]
fn bc_mse_plumbing() {
    let _ = plumbing("pusht-bc-cpu", &["policy.unet.down_dims=[16, 32]", "policy.unet.diffusion_step_embed_dim=16"], 3);
}

#[test]
fn lstm_gmm_plumbing() {
    let _ = plumbing("pusht-lstm-gmm-cpu", &["policy.lstm_gmm.rnn_hidden_dim=32", "train.lr_warmup_steps=0"], 24); // one step per call
}

#[test]
fn ibc_plumbing() {
    let net = ["policy.ibc.hidden_dim=64", "policy.ibc.train_n_neg=32", "policy.ibc.pred_n_samples=32"];
    let _ = plumbing("pusht-ibc-cpu", &net, 24);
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
