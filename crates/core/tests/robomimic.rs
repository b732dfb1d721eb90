//! Plumbing of the robomimic tasks end to end, on a tiny slice: the scripted Lift expert writes
//! two demonstrations in robomimic's hdf5 layout (Python, robosuite) → read in Rust with the
//! absolute actions turned into diffusion_policy's 10-d layout → a tiny U-Net trained for 120
//! steps with a falling loss and one in-loop evaluation → the closed-loop protocol (shortened)
//! in robosuite through the simulator bridge with two worker processes → eval.json and a GIF.
//! It checks the plumbing, not success rates. Needs the robosuite venv of
//! `scripts/setup-robomimic.sh` (the test command installs it).
use std::process::Command;

use diffpolicy::config::RunConfig;
use diffpolicy::jobs::{train_and_evaluate, TaskReport};
use diffpolicy::train::metrics::{self, EvalRecord, Record};
use diffpolicy::train::TrainOptions;

/// Two scripted Lift `ph` demonstrations (seeds 0 and 1) into `path`, through the simulator's
/// own generator.
fn record_lift_demos(path: &std::path::Path, extra: &[&str]) {
    let venv = diffpolicy::eval::robomimic::venv().expect("the robosuite venv (scripts/setup-robomimic.sh)");
    let out = Command::new(venv.join("bin/python"))
        .args(["-m", "robomimic_sim.demos", "--task", "lift", "--style", "ph", "--episodes", "2", "--seed", "0"])
        .args(extra)
        .arg("--out")
        .arg(path)
        .current_dir(diffpolicy::eval::robomimic::python_dir().unwrap())
        .env("OMP_NUM_THREADS", "1")
        .output()
        .unwrap();
    assert!(out.status.success(), "demos failed: {}", String::from_utf8_lossy(&out.stderr));
}

#[test]
fn lift_demos_train_and_evaluate_through_the_bridge() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("lift_ph.hdf5");
    record_lift_demos(&data, &[]);

    let o: Vec<String> = vec![
        format!("task.dataset=\"{}\"", data.display()),
        "task.robomimic.task=\"lift\"".into(),
        "train.steps=120".into(),
        "train.batch_size=16".into(),
        "train.log_every=20".into(),
        "train.checkpoint_every=60".into(),
        "train.lr=1e-3".into(),
        "train.lr_warmup_steps=5".into(),
        "train.val_ratio=0.0".into(),
        "train.eval_every=120".into(),
        "train.eval_episodes=2".into(),
        "train.threads=1".into(),
        "eval.episodes=3".into(),
        "eval.max_steps=16".into(),
        "eval.videos=1".into(),
        "policy.unet.down_dims=[16, 32]".into(),
        "policy.unet.diffusion_step_embed_dim=16".into(),
        "policy.scheduler.sampler=\"ddim\"".into(),
        "eval.num_inference_steps=4".into(),
    ];
    let cfg = RunConfig::preset("robomimic-lowdim-cpu").unwrap().with_overrides(&o).unwrap();
    let run = dir.path().join("run");
    let (outcome, report) = train_and_evaluate(&cfg, &run, &TrainOptions { quiet: true, ..Default::default() }).unwrap();
    assert_eq!(outcome.step, 120);
    let TaskReport::Robomimic(report) = report else { panic!("not a robomimic report") };
    assert_eq!((report.robomimic_task.as_str(), report.abs_action, report.workers), ("lift", true, 2));
    assert_eq!(report.episodes.iter().map(|e| e.seed).collect::<Vec<_>>(), [100000, 100001, 100002]);
    assert!(report.episodes.iter().all(|e| e.steps >= 1 && e.steps <= 16 && (e.success || e.steps == 16)), "{:?}", report.episodes);
    assert_eq!(report.run.policy_calls, 2, "16 steps at T_e = 8: two batched calls");
    assert!(report.env_steps_per_s > 0.0);

    let records: Vec<Record> = metrics::read(&run.join("metrics.jsonl")).unwrap();
    assert!(records.iter().all(|r| r.train_loss.is_finite()), "{records:?}");
    let (first, last) = (records[0].train_loss, records.last().unwrap().train_loss);
    assert!(last < first, "the loss did not fall: {first} → {last}");
    let evals: Vec<EvalRecord> = metrics::read(&run.join("evals.jsonl")).unwrap();
    assert_eq!(evals.iter().map(|e| (e.step, e.episodes)).collect::<Vec<_>>(), [(120, 2)], "the in-loop evaluation");
    assert!(run.join("eval/episode_seed100000.gif").is_file(), "the rollout video");
    let json: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(run.join("eval/eval.json")).unwrap()).unwrap();
    assert_eq!(json["episodes"].as_array().map(Vec::len), Some(3));
    assert!(json["cpu"].is_string() && json["success_rate"].is_number());

    // Every episode's end-effector path, from the reset to its last step, and the picture of
    // them over the demonstrations'.
    use diffpolicy::eval::eef_paths;
    let paths = eef_paths::EefPaths::read(&run.join("eval")).unwrap();
    assert_eq!(paths.task, "lift");
    for (p, e) in paths.episodes.iter().zip(&report.episodes) {
        assert_eq!((p.seed, p.success, p.arms.len()), (e.seed, e.success, 1));
        assert_eq!(p.arms[0].len(), e.steps + 1, "seed {}: a position per step and the reset's", e.seed);
        assert!(p.arms[0].iter().flatten().all(|x| x.is_finite() && x.abs() < 3.0), "{:?}", p.arms[0]);
        assert!(p.arms[0].windows(2).any(|w| w[0] != w[1]), "seed {}: the gripper never moved", e.seed);
    }
    let demos = eef_paths::demo_paths(&data, 100).unwrap();
    assert_eq!(demos.len(), 2);
    assert!(demos.iter().all(|d| d.len() == 1 && d[0].len() > 20), "{:?}", demos.iter().map(|d| d[0].len()).collect::<Vec<_>>());
    let png = dir.path().join("paths.png");
    eef_paths::plot(&png, "lift", &demos, &[("tiny".into(), paths)], 10).unwrap();
    assert!(png.is_file());

    // At most 2 episodes alive at once: waves of 2 and 1 on the same workers, every episode run.
    let (policy, mut cfg, _) = diffpolicy::train::saved::load_policy(&outcome.checkpoint, true).unwrap();
    cfg = cfg.with_overrides(&["task.robomimic.max_live_episodes=2".into()]).unwrap();
    let out = dir.path().join("waves");
    let TaskReport::Robomimic(waves) = diffpolicy::jobs::evaluate_checkpoint(&policy, &outcome.checkpoint, &out, &cfg, true).unwrap() else { panic!() };
    assert_eq!(waves.episodes.iter().map(|e| e.seed).collect::<Vec<_>>(), [100000, 100001, 100002]);
    assert!(waves.episodes.iter().all(|e| e.steps >= 1 && e.steps <= 16 && (e.success || e.steps == 16)), "{:?}", waves.episodes);
    assert_eq!(waves.run.policy_calls, 4, "two calls per wave");
    assert!(out.join("episode_seed100000.gif").is_file(), "the rollout video of the first wave");
}

/// The simulator side's own tests (`python/robomimic_sim/tests`: the worker protocol against a
/// real worker, seeded layouts, the observation keys, absolute control, a demo file's layout).
#[test]
fn the_simulator_sides_python_tests_pass() {
    let venv = diffpolicy::eval::robomimic::venv().expect("the robosuite venv (scripts/setup-robomimic.sh)");
    let out = Command::new(venv.join("bin/python"))
        .args(["-m", "unittest", "discover", "-s", "robomimic_sim/tests", "-t", "."])
        .current_dir(diffpolicy::eval::robomimic::python_dir().unwrap())
        .env("OMP_NUM_THREADS", "1")
        .output()
        .unwrap();
    let log = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success() && log.contains("OK"), "python/robomimic_sim/tests failed:\n{log}");
}

/// The image path on a tiny slice: two Lift demonstrations recorded with both cameras (84×84,
/// upright) → read in Rust as uint8 frames beside the robot state → the `robomimic-image-cpu`
/// policy (one ResNet-18 per camera) trained a few steps with a finite, falling loss → a shortened
/// closed loop with the workers rendering both cameras for the policy.
#[test]
fn lift_image_demos_train_and_evaluate_through_the_bridge() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("lift_ph_image.hdf5");
    record_lift_demos(&data, &["--images"]);

    let o: Vec<String> = vec![
        format!("task.dataset=\"{}\"", data.display()),
        "task.robomimic.task=\"lift\"".into(),
        "train.steps=30".into(),
        "train.batch_size=8".into(),
        "train.log_every=5".into(),
        "train.checkpoint_every=30".into(),
        "train.lr=1e-3".into(),
        "train.lr_warmup_steps=2".into(),
        "train.val_ratio=0.0".into(),
        "train.threads=1".into(),
        "eval.episodes=2".into(),
        "eval.max_steps=8".into(),
        "eval.videos=0".into(),
        "policy.unet.down_dims=[16, 32]".into(),
        "policy.unet.diffusion_step_embed_dim=16".into(),
        "policy.scheduler.sampler=\"ddim\"".into(),
        "eval.num_inference_steps=2".into(),
    ];
    let cfg = RunConfig::preset("robomimic-image-cpu").unwrap().with_overrides(&o).unwrap();
    let run = dir.path().join("run");
    let (outcome, report) = train_and_evaluate(&cfg, &run, &TrainOptions { quiet: true, ..Default::default() }).unwrap();
    assert_eq!(outcome.step, 30);
    let TaskReport::Robomimic(report) = report else { panic!("not a robomimic report") };
    assert_eq!(report.episodes.len(), 2);
    assert!(report.episodes.iter().all(|e| e.steps >= 1 && e.steps <= 8), "{:?}", report.episodes);
    assert_eq!(report.run.policy_calls, 1, "8 steps at T_e = 8: one batched call");

    let records: Vec<Record> = metrics::read(&run.join("metrics.jsonl")).unwrap();
    assert!(records.iter().all(|r| r.train_loss.is_finite()), "{records:?}");
    let (first, last) = (records[0].train_loss, records.last().unwrap().train_loss);
    assert!(last < first, "the loss did not fall: {first} → {last}");
}
