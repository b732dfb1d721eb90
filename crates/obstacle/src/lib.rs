//! # The obstacle task: diffpolicy's multimodal "hello world"
//!
//! A point agent in the workspace `[-1, 1]²` starts in a small box around `(0, -0.55)` and must
//! reach a goal disc at `(0, 0.8)` without touching a disc-shaped obstacle at the origin that
//! sits right on the straight line between them. It can go around on the **left** or on the
//! **right**; both are equally good.
//!
//! The start is close enough to the obstacle (0.23 from contact) that one action chunk of
//! averaged actions (8 steps at up to `max_speed` = 0.04) already runs into it, and the start
//! jitter is small (±0.01), so the side cannot be read from the start position: a policy must
//! commit to a mode within its first chunk. With a far start or a wide start box, BC-MSE can
//! recover by feedback (drifting off-centre, then following the nearer side) or by memorizing
//! start positions, and the task stops separating the methods.
//!
//! * **Observation**: the agent position `[x, y]` ([`OBS_DIM`] = 2).
//! * **Action**: an absolute target position `[x, y]` ([`ACTION_DIM`] = 2), like Push-T. Each
//!   step the agent moves straight toward the target by at most `max_speed` (deterministic).
//!   A non-finite action is treated as "stay where you are".
//! * **Termination**: success when the agent centre is inside the goal disc; failure as soon as
//!   the agent (a disc of `agent_radius`) touches the obstacle (checked along the whole step
//!   segment, the agent stops at the contact point), or after `max_steps` steps.
//!
//! [`generate_demos`] produces scripted demonstrations that pick the side at random (fair coin)
//! and follow the path start → side waypoint → goal with noise. The start position is drawn
//! independently of the side, so **the observation at the start does not reveal the mode**:
//! the demonstrated action distribution there is genuinely bimodal. A unimodal regressor
//! (BC with an MSE loss) learns the mean of the two modes, which points straight up into the
//! obstacle; a diffusion policy can sample one mode and commit to it. The test
//! `mean_of_left_and_right_demo_collides` replays such an average and watches it crash.
//!
//! Recording follows diffusion_policy's Push-T demos: each `obs[i]` is the observation before
//! `actions[i]` was applied, and the final (goal-reaching) step is included.
//!
//! No dependency on tch: the task, its expert and its plots are plain Rust.

mod plot;

pub use plot::{plot_demos, plot_rollouts, PlotError};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

/// Dimension of an observation (agent position).
pub const OBS_DIM: usize = 2;
/// Dimension of an action (absolute target position).
pub const ACTION_DIM: usize = 2;
/// Half-width of the square workspace: positions and targets are clamped to `[-1, 1]²`.
pub const WORKSPACE_HALF_WIDTH: f32 = 1.0;

/// Geometry, dynamics and demonstration parameters. Every field has a default (the documented
/// geometry), so a TOML/JSON table only needs the fields it changes; unknown fields are errors.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ObstacleConfig {
    /// Centre of the start box.
    pub start_center: [f32; 2],
    /// Half-width of the start box: the start is `start_center + U(-j, j)²`.
    pub start_jitter: f32,
    /// Centre of the goal disc.
    pub goal_center: [f32; 2],
    /// Radius of the goal disc.
    pub goal_radius: f32,
    /// Centre of the obstacle disc.
    pub obstacle_center: [f32; 2],
    /// Radius of the obstacle disc.
    pub obstacle_radius: f32,
    /// Radius of the agent (collision is `|p - c| < obstacle_radius + agent_radius`).
    pub agent_radius: f32,
    /// Maximum distance the agent moves per step.
    pub max_speed: f32,
    /// Episode step limit.
    pub max_steps: usize,
    /// Demos: horizontal distance of the side waypoint from the obstacle centre.
    pub demo_side_offset: f32,
    /// Demos: the side waypoint is jittered by `U(-n, n)` in x and y (bounded, so it always clears).
    pub demo_waypoint_noise: f32,
    /// Demos: standard deviation of the Gaussian noise added to each target position.
    pub demo_action_noise: f32,
    /// Demos: the target is this many `max_speed` steps ahead along the path.
    pub demo_lookahead: f32,
}

impl Default for ObstacleConfig {
    fn default() -> Self {
        Self {
            start_center: [0.0, -0.55],
            start_jitter: 0.01,
            goal_center: [0.0, 0.8],
            goal_radius: 0.1,
            obstacle_center: [0.0, 0.0],
            obstacle_radius: 0.3,
            agent_radius: 0.02,
            max_speed: 0.04,
            max_steps: 100,
            demo_side_offset: 0.6,
            demo_waypoint_noise: 0.05,
            demo_action_noise: 0.01,
            demo_lookahead: 2.0,
        }
    }
}

/// A configuration that makes no sense (from [`ObstacleConfig::validate`]).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("invalid obstacle config: {0}")]
pub struct ConfigError(pub String);

impl ObstacleConfig {
    /// Checks that the numbers are finite and sensible and that the start box and the demo
    /// waypoints clear the obstacle. Call it on configs that come from users.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let err = |m: &str| Err(ConfigError(m.to_string()));
        let scalars = [
            self.start_jitter,
            self.goal_radius,
            self.obstacle_radius,
            self.agent_radius,
            self.max_speed,
            self.demo_side_offset,
            self.demo_waypoint_noise,
            self.demo_action_noise,
            self.demo_lookahead,
        ];
        let points = [self.start_center, self.goal_center, self.obstacle_center];
        if scalars
            .iter()
            .chain(points.iter().flatten())
            .any(|v| !v.is_finite())
        {
            return err("all numbers must be finite");
        }
        if scalars.iter().any(|&v| v < 0.0) {
            return err("radii, speeds, offsets and noise levels must be non-negative");
        }
        if self.goal_radius <= 0.0 || self.max_speed <= 0.0 || self.demo_lookahead <= 0.0 {
            return err("goal_radius, max_speed and demo_lookahead must be positive");
        }
        if self.max_steps == 0 {
            return err("max_steps must be at least 1");
        }
        let inside = |p: [f32; 2], m: f32| p.iter().all(|v| v.abs() + m <= WORKSPACE_HALF_WIDTH);
        if !inside(self.start_center, self.start_jitter) || !inside(self.goal_center, 0.0) {
            return err("start box and goal centre must lie inside the workspace [-1, 1]^2");
        }
        let reach = self.obstacle_radius + self.agent_radius;
        let corner = self.start_jitter * std::f32::consts::SQRT_2;
        if dist(self.start_center, self.obstacle_center) - corner <= reach {
            return err("the start box overlaps the obstacle");
        }
        if self.demo_side_offset - self.demo_waypoint_noise <= reach {
            return err("demo_side_offset - demo_waypoint_noise must clear the obstacle");
        }
        Ok(())
    }
}

/// Which side of the obstacle an episode passed: the sign of `x - obstacle_x` where the
/// trajectory first crosses the obstacle's horizontal centre line going up.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Side {
    Left,
    Right,
    /// Never crossed (collided, timed out below the line, ...).
    #[default]
    None,
}

/// What [`ObstacleEnv::step`] returns.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StepResult {
    /// Observation after the step (agent position).
    pub obs: [f32; 2],
    /// The episode is over (success, collision or step limit).
    pub done: bool,
    pub success: bool,
    pub collided: bool,
}

/// Summary of an episode so far.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct EpisodeOutcome {
    pub success: bool,
    pub collided: bool,
    pub steps: usize,
    pub side: Side,
}

/// One environment instance. Deterministic given the reset seed and the actions.
#[derive(Debug, Clone)]
pub struct ObstacleEnv {
    cfg: ObstacleConfig,
    pos: [f32; 2],
    trajectory: Vec<[f32; 2]>,
    steps: usize,
    done: bool,
    success: bool,
    collided: bool,
    side: Side,
}

impl ObstacleEnv {
    /// A new env at the start-box centre; call [`reset`](Self::reset) to start an episode.
    pub fn new(cfg: ObstacleConfig) -> Self {
        let pos = cfg.start_center;
        Self {
            cfg,
            pos,
            trajectory: vec![pos],
            steps: 0,
            done: false,
            success: false,
            collided: false,
            side: Side::None,
        }
    }

    pub fn config(&self) -> &ObstacleConfig {
        &self.cfg
    }

    /// Starts an episode at a start position drawn from the start box with `seed`; returns the obs.
    pub fn reset(&mut self, seed: u64) -> [f32; 2] {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let j = self.cfg.start_jitter;
        let [cx, cy] = self.cfg.start_center;
        let mut jitter = || (rng.gen::<f32>() * 2.0 - 1.0) * j;
        let pos = clamp_ws([cx + jitter(), cy + jitter()]);
        *self = Self {
            pos,
            trajectory: vec![pos],
            ..Self::new(self.cfg.clone())
        };
        pos
    }

    /// The current observation (agent position).
    pub fn obs(&self) -> [f32; 2] {
        self.pos
    }

    pub fn is_done(&self) -> bool {
        self.done
    }

    /// Moves toward the target `action` by at most `max_speed`. After the episode is over this
    /// is a no-op that repeats the final result.
    pub fn step(&mut self, action: [f32; 2]) -> StepResult {
        if self.done {
            return self.result();
        }
        let cfg = &self.cfg;
        let target = if action.iter().all(|v| v.is_finite()) {
            clamp_ws(action)
        } else {
            self.pos
        };
        let d = [target[0] - self.pos[0], target[1] - self.pos[1]];
        let len = d[0].hypot(d[1]);
        let scale = if len > cfg.max_speed {
            cfg.max_speed / len
        } else {
            1.0
        };
        let d = [d[0] * scale, d[1] * scale];
        let reach = cfg.obstacle_radius + cfg.agent_radius;
        let hit = segment_hits_circle(self.pos, d, cfg.obstacle_center, reach);
        let t = hit.unwrap_or(1.0);
        let new = [self.pos[0] + t * d[0], self.pos[1] + t * d[1]];
        let line = cfg.obstacle_center[1];
        if self.side == Side::None && self.pos[1] < line && new[1] >= line {
            let u = (line - self.pos[1]) / (new[1] - self.pos[1]);
            let x = self.pos[0] + u * (new[0] - self.pos[0]);
            self.side = if x < cfg.obstacle_center[0] {
                Side::Left
            } else {
                Side::Right
            };
        }
        self.pos = new;
        self.trajectory.push(new);
        self.steps += 1;
        self.collided = hit.is_some();
        self.success = !self.collided && dist(new, cfg.goal_center) <= cfg.goal_radius;
        self.done = self.collided || self.success || self.steps >= cfg.max_steps;
        self.result()
    }

    /// Every position of the episode, starting with the reset position.
    pub fn trajectory(&self) -> &[[f32; 2]] {
        &self.trajectory
    }

    pub fn outcome(&self) -> EpisodeOutcome {
        EpisodeOutcome {
            success: self.success,
            collided: self.collided,
            steps: self.steps,
            side: self.side,
        }
    }

    fn result(&self) -> StepResult {
        StepResult {
            obs: self.pos,
            done: self.done,
            success: self.success,
            collided: self.collided,
        }
    }
}

/// `N` environments stepped together, for batched policy queries.
#[derive(Debug, Clone)]
pub struct VecObstacleEnv {
    cfg: ObstacleConfig,
    envs: Vec<ObstacleEnv>,
}

impl VecObstacleEnv {
    /// `n` environments; [`reset_all`](Self::reset_all) may change `n`.
    pub fn new(cfg: ObstacleConfig, n: usize) -> Self {
        let envs = vec![ObstacleEnv::new(cfg.clone()); n];
        Self { cfg, envs }
    }

    /// Resets to one environment per seed (so `len() == seeds.len()` afterwards).
    pub fn reset_all(&mut self, seeds: &[u64]) -> Vec<[f32; 2]> {
        self.envs = seeds
            .iter()
            .map(|&s| {
                let mut env = ObstacleEnv::new(self.cfg.clone());
                env.reset(s);
                env
            })
            .collect();
        self.obs()
    }

    /// Steps every environment with its action; finished ones ignore theirs.
    ///
    /// # Panics
    /// If `actions.len() != self.len()` (a caller bug, like `copy_from_slice`).
    pub fn step(&mut self, actions: &[[f32; 2]]) -> Vec<StepResult> {
        assert_eq!(
            actions.len(),
            self.envs.len(),
            "VecObstacleEnv::step: one action per environment"
        );
        self.envs
            .iter_mut()
            .zip(actions)
            .map(|(e, &a)| e.step(a))
            .collect()
    }

    pub fn obs(&self) -> Vec<[f32; 2]> {
        self.envs.iter().map(ObstacleEnv::obs).collect()
    }

    /// `true` for environments whose episode is still running.
    pub fn active(&self) -> Vec<bool> {
        self.envs.iter().map(|e| !e.is_done()).collect()
    }

    pub fn all_done(&self) -> bool {
        self.envs.iter().all(ObstacleEnv::is_done)
    }

    pub fn outcomes(&self) -> Vec<EpisodeOutcome> {
        self.envs.iter().map(ObstacleEnv::outcome).collect()
    }

    pub fn envs(&self) -> &[ObstacleEnv] {
        &self.envs
    }

    pub fn len(&self) -> usize {
        self.envs.len()
    }

    pub fn is_empty(&self) -> bool {
        self.envs.is_empty()
    }
}

/// One scripted demonstration. `obs[i]` is the observation before `actions[i]`; replaying
/// `actions` open-loop after `ObstacleEnv::reset(seed)` reproduces it exactly.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Demo {
    pub obs: Vec<[f32; 2]>,
    pub actions: Vec<[f32; 2]>,
    /// The side the script chose.
    pub side: Side,
    /// The reset seed of the episode.
    pub seed: u64,
}

impl Demo {
    pub fn len(&self) -> usize {
        self.actions.len()
    }

    pub fn is_empty(&self) -> bool {
        self.actions.is_empty()
    }
}

/// `n` scripted demonstrations, deterministic in `seed`; each picks left or right with a fair
/// coin, independently of its start. (`generate_demos(cfg, m, s)` is a prefix of
/// `generate_demos(cfg, n, s)` for `m < n`.)
pub fn generate_demos(cfg: &ObstacleConfig, n: usize, seed: u64) -> Vec<Demo> {
    let mut master = ChaCha8Rng::seed_from_u64(seed);
    (0..n).map(|_| scripted_demo(cfg, master.gen())).collect()
}

fn scripted_demo(cfg: &ObstacleConfig, seed: u64) -> Demo {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(1); // independent of the start position drawn by `reset(seed)`
    let side = if rng.gen_bool(0.5) {
        Side::Left
    } else {
        Side::Right
    };
    let sign = if side == Side::Left { -1.0 } else { 1.0 };
    let wn = cfg.demo_waypoint_noise;
    let uniform = |r: &mut ChaCha8Rng| (r.gen::<f32>() * 2.0 - 1.0) * wn;
    let [ox, oy] = cfg.obstacle_center;
    let waypoint = [
        ox + sign * (cfg.demo_side_offset + uniform(&mut rng)),
        oy + uniform(&mut rng),
    ];

    let mut env = ObstacleEnv::new(cfg.clone());
    let mut obs = env.reset(seed);
    let path = [obs, clamp_ws(waypoint), cfg.goal_center];
    let (mut obs_v, mut act_v) = (Vec::new(), Vec::new());
    let mut progress = 0.0f32;
    loop {
        progress = progress.max(project_on_path(&path, obs));
        let [tx, ty] = point_on_path(&path, progress + cfg.demo_lookahead * cfg.max_speed);
        let mut noise = || cfg.demo_action_noise * rng.sample::<f32, _>(StandardNormal);
        let action = clamp_ws([tx + noise(), ty + noise()]);
        obs_v.push(obs);
        act_v.push(action);
        let r = env.step(action);
        obs = r.obs;
        if r.done {
            break;
        }
    }
    Demo {
        obs: obs_v,
        actions: act_v,
        side,
        seed,
    }
}

/// Arc length of the point of the polyline closest to `p`.
fn project_on_path(path: &[[f32; 2]], p: [f32; 2]) -> f32 {
    let (mut best, mut best_s, mut start_s) = (f32::INFINITY, 0.0, 0.0);
    for w in path.windows(2) {
        let (a, b) = (w[0], w[1]);
        let ab = [b[0] - a[0], b[1] - a[1]];
        let len2 = ab[0] * ab[0] + ab[1] * ab[1];
        let len = len2.sqrt();
        let t = if len2 > 0.0 {
            (((p[0] - a[0]) * ab[0] + (p[1] - a[1]) * ab[1]) / len2).clamp(0.0, 1.0)
        } else {
            0.0
        };
        let d = dist(p, [a[0] + t * ab[0], a[1] + t * ab[1]]);
        if d < best {
            (best, best_s) = (d, start_s + t * len);
        }
        start_s += len;
    }
    best_s
}

/// The point at arc length `s` along the polyline (clamped to its ends).
fn point_on_path(path: &[[f32; 2]], mut s: f32) -> [f32; 2] {
    for w in path.windows(2) {
        let (a, b) = (w[0], w[1]);
        let len = dist(a, b);
        if s <= len && len > 0.0 {
            let t = s / len;
            return [a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])];
        }
        s -= len;
    }
    path.last().copied().unwrap_or([0.0, 0.0])
}

/// First `t ∈ [0, 1]` at which `p + t·d` is within `r` of `c` (0 if it starts inside).
fn segment_hits_circle(p: [f32; 2], d: [f32; 2], c: [f32; 2], r: f32) -> Option<f32> {
    let f = [p[0] - c[0], p[1] - c[1]];
    let cc = f[0] * f[0] + f[1] * f[1] - r * r;
    if cc <= 0.0 {
        return Some(0.0);
    }
    let a = d[0] * d[0] + d[1] * d[1];
    let b = 2.0 * (f[0] * d[0] + f[1] * d[1]);
    let disc = b * b - 4.0 * a * cc;
    if a == 0.0 || disc < 0.0 {
        return None;
    }
    let t = (-b - disc.sqrt()) / (2.0 * a);
    (0.0..=1.0).contains(&t).then_some(t)
}

fn dist(a: [f32; 2], b: [f32; 2]) -> f32 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

fn clamp_ws(p: [f32; 2]) -> [f32; 2] {
    p.map(|v| v.clamp(-WORKSPACE_HALF_WIDTH, WORKSPACE_HALF_WIDTH))
}
