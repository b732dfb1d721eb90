//! Demonstrations from the scripted expert, recorded into diffusion_policy's zarr replay-buffer
//! layout (the same keys, dtypes and chunking as `pusht_expert_v0.zarr`, docs/PUSHT.md §3).
//!
//! Recording follows diffusion_policy's `demo_pusht.py`: at each step the frame, state and
//! keypoints are those *before* the action, `n_contacts` is `ceil(contacts of the previous
//! step / 10)`, the terminating step is included, and episodes that do not succeed within
//! `max_steps` are skipped (their seeds are reported).
use std::path::{Path, PathBuf};
use std::time::Instant;

use diffpolicy_replay_buffer::{write_replay_buffer, Column, Field, ReplayBuffer};
use serde::Serialize;

use crate::env::{EnvConfig, PushTEnv};
use crate::error::PushTError;
use crate::expert::PushTExpert;
use crate::keypoints::block_keypoints;
use crate::render::Renderer;
use crate::reset::ResetDistribution;

/// What to generate.
#[derive(Clone, Debug)]
pub struct DemoOptions {
    pub n_episodes: usize,
    /// Env seeds start here and increase by one per attempt.
    pub start_seed: u64,
    pub max_steps: usize,
    /// Seed of the expert's own random choices (its multimodality).
    pub expert_seed: u64,
    /// Record `data/img` (96×96 RGB frames).
    pub with_images: bool,
    pub reset: ResetDistribution,
    /// Replace an existing output folder.
    pub overwrite: bool,
}

impl Default for DemoOptions {
    fn default() -> Self {
        Self {
            n_episodes: 200,
            start_seed: 0,
            max_steps: 300,
            expert_seed: 2024,
            with_images: true,
            reset: ResetDistribution::GymPushT,
            overwrite: false,
        }
    }
}

/// What was generated.
#[derive(Clone, Debug, Serialize)]
pub struct DemoSummary {
    pub path: PathBuf,
    pub n_episodes: usize,
    pub n_steps: usize,
    pub seeds: Vec<u64>,
    pub failed_seeds: Vec<u64>,
    pub episode_lengths: Vec<usize>,
    pub wall_s: f64,
}

/// Runs the expert and writes a replay buffer to `path`. `progress(k)` is called after each
/// accepted episode.
pub fn generate_demos(path: &Path, opts: &DemoOptions, mut progress: impl FnMut(usize)) -> Result<DemoSummary, PushTError> {
    let t0 = Instant::now();
    let mut env = PushTEnv::new(EnvConfig { reset_distribution: opts.reset, max_episode_steps: opts.max_steps });
    let mut expert = PushTExpert::new(opts.expert_seed);
    let mut renderer = Renderer::new();
    let (mut img, mut state, mut keypoint, mut action, mut n_contacts) = (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mut ends: Vec<i64> = Vec::new();
    let (mut seeds, mut failed, mut lengths) = (Vec::new(), Vec::new(), Vec::new());
    let mut seed = opts.start_seed;
    let mut frame = vec![0u8; 96 * 96 * 3];
    while ends.len() < opts.n_episodes {
        let mut s = env.reset(seed);
        expert.reset();
        let rows_before = state.len() / 5;
        let mut contacts = 0usize;
        let mut ok = false;
        for _ in 0..opts.max_steps {
            let a = expert.act(&s);
            if opts.with_images {
                renderer.render_obs_96_into(&s, &mut frame);
                img.extend_from_slice(&frame);
            }
            state.extend(s.iter().map(|&v| v as f32));
            keypoint.extend(block_keypoints([s[2], s[3], s[4]]).iter().flatten().map(|&v| v as f32));
            action.extend(a.iter().map(|&v| v as f32));
            n_contacts.push(contacts.div_ceil(10) as f32);
            let info = env.step(a);
            contacts = info.contact_points;
            s = env.raw_state();
            if info.terminated {
                ok = true;
                break;
            }
        }
        if ok {
            let rows = state.len() / 5;
            ends.push(rows as i64);
            seeds.push(seed);
            lengths.push(rows - rows_before);
            progress(ends.len());
        } else {
            let keep = rows_before;
            state.truncate(keep * 5);
            keypoint.truncate(keep * 18);
            action.truncate(keep * 2);
            n_contacts.truncate(keep);
            img.truncate(if opts.with_images { keep * 96 * 96 * 3 } else { 0 });
            failed.push(seed);
        }
        seed += 1;
    }
    let mut fields = vec![
        Field::new("state", &[5], Column::F32(&state)),
        Field::new("keypoint", &[9, 2], Column::F32(&keypoint)),
        Field::new("action", &[2], Column::F32(&action)),
        Field::new("n_contacts", &[1], Column::F32(&n_contacts)),
    ];
    if opts.with_images {
        fields.insert(0, Field::new("img", &[96, 96, 3], Column::U8(&img)));
    }
    let path = write_replay_buffer(path, &fields, &ends, opts.overwrite)?;
    Ok(DemoSummary {
        path,
        n_episodes: ends.len(),
        n_steps: state.len() / 5,
        seeds,
        failed_seeds: failed,
        episode_lengths: lengths,
        wall_s: t0.elapsed().as_secs_f64(),
    })
}

/// One recorded episode of a replay buffer: its float32 states widened to f64, and actions.
pub fn read_episode(path: &Path, index: usize) -> Result<(Vec<[f64; 5]>, Vec<[f64; 2]>), PushTError> {
    let rb = ReplayBuffer::open(path)?;
    if index >= rb.n_episodes() {
        return Err(PushTError::EpisodeOutOfRange { path: path.to_path_buf(), index, n_episodes: rb.n_episodes() });
    }
    let states: Vec<f32> = rb.read_episode("state", index)?;
    let actions: Vec<f32> = rb.read_episode("action", index)?;
    let states = states.chunks_exact(5).map(|c| std::array::from_fn(|i| c[i] as f64)).collect();
    let actions = actions.chunks_exact(2).map(|c| [c[0] as f64, c[1] as f64]).collect();
    Ok((states, actions))
}
