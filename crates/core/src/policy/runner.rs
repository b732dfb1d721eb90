//! Receding-horizon execution (Chi et al. 2023, §3.1), batched over environments.
//!
//! Each environment keeps an observation queue of length T_o, filled at reset by repeating the
//! first observation (as diffusion_policy's MultiStepWrapper and LeRobot's `populate_queues`),
//! and an action queue. When an environment's action queue is empty the policy samples a
//! `horizon`-long chunk from its queued observations and the queue is refilled with the
//! T_e actions starting at index T_o − 1; all environments that need a plan are sampled in one
//! batched call.
use std::collections::VecDeque;

use tch::{Kind, Tensor};

use super::diffusion::UnetPolicy;
use crate::diffusion::NoiseSource;

/// Observation and action queues for `n` environments.
pub struct RecedingHorizon {
    n_obs_steps: usize,
    obs_dim: usize,
    action_dim: usize,
    obs: Vec<VecDeque<Vec<f32>>>,
    actions: Vec<VecDeque<Vec<f32>>>,
    /// Number of batched policy calls made so far.
    pub plans: usize,
}

impl RecedingHorizon {
    pub fn new(n_envs: usize, policy: &UnetPolicy) -> Self {
        Self {
            n_obs_steps: policy.cfg.n_obs_steps,
            obs_dim: policy.obs_dim,
            action_dim: policy.action_dim,
            obs: vec![VecDeque::new(); n_envs],
            actions: vec![VecDeque::new(); n_envs],
            plans: 0,
        }
    }

    /// Starts environment `i` from its first observation.
    pub fn reset(&mut self, i: usize, first_obs: &[f32]) {
        self.obs[i] = std::iter::repeat(first_obs.to_vec()).take(self.n_obs_steps).collect();
        self.actions[i].clear();
    }

    /// Records the newest observation of environment `i`.
    pub fn observe(&mut self, i: usize, obs: &[f32]) {
        let q = &mut self.obs[i];
        q.push_back(obs.to_vec());
        while q.len() > self.n_obs_steps {
            q.pop_front();
        }
    }

    /// The next action of every environment marked `active` (`None` for inactive ones),
    /// re-planning in one batched call for those whose action queue ran out.
    pub fn act(
        &mut self,
        policy: &UnetPolicy,
        active: &[bool],
        num_inference_steps: usize,
        noise: &mut dyn NoiseSource,
    ) -> anyhow::Result<Vec<Option<Vec<f32>>>> {
        let need: Vec<usize> = (0..self.obs.len()).filter(|&i| active[i] && self.actions[i].is_empty()).collect();
        if !need.is_empty() {
            let mut flat = Vec::with_capacity(need.len() * self.n_obs_steps * self.obs_dim);
            for &i in &need {
                for o in &self.obs[i] {
                    flat.extend_from_slice(o);
                }
            }
            let obs = Tensor::from_slice(&flat)
                .reshape([need.len() as i64, self.n_obs_steps as i64, self.obs_dim as i64])
                .to_device(policy.device());
            let chunk = policy.predict_action(&obs, num_inference_steps, noise)?;
            let a = chunk.action.to_device(tch::Device::Cpu).to_kind(Kind::Float).contiguous();
            let te = a.size()[1] as usize;
            let mut vals = vec![0f32; a.numel()];
            a.f_copy_data(&mut vals, a.numel())?;
            for (k, &i) in need.iter().enumerate() {
                for s in 0..te {
                    let off = (k * te + s) * self.action_dim;
                    self.actions[i].push_back(vals[off..off + self.action_dim].to_vec());
                }
            }
            self.plans += 1;
        }
        Ok((0..self.obs.len()).map(|i| if active[i] { self.actions[i].pop_front() } else { None }).collect())
    }
}
