//! `VecPushT`: N independent Push-T environments stepped together.
//!
//! The evaluation interface: one policy query per step for all N envs. Each env has its own reset
//! seed, done flag, and running maximum of the reward (DP's score is the per-episode maximum
//! reward averaged over episodes). Envs share nothing but code; iteration order is the env index,
//! so results are deterministic. A finished env (terminated or truncated) is frozen: later
//! `step` calls leave it untouched and report it as done, until `reset`.
use crate::env::{EnvConfig, ObsType, Observation, PushTEnv, StepInfo};
use crate::error::PushTError;

/// A batch of environments.
#[derive(Clone, Debug)]
pub struct VecPushT {
    envs: Vec<PushTEnv>,
    seeds: Vec<u64>,
    done: Vec<bool>,
    success: Vec<bool>,
    max_reward: Vec<f64>,
    last: Vec<Option<StepInfo>>,
}

impl VecPushT {
    /// `n` environments with the same configuration.
    pub fn new(n: usize, config: EnvConfig) -> VecPushT {
        VecPushT {
            envs: (0..n).map(|_| PushTEnv::new(config)).collect(),
            seeds: vec![0; n],
            done: vec![false; n],
            success: vec![false; n],
            max_reward: vec![0.0; n],
            last: vec![None; n],
        }
    }

    /// Number of environments.
    pub fn len(&self) -> usize {
        self.envs.len()
    }

    /// True when the batch is empty.
    pub fn is_empty(&self) -> bool {
        self.envs.is_empty()
    }

    /// Resets env `i` with `seeds[i]` (one seed per env). Returns the raw states.
    pub fn reset(&mut self, seeds: &[u64]) -> Result<Vec<[f64; 5]>, PushTError> {
        if seeds.len() != self.envs.len() {
            return Err(PushTError::BatchSize { what: "seeds", expected: self.envs.len(), found: seeds.len() });
        }
        let mut out = Vec::with_capacity(seeds.len());
        for (i, &s) in seeds.iter().enumerate() {
            out.push(self.envs[i].reset(s));
            self.seeds[i] = s;
            self.done[i] = false;
            self.success[i] = false;
            self.max_reward[i] = 0.0;
            self.last[i] = None;
        }
        Ok(out)
    }

    /// Resets only the envs with `mask[i]`, env `i` with `seeds[i]` (the others keep running).
    pub fn reset_some(&mut self, mask: &[bool], seeds: &[u64]) -> Result<(), PushTError> {
        let n = self.envs.len();
        if mask.len() != n {
            return Err(PushTError::BatchSize { what: "mask entries", expected: n, found: mask.len() });
        }
        if seeds.len() != n {
            return Err(PushTError::BatchSize { what: "seeds", expected: n, found: seeds.len() });
        }
        for i in 0..n {
            if mask[i] {
                self.envs[i].reset(seeds[i]);
                self.seeds[i] = seeds[i];
                self.done[i] = false;
                self.success[i] = false;
                self.max_reward[i] = 0.0;
                self.last[i] = None;
            }
        }
        Ok(())
    }

    /// Steps every env that is not done with its action. Returns per-env step info (`None` for
    /// envs that were already done before this call).
    pub fn step(&mut self, actions: &[[f64; 2]]) -> Result<Vec<Option<StepInfo>>, PushTError> {
        if actions.len() != self.envs.len() {
            return Err(PushTError::BatchSize { what: "actions", expected: self.envs.len(), found: actions.len() });
        }
        let mut out = Vec::with_capacity(actions.len());
        for (i, action) in actions.iter().enumerate() {
            if self.done[i] {
                out.push(None);
                continue;
            }
            let info = self.envs[i].step(*action);
            self.max_reward[i] = self.max_reward[i].max(info.reward);
            self.success[i] |= info.terminated;
            self.done[i] = info.terminated || info.truncated;
            self.last[i] = Some(info);
            out.push(Some(info));
        }
        Ok(out)
    }

    /// Observations of all envs (done envs report their final state).
    pub fn observe(&self, kind: ObsType) -> Result<Vec<Observation>, PushTError> {
        self.envs.iter().map(|e| e.observe(kind)).collect()
    }

    /// `state` observations of all envs (angle mod 2π), without allocation per env.
    pub fn state_obs(&self) -> Vec<[f64; 5]> {
        self.envs.iter().map(|e| e.state_obs()).collect()
    }

    /// Raw states (unwrapped angle) of all envs.
    pub fn raw_states(&self) -> Vec<[f64; 5]> {
        self.envs.iter().map(|e| e.raw_state()).collect()
    }

    /// Done flags.
    pub fn done(&self) -> &[bool] {
        &self.done
    }

    /// True when every env is done.
    pub fn all_done(&self) -> bool {
        self.done.iter().all(|&d| d)
    }

    /// Whether each env has terminated successfully in this episode.
    pub fn success(&self) -> &[bool] {
        &self.success
    }

    /// Running per-env maximum reward of the current episode.
    pub fn max_reward(&self) -> &[f64] {
        &self.max_reward
    }

    /// Seeds of the current episodes.
    pub fn seeds(&self) -> &[u64] {
        &self.seeds
    }

    /// The last step info of each env.
    pub fn last_info(&self) -> &[Option<StepInfo>] {
        &self.last
    }

    /// Access to env `i`.
    pub fn env(&self, i: usize) -> Option<&PushTEnv> {
        self.envs.get(i)
    }
}
