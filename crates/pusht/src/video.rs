//! Rollout videos: an episode's states as an animated GIF of the 512-px view, with the goal,
//! the action target (red cross) and the coverage drawn on every frame.
use std::path::Path;

use crate::coverage::coverage;
use crate::error::PushTError;
use crate::render::{write_rollout_gif_opts, FrameInfo, GifOptions};

/// Frames for `states[i]` with `actions[i]` (the action taken from that state, if any).
pub fn episode_frames(states: &[[f64; 5]], actions: &[[f64; 2]]) -> Vec<FrameInfo> {
    states
        .iter()
        .enumerate()
        .map(|(i, s)| FrameInfo {
            state: *s,
            action: actions.get(i).copied(),
            coverage: Some(coverage([s[2], s[3], s[4]])),
            label: Some(format!("t {i}")),
        })
        .collect()
}

/// Writes the episode as a GIF at `fps` (10 = real time), `size` px square (512, 256 or 128).
pub fn write_episode_gif(path: &Path, states: &[[f64; 5]], actions: &[[f64; 2]], fps: f64, size: usize) -> Result<(), PushTError> {
    let frames = episode_frames(states, actions);
    let opts = GifOptions { fps, size, ..GifOptions::default() };
    write_rollout_gif_opts(path, &frames, opts)?;
    Ok(())
}
