//! [`Loader`]: shuffled, windowed batches of a [`LeRobotDataset`], built by worker threads.
//!
//! An epoch is a seeded permutation of the frames (ChaCha8 from `seed` and the epoch), cut into
//! batches; worker `w` builds batches `w, w + W, …` in order into its own bounded channel, and
//! the consumer takes batch `b` from channel `b mod W`. So batches come out in order whatever the
//! workers' timing (a run is reproducible), and at most about `prefetch + W` finished batches
//! exist at once however slow the consumer or uneven the workers. Video frames go through the
//! dataset's shared, bounded frame cache.
use std::collections::BTreeMap;
use std::sync::mpsc::{sync_channel, Receiver};
use std::sync::Arc;

use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::dataset::LeRobotDataset;
use crate::error::{DatasetError, Result};
use crate::window::Window;

/// How to load.
#[derive(Debug, Clone)]
pub struct LoaderConfig {
    pub batch_size: usize,
    /// Worker threads (at least 1).
    pub workers: usize,
    /// Finished batches held ahead of the consumer.
    pub prefetch: usize,
    pub seed: u64,
    /// Which window each feature gets; features not listed are left out.
    pub windows: Vec<(String, Window)>,
}

/// One batch: per feature, (B, T, …) float values and (B, T) pad flags.
#[derive(Debug, Clone, PartialEq)]
pub struct Batch {
    /// The frames the items are centred on.
    pub indices: Vec<i64>,
    /// By feature: the shape (B, T, …) and the values, row-major.
    pub values: BTreeMap<String, (Vec<usize>, Vec<f32>)>,
    /// By feature: (B, T) flags.
    pub is_pad: BTreeMap<String, Vec<bool>>,
}

/// Batches of one epoch, in order.
pub struct Loader {
    /// Worker `w`'s batches, in order.
    rx: Vec<Receiver<Result<Batch>>>,
    next: usize,
    n_batches: usize,
    handles: Vec<std::thread::JoinHandle<()>>,
}

impl Loader {
    /// Starts the workers on epoch `epoch` of `ds` (the last partial batch is kept).
    pub fn epoch(ds: Arc<LeRobotDataset>, cfg: &LoaderConfig, epoch: u64) -> Self {
        let mut order: Vec<i64> = (0..ds.len() as i64).collect();
        order.shuffle(&mut ChaCha8Rng::seed_from_u64(cfg.seed ^ epoch.wrapping_mul(0x9E37_79B9_7F4A_7C15)));
        let batches: Arc<Vec<Vec<i64>>> = Arc::new(order.chunks(cfg.batch_size.max(1)).map(<[i64]>::to_vec).collect());
        let workers = cfg.workers.max(1);
        let per_worker = cfg.prefetch.div_ceil(workers).max(1);
        let (rx, handles) = (0..workers)
            .map(|w| {
                let (tx, rx) = sync_channel(per_worker);
                let (ds, batches, windows) = (ds.clone(), batches.clone(), cfg.windows.clone());
                let handle = std::thread::spawn(move || {
                    for b in (w..batches.len()).step_by(workers) {
                        if tx.send(build(&ds, &batches[b], &windows)).is_err() {
                            return; // the consumer went away
                        }
                    }
                });
                (rx, handle)
            })
            .unzip();
        Self { rx, next: 0, n_batches: batches.len(), handles }
    }

    /// Batches in this epoch.
    pub fn len(&self) -> usize {
        self.n_batches
    }

    /// Whether the epoch has no batches.
    pub fn is_empty(&self) -> bool {
        self.n_batches == 0
    }
}

impl Iterator for Loader {
    type Item = Result<Batch>;

    fn next(&mut self) -> Option<Result<Batch>> {
        if self.next >= self.n_batches {
            return None;
        }
        let (worker, batch) = (self.next % self.rx.len(), self.next);
        self.next += 1;
        Some(self.rx[worker].recv().unwrap_or(Err(DatasetError::WorkerStopped { worker, batch })))
    }
}

impl Drop for Loader {
    fn drop(&mut self) {
        // Unblock the workers (their sends fail once the receiver is gone), then join them.
        self.rx.clear();
        for h in self.handles.drain(..) {
            let _ = h.join();
        }
    }
}

/// Samples per second of the loader: `batches` batches timed after one warm-up batch, epoch
/// after epoch as needed. Returns (samples timed, seconds).
///
/// # Errors
/// A batch that cannot be built, or an empty dataset (which has no batch to time).
pub fn throughput(ds: &Arc<LeRobotDataset>, cfg: &LoaderConfig, batches: usize) -> Result<(usize, f64)> {
    if ds.is_empty() {
        return Err(DatasetError::IndexOutOfRange { index: 0, len: 0 });
    }
    let (mut done, mut samples, mut epoch) = (0usize, 0usize, 0u64);
    let mut t0 = std::time::Instant::now();
    loop {
        for b in Loader::epoch(ds.clone(), cfg, epoch) {
            let b = b?;
            if done == 0 {
                t0 = std::time::Instant::now(); // the first batch warms up
            } else {
                samples += b.indices.len();
            }
            done += 1;
            if done > batches {
                return Ok((samples, t0.elapsed().as_secs_f64()));
            }
        }
        epoch += 1;
    }
}

/// One batch of windows around `indices`.
fn build(ds: &LeRobotDataset, indices: &[i64], windows: &[(String, Window)]) -> Result<Batch> {
    let mut values = BTreeMap::new();
    let mut is_pad = BTreeMap::new();
    for (key, w) in windows {
        let mut shape = Vec::new();
        let mut data = Vec::new();
        let mut pads = Vec::new();
        for &i in indices {
            let v = ds.window(i, key, w)?;
            shape.clone_from(&v.shape);
            data.extend(v.values.into_f32());
            pads.extend(v.is_pad);
        }
        shape.insert(0, indices.len());
        values.insert(key.clone(), (shape, data));
        is_pad.insert(key.clone(), pads);
    }
    Ok(Batch { indices: indices.to_vec(), values, is_pad })
}
