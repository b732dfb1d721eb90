//! Saving and restoring a run: the policy, its EMA copy, the optimizer and the loop state in
//! one atomic checkpoint (see [`crate::policy::checkpoint`]), and loading a policy back with its
//! whole run config.
use std::path::{Path, PathBuf};

use anyhow::Context;

use crate::config::RunConfig;
use crate::data::dataset::EpisodeData;
use crate::nn::state_dict;
use crate::policy::Policy;
use crate::policy::checkpoint::{self, model_weights, Checkpoint, FORMAT};
use crate::policy::checkpoint::LoopState;
use crate::nn::ema::Ema;
use crate::nn::optim::AdamW;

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

/// Reads a checkpoint's whole run config and loop state.
pub fn read_header(ck: &Checkpoint, path: &Path) -> anyhow::Result<(RunConfig, LoopState)> {
    let header = checkpoint::read_header(ck, path)?;
    Ok((run_config(&header, path)?, header.state))
}

/// The whole run config stored in a checkpoint (validated as a run config, not only its policy).
fn run_config(header: &checkpoint::Header, path: &Path) -> anyhow::Result<RunConfig> {
    Ok(RunConfig::from_toml_str(&header.config_toml, &format!("config stored in {}", path.display()))?)
}

/// The loop state (step, elapsed time, …) of the checkpoint at `path`, without its tensors.
pub fn read_state(path: &Path) -> anyhow::Result<LoopState> {
    let ck = Checkpoint::load_metadata(path)?;
    Ok(read_header(&ck, path)?.1)
}

/// Fails unless the checkpoint at `path` was written by a run of `cfg` (the check
/// [`restore`] makes), so that a caller can refuse a resume before it changes anything.
pub fn check_resumable(path: &Path, cfg: &RunConfig) -> anyhow::Result<()> {
    let ck = Checkpoint::load_metadata(path)?;
    let (saved_cfg, _) = read_header(&ck, path)?;
    ensure_same_run(&saved_cfg, cfg, path)
}

fn ensure_same_run(saved_cfg: &RunConfig, cfg: &RunConfig, path: &Path) -> anyhow::Result<()> {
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
    Ok(())
}

/// Restores policy weights, EMA and optimizer from `path`; returns the loop state to continue from.
pub fn restore(path: &Path, cfg: &RunConfig, policy: &mut Policy, ema: &mut Ema, opt: &mut AdamW) -> anyhow::Result<LoopState> {
    let ck = Checkpoint::load(path)?;
    let (saved_cfg, state) = read_header(&ck, path)?;
    ensure_same_run(&saved_cfg, cfg, path)?;
    let model = model_weights(&ck, false);
    state_dict::load_into(policy.vs_mut(), &model, "").with_context(|| format!("checkpoint {}", path.display()))?;
    let ema_step: u64 = ck.meta("ema_step", path)?.parse().with_context(|| format!("checkpoint {}: bad ema_step", path.display()))?;
    ema.load_named(&ck.group("ema"), ema_step).map_err(|e| anyhow::anyhow!("checkpoint {}: EMA: {e}", path.display()))?;
    let optim = ck.group("optim");
    opt.load_state(&|k| optim.get(k).map(|t| t.shallow_clone()))
        .map_err(|e| anyhow::anyhow!("checkpoint {}: {e}", path.display()))?;
    Ok(state)
}

/// A policy loaded from a checkpoint for inference ([`checkpoint::load_policy`]), with the
/// run's whole config and state.
pub fn load_policy(path: &Path, prefer_ema: bool) -> anyhow::Result<(Policy, RunConfig, LoopState)> {
    let (policy, header) = checkpoint::load_policy(path, prefer_ema)?;
    let cfg = run_config(&header, path)?;
    Ok((policy, cfg, header.state))
}
