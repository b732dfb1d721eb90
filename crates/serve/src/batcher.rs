//! The model thread and its bounded request queue.
//!
//! libtorch calls block, so the policy lives on one OS thread. Handlers hand it a
//! [`ChunkRequest`] through a bounded channel (a full queue is RESOURCE_EXHAUSTED, never
//! unbounded memory) and await the reply. The thread takes the first waiting request, every
//! request already queued behind it, and, while more requests are being received by the
//! handlers, waits up to `batch_wait` for them; then it stacks the windows into one batch
//! (≤ `max_batch`) and makes one network call.
//!
//! Each request carries its own seed: the noise of item i is drawn from its own ChaCha stream,
//! so a seeded request gets the same actions alone or in any batch. Batches are padded to a
//! power of two ([`padded_batch`]) so that the network sees few distinct shapes.
use std::collections::BTreeMap;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, RecvTimeoutError, SyncSender, TrySendError};
use std::sync::Arc;
use std::time::{Duration, Instant};

use diffpolicy_nn::diffusion::{DiffusionError, GuideMode, NoiseSource};
use diffpolicy_interop::{LoadedPolicy, PolicySpec};
use diffpolicy_policy::policy::diffusion::Continuation;
use diffpolicy_policy::policy::sampling::Sampling;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use tch::{Device, Kind, Tensor};
use tokio::sync::oneshot;
use tonic::Status;

use crate::config::ServeConfig;

/// One window to predict from.
pub struct ChunkRequest {
    /// Each feature's window, (T_o, …), raw.
    pub inputs: BTreeMap<String, Tensor>,
    /// Seeds this item's noise.
    pub seed: u64,
    /// This item's x_T, (horizon·Da) values, when the request brings it.
    pub initial_noise: Option<Vec<f32>>,
    /// The chunk this one continues (real-time chunking), if any.
    pub continuation: Option<Continue>,
    reply: oneshot::Sender<Result<ChunkReply, Status>>,
}

/// What a real-time-chunking request continues: the session's chunk being executed
/// (`Policy::predict_action_continuing`; the shift is the policy's n_action_steps).
#[derive(Debug, Clone, PartialEq)]
pub struct Continue {
    /// The chunk's whole horizon, (horizon·Da) values, raw.
    pub prev: Vec<f32>,
    /// Its actions executed while this chunk is sampled (frozen), ≥ 1.
    pub delay: usize,
    pub mode: GuideMode,
}

/// A submitted request's answer, to await now or later.
pub type PendingChunk = oneshot::Receiver<Result<ChunkReply, Status>>;

/// One window's prediction.
#[derive(Debug, Clone)]
pub struct ChunkReply {
    /// (n_action_steps, Da), row-major, raw.
    pub action: Vec<f32>,
    /// (horizon, Da), row-major, raw.
    pub action_pred: Vec<f32>,
    /// How many requests the network call served.
    pub batch_size: usize,
    /// How long the call took, in microseconds.
    pub compute_us: u64,
}

/// What the model thread reports once it has loaded the checkpoint.
#[derive(Debug, Clone)]
pub struct Loaded {
    pub spec: PolicySpec,
    /// Why the policy's chunks cannot be continued (real-time chunking), if they cannot.
    pub continuation_unsupported: Option<String>,
    /// The longest prefix the policy was trained to continue (`rtc-trained`; 0: none).
    pub prefix_trained_delay: usize,
}

/// The handlers' side of the model thread.
pub struct Batcher {
    tx: SyncSender<ChunkRequest>,
    max_queue: usize,
    /// Requests being received by handlers (entered, not yet answered): the model thread waits
    /// for them to join a batch.
    pub in_flight: Arc<AtomicUsize>,
    next_seed: AtomicU64,
    base_seed: u64,
}

impl Batcher {
    /// Loads the checkpoint on a new model thread and starts serving it.
    ///
    /// # Errors
    /// The checkpoint cannot be loaded, or `cfg.sampler` does not apply to it.
    pub fn start(cfg: &ServeConfig) -> anyhow::Result<(Self, Loaded)> {
        let (tx, rx) = sync_channel::<ChunkRequest>(cfg.max_queue);
        let (ready_tx, ready_rx) = sync_channel::<anyhow::Result<Loaded>>(1);
        let in_flight = Arc::new(AtomicUsize::new(0));
        let worker = Worker { max_batch: cfg.max_batch.max(1), batch_wait: cfg.batch_wait, in_flight: in_flight.clone() };
        let cfg2 = cfg.clone();
        std::thread::Builder::new().name("diffpolicy-model".into()).spawn(move || {
            if let Some(n) = cfg2.threads {
                tch::set_num_threads(n as i32);
            }
            match load(&cfg2) {
                Ok(policy) => {
                    let _ = ready_tx.send(Ok(Loaded { spec: policy.spec().clone(), continuation_unsupported: policy.continuation_support().err(), prefix_trained_delay: policy.prefix_trained_delay() }));
                    worker.run(&policy, &rx);
                }
                Err(e) => {
                    let _ = ready_tx.send(Err(e));
                }
            }
        })?;
        let loaded = ready_rx.recv().map_err(|_| anyhow::anyhow!("the model thread stopped while loading"))??;
        Ok((Self { tx, max_queue: cfg.max_queue, in_flight, next_seed: AtomicU64::new(0), base_seed: cfg.seed }, loaded))
    }

    /// A seed for a request that brings none: the server's seed and a counter, mixed.
    pub fn fresh_seed(&self) -> u64 {
        splitmix64(self.base_seed ^ splitmix64(self.next_seed.fetch_add(1, Ordering::Relaxed)))
    }

    /// Predicts from one window (each feature (T_o, …)).
    ///
    /// # Errors
    /// As [`Self::submit`], and INTERNAL when the network call fails.
    pub async fn predict(&self, inputs: BTreeMap<String, Tensor>, seed: u64, initial_noise: Option<Vec<f32>>) -> Result<ChunkReply, Status> {
        Self::answer(self.submit(inputs, seed, initial_noise, None)?).await
    }

    /// Queues one window (each feature (T_o, …)) for the model thread without waiting for it:
    /// the answer comes through the returned receiver ([`Self::answer`]).
    ///
    /// # Errors
    /// RESOURCE_EXHAUSTED when `max_queue` requests already wait; UNAVAILABLE when the model
    /// thread has stopped.
    pub fn submit(&self, inputs: BTreeMap<String, Tensor>, seed: u64, initial_noise: Option<Vec<f32>>, continuation: Option<Continue>) -> Result<PendingChunk, Status> {
        let (reply, rx) = oneshot::channel();
        match self.tx.try_send(ChunkRequest { inputs, seed, initial_noise, continuation, reply }) {
            Ok(()) => Ok(rx),
            Err(TrySendError::Full(_)) => Err(Status::resource_exhausted(format!(
                "server busy: {} requests already wait for the model (--max-queue); retry later",
                self.max_queue
            ))),
            Err(TrySendError::Disconnected(_)) => Err(Status::unavailable("the model thread has stopped")),
        }
    }

    /// Waits for a submitted request's answer.
    ///
    /// # Errors
    /// UNAVAILABLE when the model thread dropped the request; INTERNAL when the call failed.
    pub async fn answer(pending: PendingChunk) -> Result<ChunkReply, Status> {
        pending.await.map_err(|_| Status::unavailable("the model thread dropped the request"))?
    }
}

fn load(cfg: &ServeConfig) -> anyhow::Result<LoadedPolicy> {
    let mut policy = LoadedPolicy::load_on(&cfg.checkpoint, Device::cuda_if_available(), cfg.num_inference_steps, &cfg.runtime)?;
    tracing::info!("inference on the {}", policy.engine());
    if let Some(name) = &cfg.sampler {
        let s = Sampling::parse(name)?;
        let configured = policy.spec().num_inference_steps;
        let p = policy
            .diffpolicy_mut()
            .ok_or_else(|| anyhow::anyhow!("--sampler applies to diffpolicy checkpoints; use --steps for {}", cfg.checkpoint.display()))?;
        let steps = p.apply_sampling(&s, configured)?;
        let description = format!("{} with {}", p.cfg.method_name(), s.name());
        policy.set_sampling(cfg.num_inference_steps.unwrap_or(steps), description);
    }
    Ok(policy)
}

struct Worker {
    max_batch: usize,
    batch_wait: Duration,
    in_flight: Arc<AtomicUsize>,
}

impl Worker {
    fn run(&self, policy: &LoadedPolicy, rx: &Receiver<ChunkRequest>) {
        while let Ok(first) = rx.recv() {
            let mut batch = vec![first];
            let deadline = Instant::now() + self.batch_wait;
            while batch.len() < self.max_batch {
                if let Ok(r) = rx.try_recv() {
                    batch.push(r);
                    continue;
                }
                // Nobody else is being received: run now rather than wait for nothing.
                let now = Instant::now();
                if self.in_flight.load(Ordering::Acquire) <= batch.len() || now >= deadline {
                    break;
                }
                match rx.recv_timeout((deadline - now).min(Duration::from_micros(100))) {
                    Ok(r) => batch.push(r),
                    Err(RecvTimeoutError::Timeout) => {}
                    Err(RecvTimeoutError::Disconnected) => break,
                }
            }
            // Requests whose caller went away need no work.
            batch.retain(|r| !r.reply.is_closed());
            if batch.is_empty() {
                continue;
            }
            // One network call per kind of request: free samples, and continuations of each
            // (delay, guidance) (a call guides every row the same way).
            let mut groups: Vec<Vec<ChunkRequest>> = Vec::new();
            for r in batch {
                let key = |r: &ChunkRequest| r.continuation.as_ref().map(|c| (c.delay, c.mode));
                match groups.iter_mut().find(|g| key(&g[0]) == key(&r)) {
                    Some(g) => g.push(r),
                    None => groups.push(vec![r]),
                }
            }
            for group in groups {
                self.call(policy, group);
            }
        }
    }

    /// One network call over `batch`, answering each request.
    fn call(&self, policy: &LoadedPolicy, batch: Vec<ChunkRequest>) {
        let t0 = Instant::now();
        // A panic inside the call (a bug, not bad input: inputs are checked before) fails
        // this batch's requests only; the model thread goes on serving.
        let result = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| predict_batch(policy, &batch, self.max_batch)))
            .unwrap_or_else(|p| {
                let msg = p.downcast_ref::<String>().cloned().or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string())).unwrap_or_default();
                Err(anyhow::anyhow!("internal panic: {msg}"))
            });
        let compute_us = t0.elapsed().as_micros() as u64;
        let n = batch.len();
        match result {
            Ok(replies) => {
                for (r, (action, action_pred)) in batch.into_iter().zip(replies) {
                    let _ = r.reply.send(Ok(ChunkReply { action, action_pred, batch_size: n, compute_us }));
                }
            }
            Err(e) => {
                tracing::warn!("policy call failed for a batch of {n}: {e:#}");
                for r in batch {
                    let _ = r.reply.send(Err(Status::internal(format!("the policy failed: {e:#}"))));
                }
            }
        }
    }
}

/// The batch size a call of `n` requests runs at: the next power of two, at most `max_batch`.
///
/// The network sees a handful of shapes instead of every size from 1 to `max_batch`, so
/// libtorch's kernel caches (oneDNN's primitive cache) stop growing after warm-up; each padded row
/// repeats the first request and is dropped. Items are independent (GroupNorm, per-item noise),
/// so padding does not change any request's actions.
pub fn padded_batch(n: usize, max_batch: usize) -> usize {
    n.next_power_of_two().min(max_batch.max(n))
}

/// One network call over the batch (padded to [`padded_batch`]); each item's (action, action_pred).
fn predict_batch(policy: &LoadedPolicy, batch: &[ChunkRequest], max_batch: usize) -> anyhow::Result<Vec<(Vec<f32>, Vec<f32>)>> {
    let spec = policy.spec();
    let padded = padded_batch(batch.len(), max_batch);
    let mut inputs = BTreeMap::new();
    for f in &spec.features {
        let mut items: Vec<&Tensor> = batch.iter().filter_map(|r| r.inputs.get(&f.key)).collect();
        anyhow::ensure!(items.len() == batch.len(), "feature `{}` is missing from a request", f.key);
        let first = items[0];
        items.resize(padded, first);
        inputs.insert(f.key.clone(), Tensor::f_stack(&items, 0)?);
    }
    let mut rngs: Vec<ChaCha8Rng> = batch.iter().map(|r| ChaCha8Rng::seed_from_u64(r.seed)).collect();
    rngs.resize_with(padded, || ChaCha8Rng::seed_from_u64(0));
    let mut noise = PerItemNoise { rngs, first: Some(batch.iter().map(|r| r.initial_noise.clone()).collect()) };
    let pred = match &batch[0].continuation {
        None => policy.predict(&inputs, &mut noise)?,
        Some(first) => {
            // Every row continues its own chunk (the padded rows the first's).
            let (h, da) = (spec.horizon as i64, spec.action_dim);
            let mut prev: Vec<f32> = batch.iter().filter_map(|r| r.continuation.as_ref()).flat_map(|c| c.prev.iter().copied()).collect();
            anyhow::ensure!(prev.len() == batch.len() * (h * da) as usize, "a continued chunk is not ({h}, {da})");
            for _ in batch.len()..padded {
                prev.extend_from_slice(&first.prev);
            }
            let prev = Tensor::f_from_slice(&prev)?.f_reshape([padded as i64, h, da])?;
            let has_prev = vec![true; padded];
            let c = Continuation { prev: &prev, has_prev: &has_prev, shift: spec.n_action_steps, delay: first.delay, mode: first.mode };
            policy.predict_continuing(&inputs, &mut noise, &c)?
        }
    };
    let action = to_vec(&pred.action)?;
    let action_pred = to_vec(&pred.action_pred)?;
    let (na, np) = (action.len() / padded, action_pred.len() / padded);
    Ok((0..batch.len()).map(|i| (action[i * na..(i + 1) * na].to_vec(), action_pred[i * np..(i + 1) * np].to_vec())).collect())
}

/// Noise whose item i (the first dimension) comes from its own generator, so a sample does not
/// depend on the rest of its batch; the first draw (x_T) of an item may be given instead.
pub struct PerItemNoise {
    pub rngs: Vec<ChaCha8Rng>,
    /// Per item, the values of the first draw, if given (taken by the first draw).
    pub first: Option<Vec<Option<Vec<f32>>>>,
}

impl NoiseSource for PerItemNoise {
    fn randn(&mut self, shape: &[i64], kind: Kind, device: Device) -> Result<Tensor, DiffusionError> {
        let b = self.rngs.len();
        let total: i64 = shape.iter().product();
        let mut values = Vec::with_capacity(total.max(0) as usize);
        if shape.first().is_some_and(|&d| d as usize == b) && b > 0 {
            let per = total as usize / b;
            let mut given = self.first.take().unwrap_or_default();
            given.resize(b, None);
            for (rng, first) in self.rngs.iter_mut().zip(given) {
                match first {
                    Some(v) if v.len() == per => values.extend(v),
                    Some(v) => {
                        return Err(DiffusionError::Shape { what: "request `noise`", expected: format!("{per} values ({shape:?} per item)"), got: vec![v.len() as i64] })
                    }
                    None => values.extend((0..per).map(|_| -> f32 { StandardNormal.sample(rng) })),
                }
            }
        } else if let Some(rng) = self.rngs.first_mut() {
            // Not batch-major: one stream for the whole draw.
            values.extend((0..total).map(|_| -> f32 { StandardNormal.sample(rng) }));
        }
        Ok(Tensor::from_slice(&values).f_reshape(shape)?.f_to_kind(kind)?.f_to_device(device)?)
    }
}

fn to_vec(t: &Tensor) -> anyhow::Result<Vec<f32>> {
    let a = t.f_to_device(Device::Cpu)?.f_to_kind(Kind::Float)?.f_contiguous()?;
    let mut v = vec![0f32; a.numel()];
    a.f_copy_data(&mut v, a.numel())?;
    Ok(v)
}

/// SplitMix64's finalizer: spreads a counter over 64 bits.
fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn batches_pad_to_powers_of_two_within_the_limit() {
        let got: Vec<usize> = [1, 2, 3, 5, 9, 17, 31, 32].iter().map(|&n| padded_batch(n, 32)).collect();
        assert_eq!(got, [1, 2, 4, 8, 16, 32, 32, 32]);
        assert_eq!(padded_batch(20, 24), 24);
        assert_eq!(padded_batch(3, 3), 3);
    }
}
