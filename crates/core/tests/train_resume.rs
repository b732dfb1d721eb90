//! Training checkpoints: N steps, resume, M steps gives exactly the weights (and EMA and
//! optimizer state) of N + M uninterrupted steps; bad checkpoints get clear errors.
use std::path::Path;

use diffpolicy::config::RunConfig;
use diffpolicy::tasks::obstacle::demo_episodes;
use diffpolicy::policy::checkpoint::Checkpoint;
use diffpolicy::train::{saved, train, TrainOptions};

fn tiny() -> RunConfig {
    RunConfig::preset("obstacle-tiny")
        .unwrap()
        .with_overrides(&[
            "train.steps=24".into(),
            "train.checkpoint_every=10".into(),
            "train.log_every=5".into(),
            "train.batch_size=16".into(),
            "task.n_demos=12".into(),
            "policy.unet.down_dims=[16, 32]".into(),
            "policy.unet.diffusion_step_embed_dim=16".into(),
            "train.val_ratio=0.1".into(),
        ])
        .unwrap()
}

fn quiet(resume: bool, stop_after: Option<usize>) -> TrainOptions {
    TrainOptions { resume, quiet: true, stop_after, ..Default::default() }
}

fn max_diff(a: &Checkpoint, b: &Checkpoint) -> f64 {
    assert_eq!(a.tensors.keys().collect::<Vec<_>>(), b.tensors.keys().collect::<Vec<_>>());
    a.tensors
        .iter()
        .map(|(k, t)| {
            let u = &b.tensors[k];
            (t.to_kind(tch::Kind::Double) - u.to_kind(tch::Kind::Double)).abs().max().double_value(&[])
        })
        .fold(0.0, f64::max)
}

#[test]
fn resume_continues_exactly() {
    let cfg = tiny();
    let data = demo_episodes(&cfg.task.obstacle, cfg.task.n_demos, cfg.task.demo_seed);
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = (dir.path().join("straight"), dir.path().join("resumed"));

    let full = train(&cfg, &data, &a, &quiet(false, None)).unwrap();
    assert_eq!(full.step, 24);
    // Interrupted after 10 steps (the checkpoint), then resumed twice to the end.
    let part = train(&cfg, &data, &b, &quiet(false, Some(10))).unwrap();
    assert_eq!(part.step, 10);
    let (_, state) = saved::read_header(&Checkpoint::load(&part.checkpoint).unwrap(), &part.checkpoint).unwrap();
    assert!(state.elapsed_s > 0.0, "the checkpoint keeps the training time so far");
    let part = train(&cfg, &data, &b, &quiet(true, Some(7))).unwrap();
    assert_eq!(part.step, 17);
    let rest = train(&cfg, &data, &b, &quiet(true, None)).unwrap();
    assert_eq!(rest.step, 24);

    let ca = Checkpoint::load(&full.checkpoint).unwrap();
    let cb = Checkpoint::load(&rest.checkpoint).unwrap();
    let d = max_diff(&ca, &cb);
    assert_eq!(d, 0.0, "resumed weights differ from uninterrupted ones by {d}");
    // The optimizer state is really there (moments and step), and the EMA too.
    assert!(ca.tensors.contains_key("optim.step"));
    assert!(ca.tensors.keys().any(|k| k.starts_with("ema.model.")));
    assert!(ca.tensors.keys().any(|k| k.starts_with("normalizer.params_dict.obs.")));

    // Same metrics log, no duplicated steps.
    let steps = |p: &Path| {
        diffpolicy::train::metrics::read::<diffpolicy::train::metrics::Record>(&p.join("metrics.jsonl")).unwrap().into_iter().map(|r| (r.step, r.train_loss)).collect::<Vec<_>>()
    };
    assert_eq!(steps(&a), steps(&b));
    // Wall time goes on across both resumes: never below the first checkpoint's.
    let records = diffpolicy::train::metrics::read::<diffpolicy::train::metrics::Record>(&b.join("metrics.jsonl")).unwrap();
    for r in records.iter().filter(|r| r.step > 10) {
        assert!(r.elapsed_s >= state.elapsed_s, "step {}: elapsed_s {} restarted below the checkpoint's {}", r.step, r.elapsed_s, state.elapsed_s);
    }
    assert!(records.windows(2).all(|w| w[0].elapsed_s <= w[1].elapsed_s), "elapsed_s is not monotone across resumes");
    assert!(a.join("loss.png").exists());
}

#[test]
fn resume_with_a_different_config_is_refused() {
    let cfg = tiny();
    let data = demo_episodes(&cfg.task.obstacle, cfg.task.n_demos, cfg.task.demo_seed);
    let dir = tempfile::tempdir().unwrap();
    train(&cfg, &data, dir.path(), &quiet(false, Some(10))).unwrap();
    let other = cfg.clone().with_overrides(&["train.lr=0.5".into()]).unwrap();
    let msg = train(&other, &data, dir.path(), &quiet(true, None)).unwrap_err().to_string();
    assert!(msg.contains("config differs") && msg.contains("train.lr"), "{msg}");
    // Through the job that writes config.toml, the refusal comes first and the file is kept.
    std::fs::write(dir.path().join("config.toml"), cfg.to_toml().unwrap()).unwrap();
    let msg = diffpolicy::jobs::prepare_and_train(&other, dir.path(), &quiet(true, None)).unwrap_err().to_string();
    assert!(msg.contains("config differs"), "{msg}");
    assert_eq!(std::fs::read_to_string(dir.path().join("config.toml")).unwrap(), cfg.to_toml().unwrap(), "a refused resume left config.toml alone");
    // The thread count cannot change the numbers: a resume may change it.
    let threads = cfg.with_overrides(&["train.threads=1".into()]).unwrap();
    let out = train(&threads, &data, dir.path(), &quiet(true, Some(2))).unwrap();
    assert_eq!(out.step, 12);
}

#[test]
fn missing_and_corrupt_checkpoints_are_named() {
    let missing = Path::new("/nonexistent/latest.safetensors");
    let msg = format!("{:#}", saved::load_policy(missing, true).err().unwrap());
    assert!(msg.contains("/nonexistent/latest.safetensors"), "{msg}");

    let dir = tempfile::tempdir().unwrap();
    let corrupt = dir.path().join("corrupt.safetensors");
    std::fs::write(&corrupt, b"\x10\x00\x00\x00\x00\x00\x00\x00{not json").unwrap();
    let msg = format!("{:#}", saved::load_policy(&corrupt, true).err().unwrap());
    assert!(msg.contains("corrupt.safetensors"), "{msg}");
}

#[test]
fn checkpoint_config_shape_mismatch_is_reported() {
    let cfg = tiny();
    let data = demo_episodes(&cfg.task.obstacle, cfg.task.n_demos, cfg.task.demo_seed);
    let dir = tempfile::tempdir().unwrap();
    let out = train(&cfg, &data, dir.path(), &quiet(false, Some(1))).unwrap();
    // Rewrite the stored config with other U-Net widths: the weights no longer fit.
    let mut ck = Checkpoint::load(&out.checkpoint).unwrap();
    let other = cfg.with_overrides(&["policy.unet.down_dims=[16, 48]".into()]).unwrap();
    ck.metadata.insert("config".into(), other.to_toml().unwrap());
    let bad = dir.path().join("mismatch.safetensors");
    ck.save(&bad).unwrap();
    let msg = format!("{:#}", saved::load_policy(&bad, true).err().unwrap());
    assert!(msg.contains("shape") && msg.contains("mismatch.safetensors"), "{msg}");
}

#[test]
fn dataset_with_no_episodes_is_an_error() {
    let cfg = tiny();
    let mut data = demo_episodes(&cfg.task.obstacle, 2, 0);
    data.obs.clear();
    data.action.clear();
    data.episode_ends.clear();
    let dir = tempfile::tempdir().unwrap();
    let msg = train(&cfg, &data, dir.path(), &quiet(false, None)).unwrap_err().to_string();
    assert!(msg.contains("no episodes"), "{msg}");
}

#[test]
fn init_weights_fine_tunes_from_a_checkpoint_of_the_same_architecture() {
    use diffpolicy::policy::checkpoint::model_weights;
    let cfg = tiny();
    let data = demo_episodes(&cfg.task.obstacle, cfg.task.n_demos, cfg.task.demo_seed);
    let dir = tempfile::tempdir().unwrap();
    let base = train(&cfg, &data, &dir.path().join("base"), &quiet(false, None)).unwrap();
    // One step at learning rate 0 from the base's weights: the run holds the base's EMA weights
    // exactly, live and EMA, at step 1 of its own count.
    let init = format!("train.init_weights={:?}", base.checkpoint.display().to_string());
    let ft = cfg.clone().with_overrides(&["train.steps=1".into(), "train.lr=0".into(), init.clone()]).unwrap();
    let out = train(&ft, &data, &dir.path().join("fine-tuned"), &quiet(false, None)).unwrap();
    assert_eq!(out.step, 1);
    let (b, f) = (Checkpoint::load(&base.checkpoint).unwrap(), Checkpoint::load(&out.checkpoint).unwrap());
    let want = model_weights(&b, true);
    for got in [model_weights(&f, false), model_weights(&f, true)] {
        assert_eq!(got.keys().collect::<Vec<_>>(), want.keys().collect::<Vec<_>>());
        for (k, t) in &got {
            assert!(t.equal(&want[k]), "{k} is not the base checkpoint's EMA weight");
        }
    }
    // Without it the same run starts elsewhere (the check above can fail).
    let fresh = train(&cfg.clone().with_overrides(&["train.steps=1".into(), "train.lr=0".into()]).unwrap(), &data, &dir.path().join("fresh"), &quiet(false, None)).unwrap();
    let fresh = model_weights(&Checkpoint::load(&fresh.checkpoint).unwrap(), false);
    assert!(fresh.iter().any(|(k, t)| !t.equal(&want[k])));
    // Another architecture is refused, naming the key and the file.
    let wrong = cfg.with_overrides(&["train.steps=1".into(), "policy.unet.down_dims=[8, 16]".into(), init]).unwrap();
    let err = format!("{:#}", train(&wrong, &data, &dir.path().join("wrong"), &quiet(false, None)).unwrap_err());
    assert!(err.contains("train.init_weights") && err.contains("base"), "{err}");
    assert!(!dir.path().join("wrong/checkpoints/latest.safetensors").exists(), "a refused run writes no checkpoint");
}
