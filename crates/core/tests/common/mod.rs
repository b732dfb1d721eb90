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

/// A visuomotor policy of `cfg` with seeded fresh weights (and, for BatchNorm, non-trivial
/// running statistics), written as a checkpoint the runtime reads.
pub fn visuomotor_checkpoint(cfg: &RunConfig, obs_dim: usize, path: &std::path::Path) -> diffpolicy::policy::Policy {
    let (obs, act): (Vec<f32>, Vec<f32>) = ((0..100 * obs_dim).map(|i| (i * 37 % 101) as f32).collect(), (0..200).map(|i| (i * 13 % 51) as f32 * 3.0).collect());
    let normalizer = diffpolicy::data::normalizer::LinearNormalizer::fit_fields(&[("obs", &obs, obs_dim), ("action", &act, 2)]).unwrap();
    let _rng = diffpolicy::torch_rng_lock();
    tch::manual_seed(4);
    let mut policy = diffpolicy::policy::Policy::new(&cfg.policy, obs_dim, 2, normalizer, tch::Device::Cpu).unwrap();
    tch::no_grad(|| {
        for (name, mut t) in policy.vs_mut().variables() {
            if name.ends_with("running_var") {
                let _ = t.copy_(&(t.rand_like() + 0.5));
            } else if name.ends_with("running_mean") {
                let _ = t.copy_(&(t.randn_like() * 0.1));
            } else if t.kind() == tch::Kind::Float && (name.ends_with(".bias") || name.contains("bn") || name.contains("downsample.1")) {
                // GroupNorm's γ = 1, β = 0 and zero biases would hide a swapped affine.
                let _ = t.copy_(&(&t + t.randn_like() * 0.1));
            }
        }
    });
    let mut ck = Checkpoint::default();
    // The variables are named `model.*` already, as training saves them.
    ck.tensors.extend(policy.vs().variables());
    ck.tensors.extend(policy.normalizer().to_named_tensors());
    ck.metadata.insert("format".into(), diffpolicy::runtime::checkpoint::FORMAT.into());
    ck.metadata.insert("config".into(), cfg.to_toml().unwrap());
    ck.metadata.insert("state".into(), format!("{{\"obs_dim\": {obs_dim}, \"action_dim\": 2}}"));
    ck.save(path).unwrap();
    policy
}

/// `count` draws of `len` standard-normal values (the runtime's seeded stream): the noise both
/// engines replay in the parity tests (x_T first, then one z per stochastic step).
pub fn chunk_draws(count: usize, len: usize, seed: u64) -> Vec<Vec<f32>> {
    let mut g = diffpolicy::runtime::policy::GaussianNoise::new(seed);
    (0..count)
        .map(|_| {
            let mut v = vec![0.0f32; len];
            g.fill(&mut v);
            v
        })
        .collect()
}

/// The tensor policy's chunk (on the engine it has selected, tch unless told) for raw windows
/// `obs` (B, T_o, D_o) with `draws` replayed: its `action_pred` (B, T, D_a) flattened, and the
/// draws it left.
pub fn policy_chunk(policy: &diffpolicy::policy::Policy, obs: &[f32], b: usize, steps: usize, draws: &[Vec<f32>]) -> (Vec<f32>, usize) {
    let (h, da, to) = (policy.cfg.horizon as i64, policy.action_dim as i64, policy.cfg.n_obs_steps as i64);
    let mut replay = diffpolicy::diffusion::ReplayNoise::new(draws.iter().map(|v| tch::Tensor::from_slice(v).reshape([b as i64, h, da])).collect());
    let obs_t = tch::Tensor::from_slice(obs).reshape([b as i64, to, -1]);
    let want = policy.predict_action(&obs_t, None, steps, &mut replay).expect("tch chunk");
    (Vec::<f32>::try_from(&want.action_pred.flatten(0, -1).contiguous()).unwrap(), replay.remaining())
}

/// The native policy's chunk on the same draws: `action_pred` flattened, and the draws it left.
pub fn native_chunk(native: &diffpolicy::runtime::NativePolicy, obs: &[f32], b: usize, steps: usize, draws: &[Vec<f32>]) -> (Vec<f32>, usize) {
    let mut it = draws.iter();
    let got = native.predict_action(obs, b, steps, &mut |z: &mut [f32]| z.copy_from_slice(it.next().expect("enough draws"))).expect("native chunk");
    assert_eq!(got.action.len(), b * native.n_action_steps * native.action_dim);
    (got.action_pred, it.len())
}
