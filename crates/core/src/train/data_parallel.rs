//! Data-parallel training, as PyTorch's DistributedDataParallel does it, on c10d (see
//! `diffpolicy-distributed`): W ranks, each with `train.batch_size` = B rows of the step's
//! global batch of W·B windows.
//!
//! - Initial weights: broadcast from rank 0 before the optimizer and EMA are made.
//! - Each step: rank r takes rows `[r·B, (r+1)·B)` of the global batch
//!   ([`DataParallel::local_rows`]); its per-row draws (noise, timesteps, colour jitter) are the
//!   global draw's rows (`nn::batch_shard`); after `backward` the gradients, and the loss for
//!   the logs, are averaged across ranks in flat buckets, g = (1/W) Σ_r g_r; then clipping, AdamW
//!   and EMA run identically on every rank. So W × B steps as 1 × W·B to float round-off.
//! - Rank 0 alone writes metrics, checkpoints, plots and in-loop evaluations.
use std::time::Duration;

use anyhow::Context;
use diffpolicy_distributed::{Backend, LaunchEnv, ProcessGroup};
use tch::{Device, Tensor};

use crate::nn::optim::AdamW;

/// This process's place in a data-parallel run (world 1 without one).
pub struct DataParallel {
    group: Option<ProcessGroup>,
    rank: usize,
    world: usize,
    /// Seconds spent averaging gradients so far (waiting for the slowest rank included).
    comm_s: std::cell::Cell<f64>,
}

impl DataParallel {
    /// A single process.
    pub fn single() -> Self {
        Self { group: None, rank: 0, world: 1, comm_s: Default::default() }
    }

    /// Joins the group described by `env` (Gloo for a CPU run, NCCL for a CUDA one), failing
    /// within `timeout` when not every rank arrives.
    pub fn join(env: Option<&LaunchEnv>, device: Device, timeout: Duration) -> anyhow::Result<Self> {
        let Some(env) = env.filter(|e| e.world_size > 1) else { return Ok(Self::single()) };
        let backend = if device.is_cuda() { Backend::Nccl } else { Backend::Gloo };
        let group = ProcessGroup::new(env, backend, timeout).with_context(|| {
            format!("joining the {}-rank group at {}:{} as rank {}", env.world_size, env.master_addr, env.master_port, env.rank)
        })?;
        tracing::info!("rank {} of {} joined ({} backend)", env.rank, env.world_size, backend.name());
        Ok(Self { rank: env.rank, world: env.world_size, group: Some(group), comm_s: Default::default() })
    }

    pub fn rank(&self) -> usize {
        self.rank
    }

    pub fn world_size(&self) -> usize {
        self.world
    }

    /// Rank 0, which writes the run's files.
    pub fn is_main(&self) -> bool {
        self.rank == 0
    }

    /// The global batch size for a per-rank batch of `per_rank` rows.
    pub fn global_batch(&self, per_rank: usize) -> usize {
        per_rank * self.world
    }

    /// This rank's rows of the global batch `global`.
    pub fn local_rows<T: Clone>(&self, global: &[T]) -> Vec<T> {
        let b = global.len() / self.world;
        global[self.rank * b..(self.rank + 1) * b].to_vec()
    }

    /// Makes this thread's per-row random draws those of this rank's shard until dropped.
    pub fn shard_draws(&self) -> crate::nn::batch_shard::ShardGuard {
        crate::nn::batch_shard::enter(self.rank, self.world)
    }

    /// Copies rank 0's values into every rank's `tensors` (weights at the start).
    pub fn broadcast_from_main(&self, tensors: &[Tensor]) -> anyhow::Result<()> {
        if let Some(g) = &self.group {
            g.broadcast_bucketed(tensors, 0).context("broadcasting rank 0's weights")?;
        }
        Ok(())
    }

    /// Averages the optimizer's gradients and the step's loss across ranks; returns the mean loss.
    pub fn average_gradients(&self, opt: &AdamW, loss: &Tensor, step: usize) -> anyhow::Result<f64> {
        let Some(g) = &self.group else { return Ok(loss.f_double_value(&[])?) };
        let mut tensors = opt.gradients();
        let l = loss.detach().f_to_kind(tch::Kind::Float)?.f_reshape([1])?.copy();
        tensors.push(l.shallow_clone());
        let t0 = std::time::Instant::now();
        g.all_reduce_mean(&tensors).with_context(|| format!("averaging gradients at step {step}"))?;
        self.comm_s.set(self.comm_s.get() + t0.elapsed().as_secs_f64());
        Ok(l.f_double_value(&[0])?)
    }

    /// Seconds this process has spent averaging gradients.
    pub fn comm_seconds(&self) -> f64 {
        self.comm_s.get()
    }

    /// Fails unless every rank is at `step` (a resume must find the same checkpoint on every
    /// rank: `--out` on a filesystem all of them see).
    pub fn check_same_step(&self, step: usize) -> anyhow::Result<()> {
        let Some(g) = &self.group else { return Ok(()) };
        let t = Tensor::from_slice(&[step as i64]);
        g.broadcast(&[t.shallow_clone()], 0).context("comparing the ranks' resume steps")?;
        let main = t.f_int64_value(&[0])? as usize;
        anyhow::ensure!(
            main == step,
            "rank {} starts at step {step} but rank 0 at step {main}: every rank must read the same checkpoint (put --out on a filesystem all ranks see)",
            self.rank
        );
        Ok(())
    }
}
