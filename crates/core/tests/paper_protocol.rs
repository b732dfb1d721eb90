//! The paper's protocol (`diffpolicy compare --plan`): runs trained in segments up to each
//! evaluation point give the weights of an uninterrupted run, a finished point is never redone,
//! and the summary reports max / mean of the last evaluations across seeds.
use diffpolicy::jobs::paper_protocol::{self as protocol, Options, Plan};
use diffpolicy::policy::checkpoint::Checkpoint;
use diffpolicy::train::{saved, TrainOptions};

const TINY: &str = r#"["train.checkpoint_every=100", "train.log_every=5", "train.batch_size=16", "task.n_demos=12",
  "policy.unet.down_dims=[16, 32]", "policy.unet.diffusion_step_embed_dim=16", "eval.episodes=6", "eval.videos=1",
  "policy.scheduler.num_train_timesteps=10"]"#;

fn plan() -> Plan {
    let text = format!(
        "title = 'tiny'\nsteps = 12\nevaluations = 3\nlast = 2\n\
         [[row]]\nname = 'dp'\npreset = 'obstacle-tiny'\nseeds = [1, 2]\nset = {TINY}\n\
         [[row]]\nname = 'bc'\npreset = 'obstacle-tiny'\nseeds = [1]\nset = {}\nsteps = 8\n",
        TINY.replace("[\"train", "[\"policy.kind=bc_mse\", \"train")
    );
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("plan.toml");
    std::fs::write(&path, text).unwrap();
    Plan::from_file(&path).unwrap()
}

#[test]
fn segments_are_exact_points_are_never_redone_and_the_summary_has_every_row() {
    let plan = plan();
    let out = tempfile::tempdir().unwrap();
    let opts = |only: Vec<String>| Options { plan: plan.clone(), out: out.path().to_path_buf(), overrides: vec![], only, summary_only: false, quiet: true };

    // Only the first row's runs, then the whole plan: the first row is not retrained.
    let cells = protocol::run(&opts(vec!["dp".into()])).unwrap();
    assert_eq!(cells.len(), 1);
    let dp1 = protocol::run_dir(out.path(), &plan.rows[0], 1);
    let marker = dp1.join("evals/step-0000004/point.json");
    let written = std::fs::metadata(&marker).unwrap().modified().unwrap();
    let cells = protocol::run(&opts(vec![])).unwrap();
    assert_eq!(std::fs::metadata(&marker).unwrap().modified().unwrap(), written, "a finished point is not redone");
    assert_eq!(cells.iter().map(|c| c.name.as_str()).collect::<Vec<_>>(), ["dp", "bc"]);
    let (dp, bc) = (&cells[0], &cells[1]);
    assert_eq!((dp.finished.clone(), bc.finished.clone(), bc.steps), (vec![3, 3], vec![3], 8));
    assert_eq!(dp.curve.iter().map(|p| p.1).collect::<Vec<_>>(), [4, 8, 12, 4, 8, 12]);
    assert!(dp.max_success.se.is_some() && bc.max_success.se.is_none(), "two seeds give a standard error, one does not");
    assert!(dp.params > 0 && dp.latency_ms.is_finite() && bc.latency_ms.is_finite(), "size and latency of the finished runs");
    // max ≥ mean of the last 2, per seed and so on average.
    assert!(dp.max_success.mean >= dp.last_success.mean - 1e-12);
    let seed1: Vec<f64> = dp.curve.iter().filter(|p| p.0 == 1).map(|p| p.2).collect();
    let seed2: Vec<f64> = dp.curve.iter().filter(|p| p.0 == 2).map(|p| p.2).collect();
    let last2 = |v: &[f64]| (v[1] + v[2]) / 2.0;
    assert!((dp.last_success.mean - (last2(&seed1) + last2(&seed2)) / 2.0).abs() < 1e-12);
    for f in ["summary.md", "summary.json", "curves.png"] {
        assert!(out.path().join(f).exists(), "{f}");
    }
    assert!(std::fs::read_to_string(out.path().join("summary.md")).unwrap().contains("| dp |"));
    assert!(dp1.join("evals/step-0000012/eval.json").exists());

    // Latencies timed at the end of training are marked as shared; re-timed alone, they are not.
    assert!(!dp.latency_alone && std::fs::read_to_string(out.path().join("summary.md")).unwrap().contains(" ms * |"));
    let retimed = protocol::remeasure_latency(&plan, out.path(), &[], &["bc".into()]).unwrap();
    assert_eq!(retimed.iter().map(|c| c.latency_alone).collect::<Vec<_>>(), [false, true], "only the row asked for");
    assert!(retimed[1].latency_ms.is_finite() && retimed[1].latency_ms > 0.0);
    let fin: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(protocol::run_dir(out.path(), &plan.rows[1], 1).join("final.json")).unwrap()).unwrap();
    assert_eq!((fin["alone"].as_bool(), fin["cpu"].is_string()), (Some(true), true));
    assert!(protocol::remeasure_latency(&plan, out.path(), &[], &["nope".into()]).unwrap_err().to_string().contains("no row `nope`"));

    // Three segments and evaluations in between give the weights of one uninterrupted run.
    let cfg = plan.run_config(&plan.rows[0], 1, &[]).unwrap();
    let straight = out.path().join("straight");
    let outcome = diffpolicy::jobs::prepare_and_train(&cfg, &straight, &TrainOptions { quiet: true, ..Default::default() }).unwrap();
    let (a, b) = (Checkpoint::load(&outcome.checkpoint).unwrap(), Checkpoint::load(&saved::latest_path(&dp1)).unwrap());
    assert_eq!(a.tensors.keys().collect::<Vec<_>>(), b.tensors.keys().collect::<Vec<_>>());
    for (k, t) in &a.tensors {
        assert!(t.equal(&b.tensors[k]), "{k} differs between the segmented and the uninterrupted run");
    }

    // An interrupted evaluation (checkpoint at the point, no point.json) is made again, alone.
    std::fs::remove_file(dp1.join("evals/step-0000012/point.json")).unwrap();
    let cells = protocol::run(&opts(vec!["dp".into()])).unwrap();
    assert_eq!(cells[0].finished, vec![3, 3]);
    assert_eq!(cells[0].curve, dp.curve, "the evaluation made again gives the same numbers");
}

#[test]
fn a_run_past_an_unevaluated_point_is_refused_with_the_folder() {
    let plan = plan();
    let out = tempfile::tempdir().unwrap();
    let cfg = plan.run_config(&plan.rows[1], 1, &[]).unwrap();
    let dir = protocol::run_dir(out.path(), &plan.rows[1], 1);
    diffpolicy::jobs::prepare_and_train(&cfg, &dir, &TrainOptions { quiet: true, stop_at: Some(5), ..Default::default() }).unwrap();
    let opts = Options { plan, out: out.path().to_path_buf(), overrides: vec![], only: vec!["bc".into()], summary_only: false, quiet: true };
    let err = format!("{:#}", protocol::run(&opts).unwrap_err());
    assert!(err.contains("past the unevaluated point 2") && err.contains("seed-1"), "{err}");
}
