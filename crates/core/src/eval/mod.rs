//! Closed-loop evaluation of policies in their environments.
pub mod obstacle;
pub mod pusht;

use serde::{Deserialize, Serialize};

/// What every `eval.json` starts with: which policy was evaluated, how, and how long it took.
#[derive(Serialize, Deserialize, Clone, Debug)]
pub struct RunInfo {
    pub task: String,
    pub checkpoint: Option<String>,
    pub config_hash: Option<String>,
    pub policy_kind: String,
    pub num_inference_steps: usize,
    pub n_episodes: usize,
    pub wall_s: f64,
    /// Batched policy calls (re-plans) made.
    pub policy_calls: usize,
}

impl RunInfo {
    /// Records the checkpoint and config a report belongs to.
    pub fn set_source(&mut self, checkpoint: &std::path::Path, cfg: &crate::config::RunConfig) {
        self.checkpoint = Some(checkpoint.display().to_string());
        self.config_hash = Some(cfg.hash());
    }
}
