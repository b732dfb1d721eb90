//! diffusion_policy's `SequenceSampler` (`diffusion_policy/common/sampler.py`): fixed-length
//! windows cut from episodes stored back to back, with edge-copy padding, and the seeded
//! train/validation episode split.
//!
//! **Windows** (`create_indices`). For episode i spanning buffer rows [s, e) of length L, with
//! horizon H, pad_before P_b (clamped to [0, H−1]; diffusion_policy uses T_o − 1) and pad_after
//! P_a (clamped likewise; T_a − 1), every start idx in −P_b ..= L − H + P_a gives the window
//! - buffer rows [s + max(idx, 0), s + min(idx + H, L)),
//! - written at sample rows [max(idx, 0) − idx, H − (idx + H − min(idx + H, L))),
//!
//! i.e. `(buffer_start, buffer_end, sample_start, sample_end)`. Rows of the window before
//! `sample_start` repeat the first loaded row (the episode's first frame), rows from
//! `sample_end` on repeat the last loaded row (the episode's last frame), as `sample_sequence`.
//! An episode of length L yields L − H + P_a + P_b + 1 windows (none if that is ≤ 0); an empty
//! episode yields none.
//!
//! **Split** (`get_val_mask`, `downsample_mask`). n_val = min(max(1, round(n·ratio)), n − 1)
//! episodes (Python's round: half to even; none when ratio ≤ 0) go to validation, chosen
//! without replacement by `numpy.random.default_rng(seed).choice(n, n_val, replace=False)`;
//! `downsample_mask` keeps `max_n` of the `true` entries, chosen the same way. The numpy draw
//! is reproduced exactly (`diffpolicy_numpy_rng::Generator`: `SeedSequence` → `PCG64` → Lemire-bounded integers →
//! Floyd's algorithm or a tail shuffle, as numpy's `Generator.choice`), so the same seed picks
//! the **same episodes** as diffusion_policy (checked against numpy 2.4 in `tests/parity/sampler.rs`).

use diffpolicy_numpy_rng::Generator;
/// Errors for invalid layouts or window requests.
#[derive(Debug, thiserror::Error)]
pub enum SamplerError {
    #[error("no episodes: episode_ends is empty")]
    NoEpisodes,
    #[error("invalid sampler input: {0}")]
    Invalid(String),
    #[error("window {idx} is out of range (the sampler has {len} windows)")]
    OutOfRange { idx: usize, len: usize },
    #[error("data has {len} values, not enough for rows up to {rows} of dimension {dim}")]
    Data { len: usize, rows: usize, dim: usize },
}

/// One window: buffer rows [buffer_start, buffer_end) fill sample rows [sample_start, sample_end).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SampleWindow {
    pub buffer_start: usize,
    pub buffer_end: usize,
    pub sample_start: usize,
    pub sample_end: usize,
}

/// All windows of the episodes where `episode_mask` is true, in diffusion_policy's order.
///
/// `episode_ends` are exclusive cumulative ends (non-decreasing).
pub fn create_indices(
    episode_ends: &[usize],
    sequence_length: usize,
    episode_mask: &[bool],
    pad_before: usize,
    pad_after: usize,
) -> Result<Vec<SampleWindow>, SamplerError> {
    if episode_ends.is_empty() {
        return Err(SamplerError::NoEpisodes);
    }
    if sequence_length == 0 {
        return Err(SamplerError::Invalid("sequence length (horizon) must be at least 1".into()));
    }
    if episode_mask.len() != episode_ends.len() {
        return Err(SamplerError::Invalid(format!(
            "episode_mask has {} entries for {} episodes",
            episode_mask.len(),
            episode_ends.len()
        )));
    }
    if let Some(i) = (1..episode_ends.len()).find(|&i| episode_ends[i] < episode_ends[i - 1]) {
        return Err(SamplerError::Invalid(format!(
            "episode_ends[{i}] = {} is below episode_ends[{}] = {}",
            episode_ends[i],
            i - 1,
            episode_ends[i - 1]
        )));
    }
    let h = sequence_length as i64;
    let pad_before = (pad_before as i64).min(h - 1);
    let pad_after = (pad_after as i64).min(h - 1);
    let mut out = Vec::new();
    for (i, &end) in episode_ends.iter().enumerate() {
        if !episode_mask[i] {
            continue;
        }
        let start = if i > 0 { episode_ends[i - 1] as i64 } else { 0 };
        let len = end as i64 - start;
        if len == 0 {
            continue;
        }
        for idx in -pad_before..=(len - h + pad_after) {
            let buffer_start = idx.max(0) + start;
            let buffer_end = (idx + h).min(len) + start;
            let start_offset = buffer_start - (idx + start);
            let end_offset = (idx + h + start) - buffer_end;
            out.push(SampleWindow {
                buffer_start: buffer_start as usize,
                buffer_end: buffer_end as usize,
                sample_start: start_offset as usize,
                sample_end: (h - end_offset) as usize,
            });
        }
    }
    Ok(out)
}

/// Windows over a replay buffer (diffusion_policy's `SequenceSampler`, without `key_first_k`).
#[derive(Clone, Debug)]
pub struct SequenceSampler {
    windows: Vec<SampleWindow>,
    sequence_length: usize,
}

impl SequenceSampler {
    /// The windows of length `sequence_length` of the episodes selected by `episode_mask`.
    ///
    /// # Errors
    /// No episodes, a zero horizon, a mask of the wrong length, or decreasing ends.
    pub fn new(
        episode_ends: &[usize],
        sequence_length: usize,
        pad_before: usize,
        pad_after: usize,
        episode_mask: &[bool],
    ) -> Result<Self, SamplerError> {
        let windows = create_indices(episode_ends, sequence_length, episode_mask, pad_before, pad_after)?;
        Ok(Self { windows, sequence_length })
    }

    /// Number of windows.
    pub fn len(&self) -> usize {
        self.windows.len()
    }

    pub fn is_empty(&self) -> bool {
        self.windows.is_empty()
    }

    /// The horizon H.
    pub fn sequence_length(&self) -> usize {
        self.sequence_length
    }

    /// All windows.
    pub fn windows(&self) -> &[SampleWindow] {
        &self.windows
    }

    /// Window `idx` of `data` (row-major (rows, dim)), padded to H rows by edge copies.
    ///
    /// # Shapes
    /// - `data`: (N, dim) flattened; returns (H, dim) flattened.
    ///
    /// # Errors
    /// `idx` out of range, `dim` = 0, or `data` shorter than the window's rows.
    pub fn f_sample_window<T: Copy>(&self, idx: usize, data: &[T], dim: usize) -> Result<Vec<T>, SamplerError> {
        let w = *self.windows.get(idx).ok_or(SamplerError::OutOfRange { idx, len: self.windows.len() })?;
        if dim == 0 {
            return Err(SamplerError::Invalid("dim must be at least 1".into()));
        }
        if data.len() < w.buffer_end * dim {
            return Err(SamplerError::Data { len: data.len(), rows: w.buffer_end, dim });
        }
        let rows = &data[w.buffer_start * dim..w.buffer_end * dim];
        let first = &rows[..dim];
        let last = &rows[rows.len() - dim..];
        let mut out = Vec::with_capacity(self.sequence_length * dim);
        for _ in 0..w.sample_start {
            out.extend_from_slice(first);
        }
        out.extend_from_slice(rows);
        for _ in w.sample_end..self.sequence_length {
            out.extend_from_slice(last);
        }
        Ok(out)
    }

    /// The data row that row `r` of window `idx` copies (edge rows repeat the episode's first or
    /// last frame), so that a few rows of wide data (images) can be gathered without the whole
    /// window.
    pub fn source_row(&self, idx: usize, r: usize) -> Result<usize, SamplerError> {
        let w = *self.windows.get(idx).ok_or(SamplerError::OutOfRange { idx, len: self.windows.len() })?;
        Ok(if r < w.sample_start {
            w.buffer_start
        } else if r < w.sample_end {
            w.buffer_start + (r - w.sample_start)
        } else {
            w.buffer_end - 1
        })
    }

    /// [`SequenceSampler::f_sample_window`], panicking on a bad index or short data.
    pub fn sample_window<T: Copy>(&self, idx: usize, data: &[T], dim: usize) -> Vec<T> {
        self.f_sample_window(idx, data, dim).unwrap_or_else(|e| panic!("{e}"))
    }
}

/// The validation-episode mask: n_val = min(max(1, round(n·ratio)), n − 1) episodes chosen with
/// a seeded RNG (none when `val_ratio` ≤ 0 or n ≤ 1). See the module notes on the RNG.
pub fn get_val_mask(n_episodes: usize, val_ratio: f64, seed: u64) -> Vec<bool> {
    let mut mask = vec![false; n_episodes];
    if !(val_ratio > 0.0) || n_episodes == 0 {
        return mask;
    }
    let n_val = ((n_episodes as f64 * val_ratio).round_ties_even() as usize).max(1).min(n_episodes - 1);
    for i in Generator::new(seed).choice_without_replacement(n_episodes, n_val) {
        mask[i] = true;
    }
    mask
}

/// Keeps at most `max_n` of the `true` entries of `mask`, chosen with a seeded RNG (the mask
/// unchanged when it has no more than `max_n`).
pub fn downsample_mask(mask: &[bool], max_n: usize, seed: u64) -> Vec<bool> {
    let idxs: Vec<usize> = mask.iter().enumerate().filter(|(_, m)| **m).map(|(i, _)| i).collect();
    if idxs.len() <= max_n {
        return mask.to_vec();
    }
    let mut out = vec![false; mask.len()];
    for j in Generator::new(seed).choice_without_replacement(idxs.len(), max_n) {
        out[idxs[j]] = true;
    }
    out
}

