//! Run configs: presets parse, overrides apply, and bad input gets errors that name the key.
use diffpolicy::config::{PolicyKind, RunConfig, PRESETS};

#[test]
fn every_preset_parses_and_validates() {
    for (name, _) in PRESETS {
        let cfg = RunConfig::preset(name).unwrap_or_else(|e| panic!("preset {name}: {e}"));
        cfg.validate().unwrap();
        // Round trip through TOML is lossless.
        let again = RunConfig::from_toml_str(&cfg.to_toml().unwrap(), "round trip").unwrap();
        assert_eq!(cfg, again, "preset {name} does not round-trip");
    }
}

#[test]
fn overrides_apply_with_toml_values() {
    let cfg = RunConfig::preset("obstacle")
        .unwrap()
        .with_overrides(&["train.steps=123".into(), "policy.kind=bc_mse".into(), "policy.unet.down_dims=[16, 32]".into()])
        .unwrap();
    assert_eq!(cfg.train.steps, 123);
    assert_eq!(cfg.policy.kind, PolicyKind::BcMse);
    assert_eq!(cfg.policy.unet.down_dims, vec![16, 32]);
}

#[test]
fn unknown_override_key_is_named() {
    let err = RunConfig::preset("obstacle").unwrap().with_overrides(&["train.stepz=5".into()]).unwrap_err();
    let msg = err.to_string();
    assert!(msg.contains("stepz"), "{msg}");
    let err = RunConfig::preset("obstacle").unwrap().with_overrides(&["trian.steps=5".into()]).unwrap_err();
    assert!(err.to_string().contains("trian.steps"), "{err}");
}

#[test]
fn unknown_key_in_file_is_named_with_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bad.toml");
    let text = diffpolicy::config::preset_text("obstacle").unwrap().replace("batch_size = 64", "batch_size = 64\nbatchsize = 3");
    std::fs::write(&path, text).unwrap();
    let msg = RunConfig::from_file(&path).unwrap_err().to_string();
    assert!(msg.contains("batchsize") && msg.contains("bad.toml"), "{msg}");
}

#[test]
fn missing_config_file_is_named() {
    let msg = RunConfig::from_file(std::path::Path::new("/nonexistent/run.toml")).unwrap_err().to_string();
    assert!(msg.contains("/nonexistent/run.toml"), "{msg}");
}

#[test]
fn invalid_values_are_rejected_with_their_key() {
    let base = RunConfig::preset("obstacle").unwrap();
    let msg = base.clone().with_overrides(&["policy.horizon=10".into()]).unwrap_err().to_string();
    assert!(msg.contains("policy.horizon"), "{msg}");
    let msg = base.clone().with_overrides(&["policy.n_action_steps=20".into()]).unwrap_err().to_string();
    assert!(msg.contains("policy.n_action_steps"), "{msg}");
    let msg = base.clone().with_overrides(&["train.steps=many".into()]).unwrap_err().to_string();
    assert!(msg.contains("steps"), "{msg}");
    let msg = base.clone().with_overrides(&["eval.execution=\"later\"".into()]).unwrap_err().to_string();
    assert!(msg.contains("eval.execution") && msg.contains("rtc"), "{msg}");
    let ok = base.with_overrides(&["eval.execution=\"rtc\"".into(), "eval.delay_steps=3".into()]).unwrap();
    assert_eq!((ok.eval.execution().unwrap().delay, ok.eval.execution.as_str()), (3, "rtc"));
}

#[test]
fn unknown_preset_lists_the_available_ones() {
    let msg = RunConfig::preset("nope").unwrap_err().to_string();
    assert!(msg.contains("nope") && msg.contains("obstacle"), "{msg}");
}

#[test]
fn every_preset_has_a_one_sentence_summary() {
    let list = diffpolicy::config::preset_summaries();
    assert_eq!(list.len(), diffpolicy::config::PRESETS.len());
    for (name, summary) in &list {
        assert!(summary.len() > 20 && summary.ends_with('.'), "{name}: `{summary}`");
    }
    let dp3 = &list.iter().find(|(n, _)| *n == "pusht-dp3").unwrap().1;
    assert!(dp3.contains("Ze et al."), "an abbreviation does not end the sentence: {dp3}");
}

#[test]
fn task_and_lr_schedule_names_are_checked_when_parsed() {
    use diffpolicy::config::{LrScheduleKind, TaskName};
    let base = RunConfig::preset("obstacle").unwrap();
    assert_eq!(base.task.name, TaskName::Obstacle);
    let msg = base.clone().with_overrides(&["task.name=\"pushy\"".into()]).unwrap_err().to_string();
    assert!(msg.contains("pushy") && msg.contains("pusht_lowdim"), "an unknown task names itself and the known ones: {msg}");
    let msg = base.clone().with_overrides(&["train.lr_scheduler=\"cosin\"".into()]).unwrap_err().to_string();
    assert!(msg.contains("cosin") && msg.contains("constant_with_warmup"), "{msg}");
    let c = base.clone().with_overrides(&["train.lr_scheduler=\"linear\"".into()]).unwrap();
    assert_eq!(c.train.lr_scheduler, LrScheduleKind::Linear);
    let msg = base.clone().with_overrides(&["train.lr_scheduler=\"constant\"".into(), "train.lr_warmup_steps=10".into()]).unwrap_err().to_string();
    assert!(msg.contains("train.lr_warmup_steps"), "{msg}");
    // A Push-T task without its dataset names the key.
    let msg = base.with_overrides(&["task.name=\"pusht_lowdim\"".into(), "task.dataset=\"\"".into()]).unwrap_err().to_string();
    assert!(msg.contains("task.dataset"), "{msg}");
}

#[test]
fn training_hyper_parameters_that_cannot_train_are_refused_naming_the_key() {
    let base = RunConfig::preset("obstacle").unwrap();
    for (set, key) in [
        ("train.steps=0", "train.steps"),
        ("train.lr=-1.0", "train.lr"),
        ("train.lr=nan", "train.lr"),
        ("train.eps=0.0", "train.eps"),
        ("train.betas=[0.9, 1.0]", "train.betas"),
        ("train.weight_decay=-0.1", "train.weight_decay"),
        ("train.grad_clip_norm=inf", "train.grad_clip_norm"),
    ] {
        let msg = base.clone().with_overrides(&[set.into()]).unwrap_err().to_string();
        assert!(msg.contains(key), "{set}: {msg}");
    }
    // What the presets use stays accepted.
    base.with_overrides(&["train.grad_clip_norm=0.0".into(), "train.weight_decay=0.0".into(), "train.steps=1".into(), "train.lr=0.0".into()]).unwrap();
}
