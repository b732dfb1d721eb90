//! Helpers shared by the integration tests (each test binary uses some of them).
#![allow(dead_code)]
use diffpolicy::config::RunConfig;
use diffpolicy::data::EpisodeData;
use diffpolicy::policy::checkpoint::Checkpoint;
use diffpolicy::train::{train, TrainOptions, TrainOutcome};

/// Trains `cfg` straight through in `dir/straight`, and in `dir/resumed` stopped after
/// `stop_after` steps then resumed; asserts that both end at `cfg.train.steps` with a finite loss
/// and bit-identical checkpoints (same tensors, same values). Returns the straight run.
pub fn train_and_check_exact_resume(cfg: &RunConfig, data: &EpisodeData, dir: &std::path::Path, stop_after: usize) -> TrainOutcome {
    let quiet = |resume, stop_after| TrainOptions { resume, quiet: true, stop_after, ..Default::default() };
    let full = train(cfg, data, &dir.join("straight"), &quiet(false, None)).unwrap();
    assert_eq!(full.step, cfg.train.steps);
    assert!(full.final_loss.is_finite());
    train(cfg, data, &dir.join("resumed"), &quiet(false, Some(stop_after))).unwrap();
    let rest = train(cfg, data, &dir.join("resumed"), &quiet(true, None)).unwrap();
    let (ca, cb) = (Checkpoint::load(&full.checkpoint).unwrap(), Checkpoint::load(&rest.checkpoint).unwrap());
    assert_eq!(ca.tensors.keys().collect::<Vec<_>>(), cb.tensors.keys().collect::<Vec<_>>());
    for (k, t) in &ca.tensors {
        assert!(t.equal(&cb.tensors[k]), "{k} differs after resume (every random draw must replay exactly)");
    }
    full
}

/// A Push-T preset shrunk for plumbing tests on `dataset`: 6 steps of batch 4 (checkpoint at 3),
/// a 16/32 U-Net, 2 evaluation episodes of 16 steps; then `extra` overrides.
pub fn tiny_pusht(preset: &str, dataset: &std::path::Path, extra: &[&str]) -> RunConfig {
    let mut o: Vec<String> = vec![format!("task.dataset=\"{}\"", dataset.display())];
    for s in [
        "train.steps=6",
        "train.batch_size=4",
        "train.log_every=3",
        "train.checkpoint_every=3",
        "train.threads=1",
        "train.lr_warmup_steps=1",
        "policy.unet.down_dims=[16, 32]",
        "policy.unet.diffusion_step_embed_dim=16",
        "eval.episodes=2",
        "eval.max_steps=16",
    ]
    .iter()
    .chain(extra)
    {
        o.push(s.to_string());
    }
    RunConfig::preset(preset).unwrap().with_overrides(&o).unwrap()
}

/// The weights of a reference checkpoint stored as a delta (`tests/data/*/{sources.json,
/// delta.safetensors}`, written by `python/make_two_camera_fixture.py` and
/// `python/make_dp_hybrid_fixture.py`): each key of `sources.json` names where its tensor is:
/// `"delta"` (stored under its own key), `"delta:KEY"` (a duplicate of the stored KEY), or a key of
/// `base`, the one-camera LeRobot fixture's weights.
pub fn weights_from_sources(data: &std::path::Path, base: &std::collections::BTreeMap<String, tch::Tensor>) -> std::collections::BTreeMap<String, tch::Tensor> {
    let delta = diffpolicy::nn::read_safetensors(data.join("delta.safetensors")).unwrap();
    let text = std::fs::read_to_string(data.join("sources.json")).unwrap_or_else(|e| panic!("{}: {e}", data.display()));
    let sources: std::collections::BTreeMap<String, String> = serde_json::from_str(&text).unwrap();
    sources
        .iter()
        .map(|(k, src)| {
            let t = match src.strip_prefix("delta") {
                Some("") => &delta[k],
                Some(dup) => &delta[dup.trim_start_matches(':')],
                None => &base[src],
            };
            (k.clone(), t.shallow_clone())
        })
        .collect()
}
