//! Demonstrations in memory, and the batches of training windows cut from them.
//!
//! A dataset is diffusion_policy's replay buffer flattened to two arrays, `obs` (N, Do) and
//! `action` (N, Da), with `episode_ends` (exclusive cumulative ends). Windows follow
//! diffusion_policy's SequenceSampler: `horizon` consecutive steps, padded before by
//! T_o − 1 and after by T_e − 1 steps with copies of the episode's first and last frames.
//!
//! A visuomotor dataset also holds camera frames ([`CameraFrames`], uint8 HWC as the replay
//! buffer and the renderer store them); a batch carries the first T_o frames of each window as
//! float (B, T_o, N, C, H, W) in [0, 1]. Frames are held decoded in memory, or, for videos too
//! large for that, decoded on demand by a [`FrameSource`] with a bounded cache, the next batch's
//! frames decoded in the background while the current step trains ([`WindowDataset::prefetch`]).
use std::sync::Arc;

use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use tch::Tensor;

use super::sampler::SequenceSampler;

/// Errors for malformed datasets.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error("dataset {origin} has no episodes")]
    Empty { origin: String },
    #[error("dataset {origin}: {message}")]
    Invalid { origin: String, message: String },
}

/// Observations and actions of a set of episodes.
#[derive(Clone, Debug)]
pub struct EpisodeData {
    /// Where the data came from (a path or a generator), for messages.
    pub origin: String,
    pub obs: Vec<f32>,
    pub obs_dim: usize,
    pub action: Vec<f32>,
    pub action_dim: usize,
    pub episode_ends: Vec<usize>,
    /// Camera frames, one entry per camera (empty for a low-dimensional dataset).
    pub images: Vec<CameraFrames>,
    /// Normalization statistics that come with the data (a LeRobot dataset's
    /// `meta/stats.json`), used instead of fitting the normalizer to the frames; `None`: fit.
    pub stats: Option<super::normalizer::LinearNormalizer>,
}

/// One camera's frames, uint8 (N, H, W, C).
#[derive(Clone, Debug)]
pub struct CameraFrames {
    pub name: String,
    /// (C, H, W).
    pub shape: [usize; 3],
    pub frames: FrameStore,
}

impl CameraFrames {
    /// Values per frame, C·H·W.
    pub fn frame_len(&self) -> usize {
        self.shape.iter().product()
    }

    /// The frames at global rows `rows`, concatenated (len, H, W, C).
    ///
    /// # Errors
    /// A row out of range, or a frame the source cannot decode.
    pub fn rows(&self, rows: &[usize]) -> Result<Vec<u8>, String> {
        let len = self.frame_len();
        match &self.frames {
            FrameStore::Memory(data) => {
                let mut out = Vec::with_capacity(rows.len() * len);
                for &r in rows {
                    let f = data.get(r * len..(r + 1) * len).ok_or_else(|| format!("camera `{}`: frame {r} is out of range", self.name))?;
                    out.extend_from_slice(f);
                }
                Ok(out)
            }
            FrameStore::Stream(src) => src.read(rows),
        }
    }
}

/// Decodes camera frames on demand (a video), with its own bounded cache.
pub trait FrameSource: Send + Sync {
    /// Number of frames.
    fn len(&self) -> usize;
    /// Whether there are no frames.
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// The frames at global rows `rows`, concatenated (len, H, W, C).
    fn read(&self, rows: &[usize]) -> Result<Vec<u8>, String>;
    /// Starts decoding `rows` into the cache in the background (values are unaffected).
    fn prefetch(self: Arc<Self>, rows: Vec<usize>);
}

/// Where a camera's frames are.
#[derive(Clone)]
pub enum FrameStore {
    /// Every frame decoded, uint8 (N, H, W, C).
    Memory(Vec<u8>),
    /// Decoded when a batch needs them.
    Stream(Arc<dyn FrameSource>),
}

impl FrameStore {
    /// Number of frames of `frame_len` bytes.
    pub fn frames(&self, frame_len: usize) -> usize {
        match self {
            Self::Memory(d) => d.len().checked_div(frame_len).unwrap_or(0),
            Self::Stream(s) => s.len(),
        }
    }
}

impl std::fmt::Debug for FrameStore {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Memory(d) => write!(f, "Memory({} bytes)", d.len()),
            Self::Stream(s) => write!(f, "Stream({} frames)", s.len()),
        }
    }
}

/// uint8 frames laid out (B, T, N, H, W, C), as the replay buffer, the renderer and the
/// receding-horizon queues hold them, as float (B, T, N, C, H, W) in [0, 1].
pub fn frames_to_tensor(bytes: &[u8], btn: [usize; 3], chw: [usize; 3]) -> Result<Tensor, tch::TchError> {
    let ([b, t, n], [c, h, w]) = (btn.map(|v| v as i64), chw.map(|v| v as i64));
    Tensor::f_from_slice(bytes)?.f_reshape([b, t, n, h, w, c])?.f_permute([0, 1, 2, 5, 3, 4])?.f_to_kind(tch::Kind::Float)?.f_div_scalar(255.0)
}

/// One training batch, raw.
pub struct Batch {
    /// (B, T, Do)
    pub obs: Tensor,
    /// (B, T_o, N, C, H, W) in [0, 1], for a visuomotor dataset.
    pub images: Option<Tensor>,
    /// (B, T, Da)
    pub action: Tensor,
}

impl Batch {
    /// The batch on `device`.
    pub fn to_device(&self, device: tch::Device) -> Batch {
        Batch { obs: self.obs.to_device(device), images: self.images.as_ref().map(|i| i.to_device(device)), action: self.action.to_device(device) }
    }
}

impl EpisodeData {
    /// Checks that the arrays and episode ends agree.
    pub fn validate(&self) -> Result<(), DatasetError> {
        let invalid = |message: String| DatasetError::Invalid { origin: self.origin.clone(), message };
        if self.episode_ends.is_empty() {
            return Err(DatasetError::Empty { origin: self.origin.clone() });
        }
        if self.obs_dim == 0 || self.action_dim == 0 {
            return Err(invalid(format!("obs_dim {} / action_dim {} must be positive", self.obs_dim, self.action_dim)));
        }
        let n = self.len();
        if self.obs.len() != n * self.obs_dim || self.action.len() != n * self.action_dim {
            return Err(invalid(format!(
                "obs has {} values and action {} values, expected {} x {} and {} x {} (episode_ends ends at {n})",
                self.obs.len(),
                self.action.len(),
                n,
                self.obs_dim,
                n,
                self.action_dim
            )));
        }
        let mut prev = 0;
        for (i, &e) in self.episode_ends.iter().enumerate() {
            if e <= prev && !(i == 0 && e > 0) {
                return Err(invalid(format!("episode_ends[{i}] = {e} is not greater than the previous end {prev}")));
            }
            prev = e;
        }
        if self.obs.iter().chain(&self.action).any(|v| !v.is_finite()) {
            return Err(invalid("obs or action holds NaN or Inf".into()));
        }
        for cam in &self.images {
            if cam.shape != self.images[0].shape {
                return Err(invalid(format!("camera `{}` is {:?} but `{}` is {:?}: all cameras need one (C, H, W)", cam.name, cam.shape, self.images[0].name, self.images[0].shape)));
            }
            let bytes_ok = match &cam.frames {
                FrameStore::Memory(d) => d.len() == n * cam.frame_len(),
                FrameStore::Stream(s) => s.len() == n,
            };
            if cam.frame_len() == 0 || !bytes_ok {
                return Err(invalid(format!(
                    "camera `{}` has {} frames ({:?}), expected {n} frames of {:?} (C, H, W)",
                    cam.name,
                    cam.frames.frames(cam.frame_len()),
                    cam.frames,
                    cam.shape
                )));
            }
        }
        Ok(())
    }

    /// Total steps.
    pub fn len(&self) -> usize {
        self.episode_ends.last().copied().unwrap_or(0)
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    pub fn n_episodes(&self) -> usize {
        self.episode_ends.len()
    }
}

/// Training windows over a subset of episodes.
pub struct WindowDataset<'a> {
    data: &'a EpisodeData,
    sampler: SequenceSampler,
    horizon: usize,
    /// Camera frames per window (T_o = pad_before + 1).
    image_steps: usize,
}

impl<'a> WindowDataset<'a> {
    /// Windows of `horizon` steps over the episodes where `episode_mask` is true.
    pub fn new(
        data: &'a EpisodeData,
        episode_mask: &[bool],
        horizon: usize,
        pad_before: usize,
        pad_after: usize,
    ) -> Result<Self, DatasetError> {
        data.validate()?;
        let sampler = SequenceSampler::new(&data.episode_ends, horizon, pad_before, pad_after, episode_mask)
            .map_err(|e| DatasetError::Invalid { origin: data.origin.clone(), message: e.to_string() })?;
        if sampler.len() == 0 {
            return Err(DatasetError::Empty { origin: format!("{} (no windows for the selected episodes)", data.origin) });
        }
        Ok(Self { data, sampler, horizon, image_steps: pad_before + 1 })
    }

    pub fn len(&self) -> usize {
        self.sampler.len()
    }

    pub fn is_empty(&self) -> bool {
        self.sampler.len() == 0
    }

    /// The windows at `indices`, stacked.
    ///
    /// # Shapes
    /// returns obs (B, T, Do), action (B, T, Da), raw, and for a visuomotor dataset the images
    /// (B, T_o, N, C, H, W) in [0, 1].
    ///
    /// # Errors
    /// An index past the windows, data shorter than the sampler's episodes, or a camera frame that
    /// cannot be read (a streamed video's decoding failure).
    pub fn batch(&self, indices: &[usize]) -> Result<Batch, DatasetError> {
        let (t, dobs, dact) = (self.horizon, self.data.obs_dim, self.data.action_dim);
        let mut obs = Vec::with_capacity(indices.len() * t * dobs);
        let mut act = Vec::with_capacity(indices.len() * t * dact);
        let invalid = |message: String| DatasetError::Invalid { origin: self.data.origin.clone(), message };
        for &i in indices {
            obs.extend(self.sampler.f_sample_window(i, &self.data.obs, dobs).map_err(|e| invalid(format!("obs: {e}")))?);
            act.extend(self.sampler.f_sample_window(i, &self.data.action, dact).map_err(|e| invalid(format!("action: {e}")))?);
        }
        let b = indices.len() as i64;
        Ok(Batch {
            obs: Tensor::from_slice(&obs).reshape([b, t as i64, dobs as i64]),
            images: self.images(indices)?,
            action: Tensor::from_slice(&act).reshape([b, t as i64, dact as i64]),
        })
    }

    /// The dataset rows of the first T_o camera frames of each window, window by window.
    fn image_rows(&self, indices: &[usize]) -> Result<Vec<usize>, DatasetError> {
        let invalid = |message: String| DatasetError::Invalid { origin: self.data.origin.clone(), message };
        let mut rows = Vec::with_capacity(indices.len() * self.image_steps);
        for &i in indices {
            for r in 0..self.image_steps {
                rows.push(self.sampler.source_row(i, r).map_err(|e| invalid(e.to_string()))?);
            }
        }
        Ok(rows)
    }

    /// The first T_o camera frames of each window, HWC uint8 → CHW float in [0, 1].
    fn images(&self, indices: &[usize]) -> Result<Option<Tensor>, DatasetError> {
        let cams = &self.data.images;
        let Some(first) = cams.first() else { return Ok(None) };
        let invalid = |message: String| DatasetError::Invalid { origin: self.data.origin.clone(), message };
        let len = first.frame_len();
        let rows = self.image_rows(indices)?;
        let per_cam: Vec<Vec<u8>> = cams.iter().map(|c| c.rows(&rows)).collect::<Result<_, _>>().map_err(invalid)?;
        // (B·T_o, N, H, W, C): the cameras of one frame side by side.
        let mut bytes = Vec::with_capacity(rows.len() * cams.len() * len);
        for k in 0..rows.len() {
            for cam in &per_cam {
                bytes.extend_from_slice(&cam[k * len..(k + 1) * len]);
            }
        }
        frames_to_tensor(&bytes, [indices.len(), self.image_steps, cams.len()], first.shape).map(Some).map_err(|e| invalid(e.to_string()))
    }

    /// Starts decoding the camera frames of the windows at `indices` (the next batch) in the
    /// background, for cameras that stream; a no-op for frames in memory.
    pub fn prefetch(&self, indices: &[usize]) {
        let Ok(rows) = self.image_rows(indices) else { return };
        for cam in &self.data.images {
            if let FrameStore::Stream(src) = &cam.frames {
                src.clone().prefetch(rows.clone());
            }
        }
    }

    /// The window indices of optimizer step `step`: each epoch visits the windows in a fresh
    /// seeded permutation, in batches of `batch_size` (a last partial batch is dropped; when
    /// there are fewer windows than a batch, the epoch is one batch drawn with replacement).
    /// A pure function of `(seed, step)`, so a resumed run sees exactly the same batches.
    pub fn batch_indices(&self, seed: u64, step: usize, batch_size: usize) -> Vec<usize> {
        let n = self.len();
        let per_epoch = (n / batch_size).max(1);
        let (epoch, k) = (step / per_epoch, step % per_epoch);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x5eed_0000_0000_0000 ^ epoch as u64);
        if n < batch_size {
            return (0..batch_size).map(|_| rng.gen_range(0..n)).collect();
        }
        let mut perm: Vec<usize> = (0..n).collect();
        perm.shuffle(&mut rng);
        perm[k * batch_size..(k + 1) * batch_size].to_vec()
    }
}
