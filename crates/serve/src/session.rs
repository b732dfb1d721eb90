//! One client's receding horizon, as [`diffpolicy_policy::policy::runner::RecedingHorizon`] keeps it
//! in process: the last T_o observations (T_o copies of the first at the start) and the
//! actions left of the last chunk, or, with temporal ensembling, the running ensemble.
//!
//! # Execution under an inference delay
//! A session runs one of the runner's strategies ([`Strategy`]) with a delay of d control steps,
//! chosen at `Reset`, with the runner's rules, so that a session and an in-process evaluation
//! execute the same actions from the same seeds, however the calls are timed:
//! - `sync`: a chunk is sampled when the queue is empty; the call that needs it waits for it;
//! - `async`: when the queue holds exactly d actions (and a chunk has run before), the next chunk
//!   is requested from this step's window and computed in the background while the client keeps
//!   calling; its actions from index T_o − 1 + d (the step it arrives at) queue behind the d
//!   left. A call that finds the queue empty waits for it (the robot waits: the chunk took
//!   longer than d steps);
//! - `rtc`, `rtc-step`, `rtc-inpaint`, `rtc-trained`: as `async`, with the next chunk sampled to
//!   continue the current one (its d committed actions frozen, the rest of the overlap guided or
//!   inpainted, or, for a prefix-trained policy, left to the network).
use std::collections::{BTreeMap, VecDeque};
use std::time::Instant;

use diffpolicy_policy::policy::{kept_for_continuation, Execution, Strategy};
use tch::Tensor;

use crate::batcher::{Continue, PendingChunk};
use crate::convert::stack_steps;
use crate::ensemble::TemporalEnsembler;

/// How a session's chunks follow each other.
pub enum Mode {
    /// One of the runner's strategies, with its delay in control steps.
    Chunks(Execution),
    /// ACT's temporal ensembling: a chunk every step, overlapping predictions averaged.
    Ensemble(TemporalEnsembler),
}

/// The queues of one session.
pub struct Session {
    n_obs_steps: usize,
    /// T_e: the actions each chunk executes.
    n_action_steps: usize,
    obs: VecDeque<BTreeMap<String, Tensor>>,
    actions: VecDeque<Vec<f32>>,
    mode: Mode,
    /// The whole horizon of the chunk being executed (`async` and `rtc` with a delay).
    chunk: Option<Vec<f32>>,
    /// The next chunk, requested early and not yet queued.
    pending: Option<PendingChunk>,
    /// When the session was last used (idle sessions may be evicted).
    pub last_used: Instant,
}

/// What [`Session::next_request`] asks the caller to do.
pub enum Need {
    /// Nothing: the queue holds the next action.
    Nothing,
    /// Sample a chunk now and wait for it (`sync`, an episode's first chunk, or an ensemble).
    Now,
    /// Request the next chunk and let it run in the background, continuing the current chunk
    /// when `Some` (real-time chunking).
    Early(Option<Continue>),
    /// Wait for the chunk requested earlier.
    Wait(PendingChunk),
}

impl Session {
    /// An empty session.
    pub fn new(n_obs_steps: usize, n_action_steps: usize, mode: Mode) -> Self {
        Self { n_obs_steps, n_action_steps, obs: VecDeque::new(), actions: VecDeque::new(), mode, chunk: None, pending: None, last_used: Instant::now() }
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

    /// What this step needs before an action can be popped (after [`Self::observe`] and
    /// [`Self::poll_pending`]).
    pub fn next_request(&mut self) -> Need {
        let Mode::Chunks(Execution { strategy, delay }) = self.mode else { return Need::Now };
        if let Some(p) = self.pending.take() {
            if self.actions.is_empty() {
                return Need::Wait(p);
            }
            self.pending = Some(p);
            return Need::Nothing;
        }
        if self.actions.is_empty() {
            return Need::Now;
        }
        match (&self.chunk, strategy) {
            (Some(prev), Strategy::Rtc(mode)) if self.actions.len() == delay => Need::Early(Some(Continue { prev: prev.clone(), delay, mode })),
            (Some(_), Strategy::Async) if self.actions.len() == delay => Need::Early(None),
            _ => Need::Nothing,
        }
    }

    /// Keeps the chunk requested early, to be queued when it arrives.
    pub fn set_pending(&mut self, pending: PendingChunk) {
        self.pending = Some(pending);
    }

    /// Queues a chunk requested early if it has arrived.
    ///
    /// # Errors
    /// The request failed (or the model thread dropped it): the session goes on as if it had
    /// not been made (the next chunk is sampled when the queue runs out).
    pub fn poll_pending(&mut self, da: usize, first_action_step: usize) -> Result<(), tonic::Status> {
        let Some(mut p) = self.pending.take() else { return Ok(()) };
        match p.try_recv() {
            Ok(reply) => self.push_early_chunk(&reply?.action_pred, da, first_action_step),
            Err(tokio::sync::oneshot::error::TryRecvError::Empty) => {
                self.pending = Some(p);
                Ok(())
            }
            Err(tokio::sync::oneshot::error::TryRecvError::Closed) => Err(tonic::Status::unavailable("the model thread dropped the request")),
        }
    }

    /// The observation window, (T_o, …) per feature.
    pub fn window(&self) -> BTreeMap<String, Tensor> {
        stack_steps(&self.obs.iter().collect::<Vec<_>>())
    }

    /// Takes a chunk sampled now: `action` (T_e actions) for the plain queue, `tail` (the
    /// predicted actions from this step to the horizon's end) for the ensemble, `full` (the
    /// whole horizon) to be continued later.
    pub fn push_chunk(&mut self, action: &[f32], tail: &[f32], full: &[f32], action_dim: usize) -> Option<Vec<f32>> {
        let rows = |v: &[f32]| v.chunks(action_dim).map(<[f32]>::to_vec).collect::<Vec<_>>();
        match &mut self.mode {
            Mode::Ensemble(e) => Some(e.update(&rows(tail))),
            Mode::Chunks(Execution { strategy, delay }) => {
                self.actions.extend(rows(action));
                if *strategy != Strategy::Sync && *delay > 0 {
                    self.chunk = Some(kept_for_continuation(full, false, *delay, action_dim));
                }
                None
            }
        }
    }

    /// Queues a chunk that was requested early: its T_e actions from the step it arrives at,
    /// index `first_action_step` + d of its horizon `full`.
    ///
    /// # Errors
    /// A chunk too short for the delay (the delay is checked at `Reset`, so not expected).
    pub fn push_early_chunk(&mut self, full: &[f32], da: usize, first_action_step: usize) -> Result<(), tonic::Status> {
        let Mode::Chunks(Execution { delay, .. }) = self.mode else { return Ok(()) };
        let from = first_action_step + delay;
        let slice = full
            .get(from * da..(from + self.n_action_steps) * da)
            .ok_or_else(|| tonic::Status::internal(format!("a chunk of {} steps cannot start {delay} steps late", full.len() / da.max(1))))?;
        self.actions.extend(slice.chunks(da.max(1)).map(<[f32]>::to_vec));
        self.chunk = Some(full.to_vec());
        Ok(())
    }

    /// The next queued action.
    pub fn pop_action(&mut self) -> Option<Vec<f32>> {
        self.actions.pop_front()
    }
}
