//! Receding-horizon execution (Chi et al. 2023, §3.1), batched over environments.
//!
//! Each environment keeps an observation queue of length T_o, filled at reset by repeating the
//! first observation (as diffusion_policy's MultiStepWrapper and LeRobot's `populate_queues`),
//! and an action queue. When an environment's action queue is empty the policy samples a
//! `horizon`-long chunk from its queued observations and the queue is refilled with the
//! T_e actions starting at index T_o − 1; all environments that need a plan are sampled in one
//! batched call.
//!
//! A visuomotor policy also keeps T_o camera frames per environment (uint8 HWC, every camera's
//! frame one after the other), turned into one (B, T_o, N, C, H, W) float batch per call.
//!
//! A recurrent policy (LSTM-GMM) instead steps every environment each call with its newest
//! observation, carrying one batched LSTM state; all environments must then be reset together.
use std::collections::VecDeque;
use std::time::Instant;

use tch::{Kind, Tensor};

use super::dispatch::Policy;
use super::lstm_gmm::RnnState;
use crate::diffusion::NoiseSource;

/// Observation and action queues for `n` environments.
pub struct RecedingHorizon {
    n_obs_steps: usize,
    obs_dim: usize,
    action_dim: usize,
    obs: Vec<VecDeque<Vec<f32>>>,
    /// Camera frames per environment, for a visuomotor policy: (cameras, (C, H, W)).
    image_layout: Option<(usize, [usize; 3])>,
    images: Vec<VecDeque<Vec<u8>>>,
    actions: Vec<VecDeque<Vec<f32>>>,
    /// The batched recurrent state (recurrent policies only).
    rnn: Option<RnnState>,
    /// Number of batched policy calls made so far.
    pub plans: usize,
    /// Seconds spent inside those policy calls.
    pub policy_s: f64,
}

impl RecedingHorizon {
    pub fn new(n_envs: usize, policy: &Policy) -> Self {
        Self {
            n_obs_steps: policy.cfg.n_obs_steps,
            obs_dim: policy.obs_dim,
            action_dim: policy.action_dim,
            obs: vec![VecDeque::new(); n_envs],
            image_layout: policy.image_config().map(|i| {
                let [c, h, w] = i.encoder.image_shape;
                (i.cameras.len(), [c as usize, h as usize, w as usize])
            }),
            images: vec![VecDeque::new(); n_envs],
            actions: vec![VecDeque::new(); n_envs],
            rnn: None,
            plans: 0,
            policy_s: 0.0,
        }
    }

    /// Starts environment `i` from its first observation.
    pub fn reset(&mut self, i: usize, first_obs: &[f32]) {
        self.obs[i] = std::iter::repeat(first_obs.to_vec()).take(self.n_obs_steps).collect();
        self.actions[i].clear();
        self.rnn = None;
    }

    /// Records the newest observation of environment `i`.
    pub fn observe(&mut self, i: usize, obs: &[f32]) {
        let q = &mut self.obs[i];
        q.push_back(obs.to_vec());
        while q.len() > self.n_obs_steps {
            q.pop_front();
        }
    }

    /// Starts environment `i`'s camera queue from its first frames (every camera's uint8 HWC
    /// frame, concatenated), for a visuomotor policy.
    pub fn reset_images(&mut self, i: usize, first: &[u8]) {
        self.images[i] = std::iter::repeat(first.to_vec()).take(self.n_obs_steps).collect();
    }

    /// Records environment `i`'s newest camera frames.
    pub fn observe_images(&mut self, i: usize, frames: &[u8]) {
        let q = &mut self.images[i];
        q.push_back(frames.to_vec());
        while q.len() > self.n_obs_steps {
            q.pop_front();
        }
    }

    /// The queued frames of environments `envs` as (B, T_o, N, C, H, W) in [0, 1].
    fn image_batch(&self, envs: &[usize]) -> anyhow::Result<Option<Tensor>> {
        let Some((n, [c, h, w])) = self.image_layout else { return Ok(None) };
        let per = n * c * h * w;
        let mut bytes = Vec::with_capacity(envs.len() * self.n_obs_steps * per);
        for &i in envs {
            let q = &self.images[i];
            anyhow::ensure!(q.len() == self.n_obs_steps, "receding horizon: environment {i} has {} camera frames queued, the policy needs {}", q.len(), self.n_obs_steps);
            for f in q {
                anyhow::ensure!(f.len() == per, "receding horizon: a frame of {} bytes, expected {n} camera(s) of {h}x{w}x{c}", f.len());
                bytes.extend_from_slice(f);
            }
        }
        Ok(Some(crate::data::dataset::frames_to_tensor(&bytes, [envs.len(), self.n_obs_steps, n], [c, h, w])?))
    }

    /// The next action of every environment marked `active` (`None` for inactive ones),
    /// re-planning in one batched call for those whose action queue ran out.
    pub fn act(
        &mut self,
        policy: &Policy,
        active: &[bool],
        num_inference_steps: usize,
        noise: &mut dyn NoiseSource,
    ) -> anyhow::Result<Vec<Option<Vec<f32>>>> {
        let t0 = Instant::now();
        let out = if policy.is_recurrent() {
            self.act_recurrent(policy, active, noise)
        } else {
            self.act_chunked(policy, active, num_inference_steps, noise)
        };
        self.policy_s += t0.elapsed().as_secs_f64();
        out
    }

    fn act_recurrent(&mut self, policy: &Policy, active: &[bool], noise: &mut dyn NoiseSource) -> anyhow::Result<Vec<Option<Vec<f32>>>> {
        let n = self.obs.len();
        let mut flat = Vec::with_capacity(n * self.obs_dim);
        for q in &self.obs {
            let newest = q.back().ok_or_else(|| anyhow::anyhow!("receding horizon: an environment was not reset"))?;
            flat.extend_from_slice(newest);
        }
        let obs = Tensor::from_slice(&flat).reshape([n as i64, self.obs_dim as i64]).to_device(policy.device());
        let a = policy.step_recurrent(&obs, &mut self.rnn, noise)?;
        let vals = to_vec(&a)?;
        self.plans += 1;
        let da = self.action_dim;
        Ok((0..n).map(|i| active[i].then(|| vals[i * da..(i + 1) * da].to_vec())).collect())
    }

    fn act_chunked(
        &mut self,
        policy: &Policy,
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
            let images = self.image_batch(&need)?.map(|t| t.to_device(policy.device()));
            let chunk = policy.predict_action(&obs, images.as_ref(), num_inference_steps, noise)?;
            let te = chunk.action.size()[1] as usize;
            let vals = to_vec(&chunk.action)?;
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

/// A tensor's values as f32, on the CPU.
fn to_vec(t: &Tensor) -> anyhow::Result<Vec<f32>> {
    let a = t.f_to_device(tch::Device::Cpu)?.f_to_kind(Kind::Float)?.f_contiguous()?;
    let mut vals = vec![0f32; a.numel()];
    a.f_copy_data(&mut vals, a.numel())?;
    Ok(vals)
}
