//! The Push-T environment (gym-pusht 0.1.8 `PushTEnv` semantics, docs/PUSHT.md §1).
//!
//! * `step(action)`: 10 substeps at 100 Hz; on each, the PD rule
//!   `v += (k_p·(a − p) + k_v·(0 − v))·dt` (k_p = 100, k_v = 20) sets the kinematic agent's
//!   velocity, then one physics step. The action (target position) is not clipped.
//! * coverage / reward / termination: [`crate::coverage`]; `terminated = coverage > 0.95`;
//!   `truncated` once `max_episode_steps` (300) steps have been taken (gymnasium's TimeLimit).
//! * `reset(seed)`: a fresh space, the seeded draw of [`crate::reset`], `_set_state` in the
//!   legacy order, and one physics step.
//! * observations: [`ObsType`].
use crate::coverage::{coverage, reward, SUCCESS_THRESHOLD};
use crate::error::PushTError;
use crate::keypoints::{keypoint_obs, KEYPOINT_OBS_DIM};
use crate::physics::{Space, DT};
use crate::render;
use crate::reset::{draw_initial_state, ResetDistribution};

/// PD gains of the agent controller.
pub const K_P: f64 = 100.0;
pub const K_V: f64 = 20.0;
/// Physics substeps per action (`int(1/(dt·control_hz))` with dt 0.01, control 10 Hz).
pub const SUBSTEPS: usize = 10;
/// gymnasium's registered episode limit.
pub const MAX_EPISODE_STEPS: usize = 300;

/// Python's float `%` (result has the sign of the divisor).
pub fn py_mod(a: f64, m: f64) -> f64 {
    let r = a % m;
    if r != 0.0 {
        if (m < 0.0) != (r < 0.0) {
            r + m
        } else {
            r
        }
    } else {
        0.0f64.copysign(m)
    }
}

/// Which observation to produce.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ObsType {
    /// `[agent_x, agent_y, block_x, block_y, angle mod 2π]`.
    State,
    /// diffusion_policy's 20-d keypoint observation ([`crate::keypoints`]).
    Keypoints,
    /// gym-pusht's `environment_state`: the 8 box vertices (bar then stem), 16 values, plus agent.
    EnvironmentStateAgentPos,
    /// 96×96×3 RGB uint8 frame from [`crate::render::render_obs_96`].
    Pixels,
}

/// An observation.
#[derive(Clone, Debug, PartialEq)]
pub enum Observation {
    State([f64; 5]),
    Keypoints([f64; KEYPOINT_OBS_DIM]),
    EnvironmentStateAgentPos { environment_state: [f64; 16], agent_pos: [f64; 2] },
    /// HWC RGB bytes, length 96·96·3.
    Pixels(Vec<u8>),
}

/// What `step` returns besides the observation.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepInfo {
    pub reward: f64,
    pub coverage: f64,
    /// `coverage > 0.95`.
    pub terminated: bool,
    /// The step limit was reached (gymnasium's `TimeLimit`: set at the limit even if the last
    /// step also terminated).
    pub truncated: bool,
    /// Contact points summed over the 10 substeps (gym's post-solve count before its rounding).
    pub contact_points: usize,
}

/// Environment configuration.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct EnvConfig {
    pub reset_distribution: ResetDistribution,
    pub max_episode_steps: usize,
}

impl Default for EnvConfig {
    fn default() -> Self {
        EnvConfig { reset_distribution: ResetDistribution::GymPushT, max_episode_steps: MAX_EPISODE_STEPS }
    }
}

/// One Push-T environment.
#[derive(Clone, Debug)]
pub struct PushTEnv {
    space: Space,
    config: EnvConfig,
    elapsed: usize,
}

impl Default for PushTEnv {
    fn default() -> Self {
        PushTEnv::new(EnvConfig::default())
    }
}

impl PushTEnv {
    /// A new environment in gym-pusht's `_setup` state (call [`PushTEnv::reset`] before use).
    pub fn new(config: EnvConfig) -> PushTEnv {
        PushTEnv { space: Space::new(), config, elapsed: 0 }
    }

    /// The configuration.
    pub fn config(&self) -> &EnvConfig {
        &self.config
    }

    /// `reset(seed)`: reproduces the reference's initial state for `seed`. Returns the raw state.
    pub fn reset(&mut self, seed: u64) -> [f64; 5] {
        let s = draw_initial_state(self.config.reset_distribution, seed);
        self.reset_to_state(s)
    }

    /// gym-pusht's `reset(options={"reset_to_state": s})`: fresh space, `_set_state(s)` (legacy
    /// order) and one physics step. Returns the raw state afterwards.
    pub fn reset_to_state(&mut self, s: [f64; 5]) -> [f64; 5] {
        self.space = Space::new();
        self.space.set_agent_position([s[0], s[1]]);
        self.space.set_block_pose_legacy([s[2], s[3]], s[4]);
        self.space.step(DT);
        self.elapsed = 0;
        self.raw_state()
    }

    /// Places agent and block exactly at a recorded state (block origin and raw angle), with all
    /// velocities zero and no contact history, without stepping. This is what replaying a
    /// recorded episode from its first state needs.
    pub fn set_state_exact(&mut self, s: [f64; 5]) {
        self.space = Space::new();
        self.space.clear_dynamics();
        self.space.set_agent_position([s[0], s[1]]);
        self.space.set_block_pose([s[2], s[3]], s[4]);
        self.elapsed = 0;
    }

    /// Applies one action: 10 PD-controlled 100 Hz substeps. Returns reward/coverage/flags.
    pub fn step(&mut self, action: [f64; 2]) -> StepInfo {
        let mut contacts = 0;
        for _ in 0..SUBSTEPS {
            self.substep(action);
            contacts += self.space.last_contact_points;
        }
        self.finish_step(contacts)
    }

    /// One of a step's 10 substeps: the PD controller's velocity update towards `action`, then
    /// one 100 Hz physics step. [`PushTEnv::step`] is 10 of these and [`PushTEnv::finish_step`];
    /// the differential tests compare every substep.
    pub fn substep(&mut self, action: [f64; 2]) {
        let p = self.space.agent_position();
        let v = self.space.agent_velocity();
        let acc_x = K_P * (action[0] - p[0]) + K_V * (0.0 - v[0]);
        let acc_y = K_P * (action[1] - p[1]) + K_V * (0.0 - v[1]);
        self.space.set_agent_velocity([v[0] + acc_x * DT, v[1] + acc_y * DT]);
        self.space.step(DT);
    }

    /// Ends a step taken as [`PushTEnv::substep`]s: counts it, and computes reward, coverage and
    /// flags (`contact_points`: the contacts summed over its substeps).
    pub fn finish_step(&mut self, contacts: usize) -> StepInfo {
        self.elapsed += 1;
        let cov = coverage(self.space.block_pose());
        let terminated = cov > SUCCESS_THRESHOLD;
        StepInfo {
            reward: reward(cov),
            coverage: cov,
            terminated,
            truncated: self.elapsed >= self.config.max_episode_steps,
            contact_points: contacts,
        }
    }

    /// Steps taken since the last reset.
    pub fn elapsed_steps(&self) -> usize {
        self.elapsed
    }

    /// `[agent_x, agent_y, block_x, block_y, raw angle]` (DP's `info['block_pose']` convention).
    pub fn raw_state(&self) -> [f64; 5] {
        let a = self.space.agent_position();
        let b = self.space.block_pose();
        [a[0], a[1], b[0], b[1], b[2]]
    }

    /// gym-pusht's `state` obs: the raw state with the angle taken mod 2π (Python `%`).
    pub fn state_obs(&self) -> [f64; 5] {
        let mut s = self.raw_state();
        s[4] = py_mod(s[4], 2.0 * std::f64::consts::PI);
        s
    }

    /// DP's 20-d keypoint observation.
    pub fn keypoint_obs(&self) -> [f64; KEYPOINT_OBS_DIM] {
        keypoint_obs(&self.raw_state())
    }

    /// Current coverage of the goal.
    pub fn coverage(&self) -> f64 {
        coverage(self.space.block_pose())
    }

    /// The agent velocity.
    pub fn agent_velocity(&self) -> [f64; 2] {
        self.space.agent_velocity()
    }

    /// Read access to the physics space.
    pub fn space(&self) -> &Space {
        &self.space
    }

    /// An observation of the requested kind (currently infallible; `Result` leaves room for
    /// observation kinds that can fail).
    pub fn observe(&self, kind: ObsType) -> Result<Observation, PushTError> {
        Ok(match kind {
            ObsType::State => Observation::State(self.state_obs()),
            ObsType::Keypoints => Observation::Keypoints(self.keypoint_obs()),
            ObsType::EnvironmentStateAgentPos => {
                let s = self.raw_state();
                let polys = crate::geometry::block_polygons([s[2], s[3], s[4]]);
                let mut es = [0.0; 16];
                for (k, p) in polys.iter().flatten().enumerate() {
                    es[2 * k] = p[0];
                    es[2 * k + 1] = p[1];
                }
                Observation::EnvironmentStateAgentPos { environment_state: es, agent_pos: [s[0], s[1]] }
            }
            ObsType::Pixels => Observation::Pixels(render::render_obs_96(&self.raw_state())),
        })
    }
}
