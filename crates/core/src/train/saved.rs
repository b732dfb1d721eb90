//! Saving and restoring a run: the policy, its EMA copy, the optimizer and the loop state in
//! one atomic checkpoint (see [`super::checkpoint`]), and loading a policy back for inference.
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::Context;
use serde::{Deserialize, Serialize};

use crate::config::RunConfig;
use crate::data::dataset::EpisodeData;
use crate::data::normalizer::LinearNormalizer;
use crate::nn::state_dict;
use crate::policy::Policy;
use crate::train::checkpoint::{Checkpoint, CheckpointError, FORMAT};
use crate::train::ema::Ema;
use crate::train::optim::AdamW;

/// The loop state stored beside the tensors.
#[derive(Serialize, Deserialize, Clone, Debug)]
pub struct LoopState {
    pub step: usize,
    pub seed: u64,
    pub obs_dim: usize,
    pub action_dim: usize,
    pub data_origin: String,
    pub n_episodes: usize,
    /// How the random streams are derived: they are re-seeded from (seed, step) every step.
    pub rng: String,
    /// Losses of the steps since the last metrics record (so a resumed run logs the same means).
    #[serde(default)]
    pub pending_losses: Vec<f64>,
    /// Seconds of training (this run and every run it resumed) up to this checkpoint, so that a
    /// resumed run's `elapsed_s` goes on from where it stopped. Older checkpoints: 0.
    #[serde(default)]
    pub elapsed_s: f64,
}

/// Where the loop is: written into each checkpoint beside the tensors.
#[derive(Clone, Copy, Debug)]
pub struct Progress<'a> {
    pub step: usize,
    /// Losses of the steps since the last metrics record.
    pub pending_losses: &'a [f64],
    /// Seconds of training so far, across resumes.
    pub elapsed_s: f64,
}

/// `run_dir/checkpoints/latest.safetensors`.
pub fn latest_path(run_dir: &Path) -> PathBuf {
    run_dir.join("checkpoints").join("latest.safetensors")
}

/// Writes the whole training state atomically.
pub fn save(
    path: &Path,
    cfg: &RunConfig,
    policy: &Policy,
    ema: &Ema,
    opt: &AdamW,
    progress: Progress,
    data: &EpisodeData,
) -> anyhow::Result<()> {
    let mut ck = Checkpoint::default();
    ck.tensors.extend(policy.vs().variables());
    ck.tensors.extend(policy.normalizer().to_named_tensors());
    ck.insert_group("ema", ema.named_tensors());
    ck.insert_group("optim", opt.state_tensors());
    let state = LoopState {
        step: progress.step,
        seed: cfg.train.seed,
        obs_dim: policy.obs_dim,
        action_dim: policy.action_dim,
        data_origin: data.origin.clone(),
        n_episodes: data.n_episodes(),
        rng: "torch and batch generators re-seeded from step_seed(seed, step) every step".into(),
        pending_losses: progress.pending_losses.to_vec(),
        elapsed_s: progress.elapsed_s,
    };
    ck.metadata.insert("format".into(), FORMAT.into());
    ck.metadata.insert("config".into(), cfg.to_toml()?);
    ck.metadata.insert("state".into(), serde_json::to_string(&state)?);
    ck.metadata.insert("ema_step".into(), ema.num_updates().to_string());
    ck.save(path)?;
    Ok(())
}

/// Reads a checkpoint's config and loop state.
pub fn read_header(ck: &Checkpoint, path: &Path) -> anyhow::Result<(RunConfig, LoopState)> {
    let format = ck.meta("format", path)?;
    if format != FORMAT {
        return Err(CheckpointError::Content {
            path: path.display().to_string(),
            message: format!("format `{format}` is not `{FORMAT}`"),
        }
        .into());
    }
    let cfg = RunConfig::from_toml_str(ck.meta("config", path)?, &format!("config stored in {}", path.display()))?;
    let state: LoopState = serde_json::from_str(ck.meta("state", path)?)
        .with_context(|| format!("checkpoint {}: metadata `state` is not valid", path.display()))?;
    Ok((cfg, state))
}

/// Restores policy weights, EMA and optimizer from `path`; returns the loop state to continue from.
pub fn restore(path: &Path, cfg: &RunConfig, policy: &mut Policy, ema: &mut Ema, opt: &mut AdamW) -> anyhow::Result<LoopState> {
    let ck = Checkpoint::load(path)?;
    let (saved_cfg, state) = read_header(&ck, path)?;
    // Threads and how video is loaded may change between sessions: they leave the numbers alone.
    if saved_cfg.results_relevant() != cfg.results_relevant() {
        anyhow::bail!(
            "cannot resume from {}: its config differs from this run's in {} (hash {} vs {}); resume with the same config, or start a new run folder",
            path.display(),
            saved_cfg.differing_keys(cfg)?.join(", "),
            saved_cfg.hash()?,
            cfg.hash()?
        );
    }
    let model = model_weights(&ck, false);
    state_dict::load_into(policy.vs_mut(), &model, "").with_context(|| format!("checkpoint {}", path.display()))?;
    let ema_step: u64 = ck.meta("ema_step", path)?.parse().with_context(|| format!("checkpoint {}: bad ema_step", path.display()))?;
    ema.load_named(&ck.group("ema"), ema_step).map_err(|e| anyhow::anyhow!("checkpoint {}: EMA: {e}", path.display()))?;
    let optim = ck.group("optim");
    opt.load_state(&|k| optim.get(k).map(|t| t.shallow_clone()))
        .map_err(|e| anyhow::anyhow!("checkpoint {}: {e}", path.display()))?;
    Ok(state)
}

/// A policy loaded from a checkpoint for inference, with its EMA weights when the run used
/// EMA (and `prefer_ema`), and the run's config and state.
pub fn load_policy(path: &Path, prefer_ema: bool) -> anyhow::Result<(Policy, RunConfig, LoopState)> {
    // Building draws initial weights from libtorch's global generator: hold the lock so that a
    // concurrent training run in this process keeps its random stream.
    let _rng = crate::torch_rng_lock();
    load_policy_holding_rng_lock(path, prefer_ema)
}

/// [`load_policy`] for a caller that already holds [`crate::torch_rng_lock`] (the trainer,
/// loading a distillation teacher); the lock is not re-entrant.
pub fn load_policy_holding_rng_lock(path: &Path, prefer_ema: bool) -> anyhow::Result<(Policy, RunConfig, LoopState)> {
    let ck = Checkpoint::load(path)?;
    let (cfg, state) = read_header(&ck, path)?;
    let normalizer = LinearNormalizer::from_named_tensors(&ck.tensors)
        .map_err(|e| anyhow::anyhow!("checkpoint {}: normalizer: {e}", path.display()))?;
    let mut policy = Policy::new(&cfg.policy, state.obs_dim, state.action_dim, normalizer, tch::Device::cuda_if_available())?;
    policy.set_training(false);
    let model = model_weights(&ck, prefer_ema && cfg.train.use_ema);
    state_dict::load_into(policy.vs_mut(), &model, "").with_context(|| format!("checkpoint {}", path.display()))?;
    Ok((policy, cfg, state))
}

/// Whether a checkpoint tensor is one of the policy's live weights: every tensor outside the
/// `ema.`, `optim.` and `normalizer.` groups.
pub fn is_policy_weight(name: &str) -> bool {
    !["ema.", "optim.", "normalizer."].iter().any(|p| name.starts_with(p))
}

/// The policy's weights by variable name: the EMA copy (`ema.*`, prefix removed), or the
/// live weights ([`is_policy_weight`]).
fn model_weights(ck: &Checkpoint, ema: bool) -> BTreeMap<String, tch::Tensor> {
    if ema {
        return ck.group("ema");
    }
    ck.tensors
        .iter()
        .filter(|(k, _)| is_policy_weight(k))
        .map(|(k, t)| (k.clone(), t.shallow_clone()))
        .collect()
}
