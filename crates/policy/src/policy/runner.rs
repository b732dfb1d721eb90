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
//!
//! # Inference delay ([`Execution`])
//! On a robot, sampling a chunk takes time. With a delay of d control steps the runner models it
//! deterministically, as a robot would see it:
//! - `sync`: the robot waits d steps for every chunk (the closed loop is today's; the waiting is
//!   counted in [`RecedingHorizon::wait_steps`]);
//! - `async`: the next chunk is requested while the current one still has d actions left, from
//!   the observation of that moment; those d actions run during the delay, and the new chunk is
//!   executed from its index T_o − 1 + d (the step it arrives at). No waiting after an episode's
//!   first chunk;
//! - `rtc`: as `async`, with the next chunk sampled to continue the current one (real-time
//!   chunking: the d committed actions frozen, the rest of the overlap guided;
//!   [`crate::diffusion::guidance`]).
//!
//! Each chunk runs T_e actions whichever the strategy, so the chunks are requested every T_e
//! steps; d ≤ T − T_e − (T_o − 1). With d = 0 all three are the same loop, bit for bit. The
//! executed actions are kept per environment for the smoothness figures ([`Smoothness`]).
use std::collections::VecDeque;
use std::time::Instant;

use tch::{Kind, Tensor};

use super::diffusion::Continuation;
use super::dispatch::Policy;
use super::lstm_gmm::RnnState;
use crate::diffusion::{GuideMode, NoiseSource};

/// How chunks follow each other under an inference delay (module docs).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Strategy {
    Sync,
    Async,
    /// Real-time chunking, with the paper's guidance or inpainting only.
    Rtc(GuideMode),
}

impl Strategy {
    /// Every strategy's name, as [`Strategy::parse`] reads them (and `--execution` offers them).
    pub const NAMES: [&'static str; 6] = ["sync", "async", "rtc", "rtc-step", "rtc-inpaint", "rtc-trained"];

    /// `sync`, `async`, `rtc` (guided, β = 5), `rtc-step` (guided, the weight clipped per step),
    /// `rtc-inpaint` or `rtc-trained` (a policy trained with `policy.prefix_conditioning`).
    pub fn parse(name: &str) -> anyhow::Result<Self> {
        Ok(match name {
            "sync" => Self::Sync,
            "async" => Self::Async,
            "rtc" => Self::Rtc(GuideMode::Vjp { beta: 5.0 }),
            "rtc-step" => Self::Rtc(GuideMode::VjpPerStep),
            "rtc-inpaint" => Self::Rtc(GuideMode::Inpaint),
            "rtc-trained" => Self::Rtc(GuideMode::Trained),
            other => anyhow::bail!("execution `{other}`: expected one of {}", Self::NAMES.join(", ")),
        })
    }

    pub fn name(&self) -> &'static str {
        match self {
            Self::Sync => "sync",
            Self::Async => "async",
            Self::Rtc(GuideMode::Vjp { .. }) => "rtc",
            Self::Rtc(GuideMode::VjpPerStep) => "rtc-step",
            Self::Rtc(GuideMode::Inpaint) => "rtc-inpaint",
            Self::Rtc(GuideMode::Trained) => "rtc-trained",
        }
    }
}

/// The execution strategy and the inference delay in control steps.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Execution {
    pub strategy: Strategy,
    pub delay: usize,
}

impl Execution {
    /// The longest delay a chunk of `horizon` steps can take when it executes `n_action_steps`
    /// actions from index `start`: the new chunk must still hold them after the d committed ones.
    pub fn max_delay(horizon: usize, start: usize, n_action_steps: usize) -> usize {
        horizon.saturating_sub(start + n_action_steps)
    }
}

/// The chunk to keep for a later continuation: `full` (the whole horizon, `action_dim` values
/// per step) as it will be continued. A continued chunk is kept as it is: the next one is
/// requested T_e steps after it and takes it shifted by T_e. An episode's first chunk (or any
/// chunk sampled while the robot waited) runs from index T_o − 1 instead of T_o − 1 + d, so its
/// successor is requested T_e − d steps after it: it is kept shifted d steps later (its first
/// step repeated in front), which puts every kept chunk on the same clock and lets one shift of
/// T_e serve both (without it, the second chunk of every episode would be continued from the
/// wrong actions, d steps off).
pub fn kept_for_continuation(full: &[f32], started_late: bool, delay: usize, action_dim: usize) -> Vec<f32> {
    if started_late || delay == 0 || full.len() < action_dim {
        return full.to_vec();
    }
    let steps = full.len() / action_dim.max(1);
    let d = delay.min(steps);
    let mut kept = Vec::with_capacity(full.len());
    for _ in 0..d {
        kept.extend_from_slice(&full[..action_dim]);
    }
    kept.extend_from_slice(&full[..(steps - d) * action_dim]);
    kept
}

impl Default for Execution {
    fn default() -> Self {
        Self { strategy: Strategy::Sync, delay: 0 }
    }
}

/// How an evaluation's chunks were executed, as `eval.json` records it.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ExecutionReport {
    /// The strategy ([`Strategy::name`]) and the simulated delay in control steps.
    #[serde(default = "sync_name")]
    pub execution: String,
    #[serde(default)]
    pub delay_steps: usize,
    /// Control steps robots spent waiting for chunks (`sync`, and every episode's first chunk),
    /// summed over episodes.
    #[serde(default)]
    pub wait_steps: usize,
    /// The executed actions' boundary jump and jerk.
    #[serde(default)]
    pub smoothness: Smoothness,
}

fn sync_name() -> String {
    "sync".into()
}

impl Default for ExecutionReport {
    fn default() -> Self {
        Self { execution: sync_name(), delay_steps: 0, wait_steps: 0, smoothness: Smoothness::default() }
    }
}

/// Smoothness of the executed actions, pooled over environments (raw action units²).
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Smoothness {
    /// Mean squared jump ‖a_b − a_{b−1}‖² at the chunk boundaries b (the first action of every
    /// chunk but an episode's first).
    pub boundary_jump: f64,
    /// Mean squared jerk ‖a_t − 3a_{t−1} + 3a_{t−2} − a_{t−3}‖² over every episode.
    pub jerk: f64,
    /// Chunk boundaries counted.
    pub boundaries: usize,
    /// Jerk terms counted (steps from each episode's fourth on).
    #[serde(default)]
    pub jerk_terms: usize,
}

impl Smoothness {
    /// The figures of several runs pooled, each mean weighted by its count (as one run over all
    /// of them would give).
    pub fn pooled(parts: &[Smoothness]) -> Smoothness {
        let (nj, nk) = (parts.iter().map(|s| s.boundaries).sum::<usize>(), parts.iter().map(|s| s.jerk_terms).sum::<usize>());
        let jump = parts.iter().map(|s| s.boundary_jump * s.boundaries as f64).sum::<f64>() / nj.max(1) as f64;
        let jerk = parts.iter().map(|s| s.jerk * s.jerk_terms as f64).sum::<f64>() / nk.max(1) as f64;
        Smoothness { boundary_jump: jump, jerk, boundaries: nj, jerk_terms: nk }
    }
}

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
    execution: Execution,
    /// Each environment's last chunk, raw (T × Da), for `rtc`.
    chunks: Vec<Option<Vec<f32>>>,
    /// Each environment's executed actions since its reset, and where chunks began among them.
    executed: Vec<Vec<Vec<f32>>>,
    boundaries: Vec<Vec<usize>>,
    /// Control steps robots spent waiting for a chunk (`delay` per synchronous request).
    pub wait_steps: usize,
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
            execution: Execution::default(),
            chunks: vec![None; n_envs],
            executed: vec![Vec::new(); n_envs],
            boundaries: vec![Vec::new(); n_envs],
            wait_steps: 0,
            rnn: None,
            plans: 0,
            policy_s: 0.0,
        }
    }

    /// Runs the chunks with `execution` from now on (before the first `act`).
    ///
    /// # Errors
    /// A delay that leaves no room in the horizon, or a recurrent policy with a delay.
    pub fn set_execution(&mut self, policy: &Policy, execution: Execution) -> anyhow::Result<()> {
        let (h, start, te) = (policy.cfg.horizon, policy.cfg.n_obs_steps.saturating_sub(1), policy.cfg.n_action_steps);
        if execution != Execution::default() {
            anyhow::ensure!(!policy.is_recurrent(), "--execution/--delay-steps: a recurrent ({}) policy acts every step; it has no chunks to overlap", policy.kind().name());
            let max = Execution::max_delay(h, start, te);
            anyhow::ensure!(
                start + execution.delay + te <= h,
                "--delay-steps {}: a chunk of horizon {h} executes {te} actions from index {start}, so the delay can be at most {max}",
                execution.delay
            );
            if execution.strategy == Strategy::Rtc(GuideMode::Trained) {
                let trained = policy.cfg.prefix_trained_delay();
                anyhow::ensure!(
                    execution.delay <= trained,
                    "--execution rtc-trained --delay-steps {}: the policy was trained to continue prefixes of at most {trained} steps (policy.prefix_conditioning.max_delay{})",
                    execution.delay,
                    if trained == 0 { "; it was trained without prefix conditioning" } else { "" }
                );
            }
        }
        self.execution = execution;
        Ok(())
    }

    pub fn execution(&self) -> Execution {
        self.execution
    }

    /// Starts environment `i` from its first observation.
    pub fn reset(&mut self, i: usize, first_obs: &[f32]) {
        self.obs[i] = std::iter::repeat(first_obs.to_vec()).take(self.n_obs_steps).collect();
        self.actions[i].clear();
        self.chunks[i] = None;
        self.executed[i].clear();
        self.boundaries[i].clear();
        self.rnn = None;
    }

    /// The executed actions of environment `i` since its reset.
    pub fn executed(&self, i: usize) -> &[Vec<f32>] {
        &self.executed[i]
    }

    /// Where the chunks began among environment `i`'s executed actions (the first excluded).
    pub fn chunk_starts(&self, i: usize) -> &[usize] {
        &self.boundaries[i]
    }

    /// The last chunk of environment `i` kept to be continued (`async` and `rtc` with a delay;
    /// raw actions over the horizon, [`kept_for_continuation`]'s clock).
    pub fn kept_chunk(&self, i: usize) -> Option<&[f32]> {
        self.chunks.get(i)?.as_deref()
    }

    /// The strategy, the delay, the waiting and the smoothness so far.
    pub fn execution_report(&self) -> ExecutionReport {
        ExecutionReport { execution: self.execution.strategy.name().into(), delay_steps: self.execution.delay, wait_steps: self.wait_steps, smoothness: self.smoothness() }
    }

    /// The boundary jump and the jerk of the executed actions, pooled over environments.
    pub fn smoothness(&self) -> Smoothness {
        let sq = |v: &mut dyn Iterator<Item = f32>| v.map(|x| f64::from(x) * f64::from(x)).sum::<f64>();
        let (mut jump, mut nj, mut jerk, mut nk) = (0.0, 0usize, 0.0, 0usize);
        for (acts, bounds) in self.executed.iter().zip(&self.boundaries) {
            for &b in bounds.iter().filter(|&&b| b >= 1 && b < acts.len()) {
                jump += sq(&mut acts[b].iter().zip(&acts[b - 1]).map(|(x, y)| x - y));
                nj += 1;
            }
            for t in 3..acts.len() {
                let (a, b, c, d) = (&acts[t], &acts[t - 1], &acts[t - 2], &acts[t - 3]);
                jerk += sq(&mut (0..a.len()).map(|k| a[k] - 3.0 * b[k] + 3.0 * c[k] - d[k]));
                nk += 1;
            }
        }
        Smoothness { boundary_jump: jump / nj.max(1) as f64, jerk: jerk / nk.max(1) as f64, boundaries: nj, jerk_terms: nk }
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
        for (i, q) in self.obs.iter().enumerate() {
            match q.back() {
                Some(newest) => flat.extend_from_slice(newest),
                // An environment not started yet (evaluations in waves) rides along on zeros.
                None if !active[i] => flat.extend(std::iter::repeat_n(0.0, self.obs_dim)),
                None => anyhow::bail!("receding horizon: environment {i} was not reset"),
            }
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
        let Execution { strategy, delay } = self.execution;
        // An environment continues its chunk (asynchronously) when `delay` actions are left;
        // it starts afresh, waiting, when none is (an episode's first chunk, or `sync`).
        let continues = |i: usize, q: &VecDeque<Vec<f32>>, chunk: &Option<Vec<f32>>| strategy != Strategy::Sync && delay > 0 && q.len() == delay && chunk.is_some() && active[i];
        let need: Vec<usize> = (0..self.obs.len()).filter(|&i| active[i] && (self.actions[i].is_empty() || continues(i, &self.actions[i], &self.chunks[i]))).collect();
        if !need.is_empty() {
            let cont: Vec<bool> = need.iter().map(|&i| continues(i, &self.actions[i], &self.chunks[i])).collect();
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
            let chunk = match strategy {
                Strategy::Rtc(mode) if cont.iter().any(|&c| c) => {
                    let (h, da) = (policy.cfg.horizon, self.action_dim);
                    let mut prev = Vec::with_capacity(need.len() * h * da);
                    for &i in &need {
                        match &self.chunks[i] {
                            Some(c) => prev.extend_from_slice(c),
                            None => prev.extend(std::iter::repeat_n(0.0, h * da)),
                        }
                    }
                    let prev = Tensor::from_slice(&prev).reshape([need.len() as i64, h as i64, da as i64]);
                    let c = Continuation { prev: &prev, has_prev: &cont, shift: policy.cfg.n_action_steps, delay, mode };
                    policy.predict_action_continuing(&obs, images.as_ref(), num_inference_steps, noise, &c)?
                }
                _ => policy.predict_action(&obs, images.as_ref(), num_inference_steps, noise)?,
            };
            let (te, da, start) = (chunk.action.size()[1] as usize, self.action_dim, self.n_obs_steps - 1);
            let acts = to_vec(&chunk.action)?;
            // The whole horizon, where a chunk may start later than T_o − 1 or be continued.
            let overlapping = strategy != Strategy::Sync && delay > 0;
            let h = chunk.action_pred.size()[1] as usize;
            let full = if overlapping {
                anyhow::ensure!(h >= start + delay + te, "--execution {}: the {} policy predicts {h} steps, too few to start {delay} steps late", strategy.name(), policy.kind().name());
                to_vec(&chunk.action_pred)?
            } else {
                Vec::new()
            };
            for (k, &i) in need.iter().enumerate() {
                if !cont[k] {
                    self.wait_steps += delay;
                }
                if !self.executed[i].is_empty() {
                    self.boundaries[i].push(self.executed[i].len() + self.actions[i].len());
                }
                if cont[k] {
                    for s in start + delay..start + delay + te {
                        let off = (k * h + s) * da;
                        self.actions[i].push_back(full[off..off + da].to_vec());
                    }
                } else {
                    for s in 0..te {
                        let off = (k * te + s) * da;
                        self.actions[i].push_back(acts[off..off + da].to_vec());
                    }
                }
                if overlapping {
                    self.chunks[i] = Some(kept_for_continuation(&full[k * h * da..(k + 1) * h * da], cont[k], delay, da));
                }
            }
            self.plans += 1;
        }
        let out: Vec<Option<Vec<f32>>> = (0..self.obs.len()).map(|i| if active[i] { self.actions[i].pop_front() } else { None }).collect();
        for (i, a) in out.iter().enumerate() {
            if let Some(a) = a {
                self.executed[i].push(a.clone());
            }
        }
        Ok(out)
    }
}

/// A tensor's values as f32, on the CPU.
fn to_vec(t: &Tensor) -> anyhow::Result<Vec<f32>> {
    let a = t.f_to_device(tch::Device::Cpu)?.f_to_kind(Kind::Float)?.f_contiguous()?;
    let mut vals = vec![0f32; a.numel()];
    a.f_copy_data(&mut vals, a.numel())?;
    Ok(vals)
}
