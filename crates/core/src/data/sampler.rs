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
//! is reproduced exactly ([`NumpyRng`]: `SeedSequence` → `PCG64` → Lemire-bounded integers →
//! Floyd's algorithm or a tail shuffle, as numpy's `Generator.choice`), so the same seed picks
//! the **same episodes** as diffusion_policy (checked against numpy 2.4 in `tests/sampler.rs`).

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
    for i in NumpyRng::new(seed).choice_without_replacement(n_episodes, n_val) {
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
    for j in NumpyRng::new(seed).choice_without_replacement(idxs.len(), max_n) {
        out[idxs[j]] = true;
    }
    out
}

/// numpy's `default_rng(seed)`: a `PCG64` (XSL-RR 128/64) seeded through `SeedSequence(seed)`,
/// with the integer sampling that `Generator.choice(replace=False)` uses. Only what the split
/// needs is implemented.
#[derive(Clone, Debug)]
pub struct NumpyRng {
    state: u128,
    inc: u128,
    buffered: Option<u32>,
}

impl NumpyRng {
    const MULT: u128 = 0x2360_ED05_1FC6_5DA4_4385_DF64_9FCC_F645;

    /// `numpy.random.default_rng(seed)` (a non-negative integer seed).
    pub fn new(seed: u64) -> Self {
        let v = seed_sequence_state(seed);
        let init_state = ((v[0] as u128) << 64) | v[1] as u128;
        let init_seq = ((v[2] as u128) << 64) | v[3] as u128;
        let mut rng = Self { state: 0, inc: (init_seq << 1) | 1, buffered: None };
        rng.step();
        rng.state = rng.state.wrapping_add(init_state);
        rng.step();
        rng
    }

    fn step(&mut self) {
        self.state = self.state.wrapping_mul(Self::MULT).wrapping_add(self.inc);
    }

    /// The next raw 64-bit output (`PCG64.random_raw`).
    pub fn next_u64(&mut self) -> u64 {
        self.step();
        let hi = (self.state >> 64) as u64;
        let lo = self.state as u64;
        (hi ^ lo).rotate_right((hi >> 58) as u32)
    }

    /// numpy's buffered 32-bit draw: the low half of a 64-bit output, then its high half.
    fn next_u32(&mut self) -> u32 {
        if let Some(v) = self.buffered.take() {
            return v;
        }
        let n = self.next_u64();
        self.buffered = Some((n >> 32) as u32);
        n as u32
    }

    /// A uniform integer in [0, max] (numpy's `random_bounded_uint64`, Lemire's method).
    fn bounded(&mut self, max: u64) -> u64 {
        if max == 0 {
            return 0;
        }
        if max <= u32::MAX as u64 {
            if max == u32::MAX as u64 {
                return self.next_u32() as u64;
            }
            let excl = max + 1;
            let mut m = self.next_u32() as u64 * excl;
            let mut left = m & 0xFFFF_FFFF;
            if left < excl {
                let threshold = (u32::MAX as u64 - max) % excl;
                while left < threshold {
                    m = self.next_u32() as u64 * excl;
                    left = m & 0xFFFF_FFFF;
                }
            }
            return m >> 32;
        }
        // 64-bit ranges (populations above 2^32; not exercised by the tests).
        if max == u64::MAX {
            return self.next_u64();
        }
        let excl = max + 1;
        let mut m = self.next_u64() as u128 * excl as u128;
        let mut left = m as u64;
        if left < excl {
            let threshold = (u64::MAX - max) % excl;
            while left < threshold {
                m = self.next_u64() as u128 * excl as u128;
                left = m as u64;
            }
        }
        (m >> 64) as u64
    }

    /// The *set* that `Generator.choice(pop, size, replace=False)` draws, sorted ascending (the
    /// final shuffle numpy applies to the order is skipped). `size` is capped at `pop`.
    pub fn choice_without_replacement(&mut self, pop: usize, size: usize) -> Vec<usize> {
        let size = size.min(pop);
        let mut out: Vec<usize> = if pop > 10_000 && size > pop / 50 {
            // Tail shuffle of 0..pop.
            let mut idx: Vec<usize> = (0..pop).collect();
            for i in (pop.saturating_sub(size).max(1)..pop).rev() {
                let j = self.bounded(i as u64) as usize;
                idx.swap(i, j);
            }
            idx[pop - size..].to_vec()
        } else {
            // Floyd's algorithm.
            let mut seen = std::collections::HashSet::with_capacity(size);
            let mut res = Vec::with_capacity(size);
            for j in pop - size..pop {
                let val = self.bounded(j as u64) as usize;
                let pick = if seen.contains(&val) { j } else { val };
                seen.insert(pick);
                res.push(pick);
            }
            res
        };
        out.sort_unstable();
        out
    }
}

/// `numpy.random.SeedSequence(seed).generate_state(4, np.uint64)` (pool size 4, no spawn key).
fn seed_sequence_state(seed: u64) -> [u64; 4] {
    const INIT_A: u32 = 0x43b0_d7e5;
    const MULT_A: u32 = 0x931e_8875;
    const INIT_B: u32 = 0x8b51_f9dd;
    const MULT_B: u32 = 0x58f3_8ded;
    const MIX_MULT_L: u32 = 0xca01_f9dd;
    const MIX_MULT_R: u32 = 0x4973_f715;
    // The seed as little-endian 32-bit words (at least one).
    let entropy: Vec<u32> = if seed >> 32 == 0 { vec![seed as u32] } else { vec![seed as u32, (seed >> 32) as u32] };
    let mut hash_const = INIT_A;
    let mut hashmix = |value: u32| -> u32 {
        let mut v = value ^ hash_const;
        hash_const = hash_const.wrapping_mul(MULT_A);
        v = v.wrapping_mul(hash_const);
        v ^ (v >> 16)
    };
    let mix = |x: u32, y: u32| -> u32 {
        let r = MIX_MULT_L.wrapping_mul(x).wrapping_sub(MIX_MULT_R.wrapping_mul(y));
        r ^ (r >> 16)
    };
    let mut pool = [0u32; 4];
    for (i, p) in pool.iter_mut().enumerate() {
        *p = hashmix(entropy.get(i).copied().unwrap_or(0));
    }
    for src in 0..4 {
        for dst in 0..4 {
            if src != dst {
                let h = hashmix(pool[src]);
                pool[dst] = mix(pool[dst], h);
            }
        }
    }
    for &e in entropy.iter().skip(4) {
        for dst in 0..4 {
            let h = hashmix(e);
            pool[dst] = mix(pool[dst], h);
        }
    }
    let mut hash_b = INIT_B;
    let mut words = [0u32; 8];
    for (i, w) in words.iter_mut().enumerate() {
        let mut v = pool[i % 4] ^ hash_b;
        hash_b = hash_b.wrapping_mul(MULT_B);
        v = v.wrapping_mul(hash_b);
        *w = v ^ (v >> 16);
    }
    [0, 1, 2, 3].map(|k| words[2 * k] as u64 | (words[2 * k + 1] as u64) << 32)
}
