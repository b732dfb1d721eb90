//! One client's receding horizon, as [`diffpolicy_policy::policy::runner::RecedingHorizon`] keeps it
//! in process: the last T_o observations (T_o copies of the first at the start) and the
//! actions left of the last chunk, or, with temporal ensembling, the running ensemble.
use std::collections::{BTreeMap, VecDeque};
use std::time::Instant;

use tch::Tensor;

use crate::convert::stack_steps;
use crate::ensemble::TemporalEnsembler;

/// The queues of one session.
pub struct Session {
    n_obs_steps: usize,
    obs: VecDeque<BTreeMap<String, Tensor>>,
    actions: VecDeque<Vec<f32>>,
    ensemble: Option<TemporalEnsembler>,
    /// When the session was last used (idle sessions may be evicted).
    pub last_used: Instant,
}

impl Session {
    /// An empty session; `ensemble` turns on temporal ensembling.
    pub fn new(n_obs_steps: usize, ensemble: Option<TemporalEnsembler>) -> Self {
        Self { n_obs_steps, obs: VecDeque::new(), actions: VecDeque::new(), ensemble, last_used: Instant::now() }
    }

    /// Records the newest observation (per-step tensors by feature); the first one of an
    /// episode fills the whole queue.
    pub fn observe(&mut self, obs: BTreeMap<String, Tensor>) {
        self.last_used = Instant::now();
        if self.obs.is_empty() {
            for _ in 1..self.n_obs_steps {
                self.obs.push_back(obs.iter().map(|(k, t)| (k.clone(), t.shallow_clone())).collect());
            }
        }
        self.obs.push_back(obs);
        while self.obs.len() > self.n_obs_steps {
            self.obs.pop_front();
        }
    }

    /// Whether the next action needs a new chunk.
    pub fn needs_chunk(&self) -> bool {
        self.ensemble.is_some() || self.actions.is_empty()
    }

    /// The observation window, (T_o, …) per feature.
    pub fn window(&self) -> BTreeMap<String, Tensor> {
        stack_steps(&self.obs.iter().collect::<Vec<_>>())
    }

    /// Takes a new chunk: `action` (T_e actions) for the plain queue, `tail` (the predicted
    /// actions from this step to the horizon's end) for the ensemble.
    pub fn push_chunk(&mut self, action: &[f32], tail: &[f32], action_dim: usize) -> Option<Vec<f32>> {
        let rows = |v: &[f32]| v.chunks(action_dim).map(<[f32]>::to_vec).collect::<Vec<_>>();
        match &mut self.ensemble {
            Some(e) => Some(e.update(&rows(tail))),
            None => {
                self.actions.extend(rows(action));
                None
            }
        }
    }

    /// The next queued action.
    pub fn pop_action(&mut self) -> Option<Vec<f32>> {
        self.actions.pop_front()
    }
}
