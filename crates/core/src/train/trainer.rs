//! The training loop, top to bottom: data → normalizer → policy → AdamW + cosine LR + EMA →
//! checkpoints, metrics, closed-loop evaluations every `eval_every` steps, and plots.
//!
//! Determinism: every random draw of step `k` (the batch, the diffusion noise and timesteps)
//! comes from generators re-seeded from `(seed, k)`, so the stream is a pure function of the
//! step. A checkpoint therefore only needs the step to resume exactly: N steps, a resume and M
//! more give the same weights as N + M uninterrupted steps.
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use crate::progress::Progress;
use tch::Device;

use crate::config::RunConfig;
use crate::data::dataset::{EpisodeData, WindowDataset};
use crate::data::normalizer::LinearNormalizer;
use crate::data::sampler;
use crate::diffusion::TorchNoise;
use crate::eval::{evaluate_task, EvalOptions};
use crate::policy::Policy;
use crate::nn::ema::Ema;
use crate::nn::lr_schedule::LrSchedule;
use crate::nn::optim::{AdamW, AdamWConfig};
use crate::train::data_parallel::DataParallel;
use crate::train::{metrics, plot, saved};
use diffpolicy_distributed::LaunchEnv;

/// Options that are not part of the run's config.
#[derive(Clone, Debug, Default)]
pub struct TrainOptions {
    /// Continue from `run_dir/checkpoints/latest.safetensors` if it exists.
    pub resume: bool,
    /// Hide the progress bar (tests).
    pub quiet: bool,
    /// Stop after this many steps in this invocation (simulates an interruption; tests).
    pub stop_after: Option<usize>,
    /// Stop when the run reaches this step (checkpointing there); training in segments.
    pub stop_at: Option<usize>,
    /// Train as one rank of a data-parallel group (see [`data_parallel`](super::data_parallel));
    /// `train.batch_size` is then the batch of each rank.
    pub distributed: Option<LaunchEnv>,
}

/// What a training run produced.
#[derive(Debug, Clone)]
pub struct TrainOutcome {
    pub step: usize,
    pub checkpoint: PathBuf,
    pub final_loss: f64,
    pub wall_s: f64,
    pub num_params: i64,
    /// Ranks in the run (1 without data parallelism).
    pub world_size: usize,
    /// Seconds this invocation spent averaging gradients across ranks (0 with one).
    pub comm_s: f64,
}

/// The step's seed: a SplitMix64 mix of the run seed and the step.
pub fn step_seed(seed: u64, step: usize) -> u64 {
    let mut z = seed.wrapping_add(0x9E37_79B9_7F4A_7C15u64.wrapping_mul(step as u64 + 1));
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Fine-tuning (`train.init_weights`): `policy`'s weights from the checkpoint at `path`, its EMA
/// copy when it has one; every tensor must match by name and shape.
fn init_weights(policy: &mut Policy, path: &Path) -> anyhow::Result<()> {
    use crate::policy::checkpoint::{model_weights, read_header, Checkpoint};
    let ck = Checkpoint::load(path).with_context(|| format!("train.init_weights = {}", path.display()))?;
    let header = read_header(&ck, path)?;
    let weights = model_weights(&ck, header.use_ema);
    crate::nn::state_dict::load_into(policy.vs_mut(), &weights, "")
        .with_context(|| format!("train.init_weights = {}: its weights do not fit this run's policy (the same architecture is needed)", path.display()))?;
    tracing::info!("initialized from {} ({} weights)", path.display(), if header.use_ema { "EMA" } else { "live" });
    Ok(())
}

/// Trains `cfg.policy` on `data`, writing into `run_dir`.
///
/// libtorch's random generator is process-global, so concurrent runs in one process would
/// interleave their draws; training holds [`crate::torch_rng_lock`] throughout.
pub fn train(cfg: &RunConfig, data: &EpisodeData, run_dir: &Path, opts: &TrainOptions) -> anyhow::Result<TrainOutcome> {
    let _rng = crate::torch_rng_lock();
    let t0 = Instant::now();
    let tc = &cfg.train;
    // A data-parallel rank takes the GPU of its local rank, as torchrun's scripts do.
    let device = match (Device::cuda_if_available(), opts.distributed.as_ref()) {
        (Device::Cuda(_), Some(env)) if env.world_size > 1 => Device::Cuda(env.local_rank),
        (d, _) => d,
    };
    let timeout = diffpolicy_distributed::process_group::timeout_from_env()?;
    let dp = DataParallel::join(opts.distributed.as_ref(), device, timeout)?;
    // Ranks on one machine share its cores: by default each takes cores / local ranks.
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let threads = match (tc.threads, opts.distributed.as_ref()) {
        (0, Some(env)) if env.world_size > 1 => (cores / env.local_world_size).max(1),
        (t, _) => t,
    };
    if let Some(env) = opts.distributed.as_ref().filter(|e| e.world_size > 1 && threads > 0) {
        if threads * env.local_world_size > cores {
            tracing::warn!("{} local ranks × train.threads={threads} exceed the {cores} cores: OpenMP threads will spin against each other", env.local_world_size);
        }
    }
    if threads > 0 {
        tch::set_num_threads(threads as i32);
    }
    let quiet = opts.quiet || !dp.is_main();
    std::fs::create_dir_all(run_dir).with_context(|| format!("cannot create run folder {}", run_dir.display()))?;
    // One trainer per folder (rank 0 holds it for a data-parallel run).
    let _lock = if dp.is_main() { Some(super::run_lock::RunLock::acquire(run_dir)?) } else { None };
    let ckpt_path = saved::latest_path(run_dir);

    // Data: normalizer over all episodes (as diffusion_policy) or the dataset's own statistics,
    // windows over the train split.
    data.validate()?;
    let normalizer = match &data.stats {
        Some(stats) => stats.clone(),
        None => LinearNormalizer::fit_fields(&[("obs", &data.obs, data.obs_dim), ("action", &data.action, data.action_dim)])?,
    };
    let val_mask = sampler::get_val_mask(data.n_episodes(), tc.val_ratio, tc.seed);
    let mut train_mask: Vec<bool> = val_mask.iter().map(|v| !v).collect();
    if tc.max_train_episodes > 0 {
        train_mask = sampler::downsample_mask(&train_mask, tc.max_train_episodes, tc.seed);
    }
    let p = &cfg.policy;
    let (pad_before, pad_after) = (p.n_obs_steps - 1, p.n_action_steps - 1);
    let windows = WindowDataset::new(data, &train_mask, p.horizon, pad_before, pad_after)?;
    let val_windows = if val_mask.iter().any(|&v| v) {
        Some(WindowDataset::new(data, &val_mask, p.horizon, pad_before, pad_after)?)
    } else {
        None
    };

    // Model, optimizer, schedule, EMA.
    tch::manual_seed(tc.seed as i64);
    let mut policy = Policy::new(p, data.obs_dim, data.action_dim, normalizer.clone(), device)?;
    policy.set_training(true);
    let resuming = opts.resume && ckpt_path.exists();
    if !resuming {
        match &tc.init_weights {
            Some(init) => init_weights(&mut policy, init)?,
            None => policy.load_pretrained()?, // a pretrained image backbone, when configured
        }
    }
    policy.attach_teacher(!resuming)?; // consistency distillation only
    dp.broadcast_from_main(&sorted_variables(policy.vs()))?;
    let adam = AdamWConfig { lr: tc.lr, betas: tc.betas, eps: tc.eps, weight_decay: tc.weight_decay };
    let mut opt = match policy.weight_decay_groups()? {
        Some(groups) => AdamW::for_var_store_with(adam, policy.vs(), |name| groups.get(name).copied().unwrap_or(true)),
        None => AdamW::for_var_store(adam, policy.vs()),
    };
    let mut ema = Ema::new(policy.vs(), tc.ema.clone())?;
    let lr_schedule = LrSchedule::new(tc.lr_scheduler, tc.lr_warmup_steps, tc.steps);
    // Wall time goes on from the checkpoint's, so a resumed run's curves share one time axis.
    let (mut step, mut pending, mut elapsed0) = (0usize, Vec::new(), 0.0);
    if resuming {
        let state = saved::restore(&ckpt_path, cfg, &mut policy, &mut ema, &mut opt)?;
        policy.after_step()?;
        (step, pending, elapsed0) = (state.step, state.pending_losses, state.elapsed_s);
        tracing::info!("resumed from {} at step {step}", ckpt_path.display());
    }
    dp.check_same_step(step)?;
    // Rank 0 alone keeps the logs (opening one rewrites it up to the resumed step).
    let mut log = dp.is_main().then(|| metrics::MetricsLog::open::<metrics::Record>(&run_dir.join("metrics.jsonl"), step)).transpose()?;
    let mut eval_log = dp.is_main().then(|| metrics::MetricsLog::open::<metrics::EvalRecord>(&run_dir.join("evals.jsonl"), step)).transpose()?;
    // In-loop evaluations run on a second copy of the network holding the EMA (or live) weights.
    let mut eval_policy = if tc.eval_every > 0 && dp.is_main() { Some(Policy::new(p, data.obs_dim, data.action_dim, normalizer, device)?) } else { None };

    let pb = Progress::new(tc.steps as u64, format!("train {:?}", p.kind), "steps", quiet);
    pb.set_position(step as u64);

    let elapsed = || elapsed0 + t0.elapsed().as_secs_f64();
    let stop = opts.stop_at.or(opts.stop_after.map(|n| step + n)).map_or(tc.steps, |s| s.min(tc.steps));
    let mut last_loss = f64::NAN;
    while step < stop {
        // One step: seeded batch and noise, loss, backward, clip, AdamW, EMA.
        let seed = step_seed(tc.seed, step);
        tch::manual_seed(seed as i64);
        let global_batch = dp.global_batch(tc.batch_size);
        let idx = dp.local_rows(&windows.batch_indices(tc.seed, step, global_batch));
        let batch = windows.batch(&idx)?.to_device(device);
        if step + 1 < stop {
            windows.prefetch(&dp.local_rows(&windows.batch_indices(tc.seed, step + 1, global_batch)));
        }
        let loss = {
            let _shard = dp.shard_draws();
            policy.compute_loss(&batch.obs, batch.images.as_ref(), &batch.action)?
        };
        opt.zero_grad();
        loss.f_backward()?;
        let l = dp.average_gradients(&opt, &loss, step)?;
        let grad_norm = if tc.grad_clip_norm > 0.0 { Some(opt.clip_grad_norm(tc.grad_clip_norm)) } else { None };
        let lr = tc.lr * lr_schedule.lr_factor(step);
        opt.step(lr);
        ema.update(policy.vs())?;
        policy.after_step()?;
        step += 1;

        anyhow::ensure!(l.is_finite(), "loss became {l} at step {step}: lower train.lr or enable train.grad_clip_norm");
        last_loss = l;
        pending.push(l);
        pb.inc(1);
        let (Some(log), Some(eval_log)) = (log.as_mut(), eval_log.as_mut()) else {
            pending.clear(); // not rank 0: no logs, checkpoints or evaluations
            continue;
        };
        if step % tc.log_every.max(1) == 0 || step == tc.steps {
            let train_loss = pending.iter().sum::<f64>() / pending.len() as f64;
            policy.set_training(false);
            let val_loss = match &val_windows {
                Some(v) => Some(validation_loss(&policy, v, tc.seed, dp.global_batch(tc.batch_size), device)?),
                None => None,
            };
            policy.set_training(true);
            log.write(&metrics::Record { step, train_loss, val_loss, lr, grad_norm, elapsed_s: elapsed() })?;
            pb.set_message(format!("loss {train_loss:.4}"));
            pending.clear();
        }
        if step % tc.checkpoint_every.max(1) == 0 || step == tc.steps {
            saved::save(&ckpt_path, cfg, &policy, &ema, &opt, saved::Progress { step, pending_losses: &pending, elapsed_s: elapsed() }, data)?;
        }
        if let Some(ep) = eval_policy.as_mut().filter(|_| step % tc.eval_every.max(1) == 0 || step == tc.steps) {
            let r = evaluate_in_loop(cfg, &policy, &ema, ep, step, elapsed(), quiet)?;
            eval_log.write(&r)?;
            pb.println(format!("step {step}: closed-loop mean score {:.3}, success {:.0}% ({} episodes)", r.mean_score, 100.0 * r.success_rate, r.episodes));
        }
    }
    pb.finish();
    if !dp.is_main() {
        let (world_size, comm_s) = (dp.world_size(), dp.comm_seconds());
        return Ok(TrainOutcome { step, checkpoint: ckpt_path, final_loss: last_loss, wall_s: t0.elapsed().as_secs_f64(), num_params: policy.num_params(), world_size, comm_s });
    }
    if step < tc.steps {
        saved::save(&ckpt_path, cfg, &policy, &ema, &opt, saved::Progress { step, pending_losses: &pending, elapsed_s: elapsed() }, data)?;
    }
    let records = metrics::read(&run_dir.join("metrics.jsonl"))?;
    plot::loss_curve(&run_dir.join("loss.png"), &records, &format!("{} policy on {}", p.kind.name(), cfg.task.name))?;
    let evals: Vec<metrics::EvalRecord> = metrics::read(&run_dir.join("evals.jsonl"))?;
    plot::score_curve(&run_dir.join("score.png"), &evals, &format!("{} policy on {}: closed-loop score", p.kind.name(), cfg.task.name))?;
    Ok(TrainOutcome {
        step,
        checkpoint: ckpt_path,
        final_loss: last_loss,
        wall_s: t0.elapsed().as_secs_f64(),
        num_params: policy.num_params(),
        world_size: dp.world_size(),
        comm_s: dp.comm_seconds(),
    })
}

/// The store's variables sorted by name: the same order on every rank.
fn sorted_variables(vs: &tch::nn::VarStore) -> Vec<tch::Tensor> {
    let mut named: Vec<(String, tch::Tensor)> = vs.variables().into_iter().collect();
    named.sort_by(|a, b| a.0.cmp(&b.0));
    named.into_iter().map(|(_, t)| t).collect()
}

/// Mean loss over a fixed, seeded set of validation windows (at most 4 batches).
fn validation_loss(policy: &Policy, v: &WindowDataset, seed: u64, batch_size: usize, device: Device) -> anyhow::Result<f64> {
    let _guard = tch::no_grad_guard();
    let n_batches = (v.len() / batch_size).clamp(1, 4);
    let mut total = 0.0;
    for k in 0..n_batches {
        tch::manual_seed(step_seed(seed ^ 0x7661_6c00, k) as i64);
        let idx = v.batch_indices(seed, k, batch_size.min(v.len()));
        let batch = v.batch(&idx)?.to_device(device);
        total += policy.compute_loss(&batch.obs, batch.images.as_ref(), &batch.action)?.double_value(&[]);
    }
    // The training generator is re-seeded every step, so this draw does not disturb it.
    Ok(total / n_batches as f64)
}

/// One closed-loop evaluation with `cfg.eval`'s protocol (`train.eval_episodes` episodes), on
/// the EMA weights when the run uses EMA, copied into `eval_policy`. It draws from libtorch's
/// generator after seeding it with `eval.seed`; training re-seeds every step, so its stream is
/// unchanged and a resumed run evaluates identically.
fn evaluate_in_loop(
    cfg: &RunConfig,
    policy: &Policy,
    ema: &Ema,
    eval_policy: &mut Policy,
    step: usize,
    elapsed_s: f64,
    quiet: bool,
) -> anyhow::Result<metrics::EvalRecord> {
    let t0 = Instant::now();
    if cfg.train.use_ema {
        ema.copy_to(eval_policy.vs_mut())?;
    } else {
        eval_policy.vs_mut().copy(policy.vs())?;
    }
    eval_policy.set_training(false);
    let episodes = if cfg.train.eval_episodes > 0 { cfg.train.eval_episodes } else { cfg.eval.episodes };
    let mut opts = EvalOptions::from_config(cfg, episodes, None, quiet);
    opts.title = format!("@{step}");
    tch::manual_seed(cfg.eval.seed as i64);
    let score = evaluate_task(eval_policy, cfg, &opts, &mut TorchNoise)?.score();
    Ok(metrics::EvalRecord {
        step,
        mean_score: score.mean_score,
        success_rate: score.success_rate,
        episodes,
        eval_s: t0.elapsed().as_secs_f64(),
        elapsed_s,
    })
}
