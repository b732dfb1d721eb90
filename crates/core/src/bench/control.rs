//! The end-to-end control rate of a closed Push-T loop (keypoint observations, batch 1): every
//! env step reads the observation, asks the receding-horizon runner for the next action (which
//! samples a new chunk from the policy every T_e steps) and steps the physics, all on the
//! calling thread, as a synchronous robot controller would.
//!
//! Reported per inference setting:
//! - **mean rate** = env steps / wall time: what the loop achieves when it runs as fast as it can;
//! - **synchronous rate** = 1 / p99 step time: the highest fixed control frequency at which 99% of
//!   the steps, re-planning steps included, meet their deadline when the chunk is computed inside
//!   the loop;
//! - **pipelined rate** = T_e / chunk time: the bound when the next chunk is computed while the
//!   current one executes (the chunk must be ready within T_e control periods).
//!
//! With an [`Execution`] other than the default, the loop runs that strategy under its
//! simulated delay (`--execution`, `--delay-steps`), and the rows carry the executed actions'
//! smoothness and the steps the robot waited.
use std::time::Instant;

use serde::{Deserialize, Serialize};

use diffpolicy_pusht::{EnvConfig, VecPushT};

use super::policy::median;
use crate::diffusion::TorchNoise;
use crate::policy::{Execution, ExecutionReport, Policy, RecedingHorizon, Sampling, Smoothness};

/// The measured rates of one inference setting.
#[derive(Serialize, Deserialize, Clone, Debug)]
pub struct ControlRate {
    pub kind: String,
    pub sampler: String,
    pub episodes: usize,
    pub env_steps: usize,
    pub wall_s: f64,
    /// env steps / wall time.
    pub mean_hz: f64,
    /// 1 / p99 of the per-step wall time.
    pub sync_hz: f64,
    /// T_e / median chunk time.
    pub pipelined_hz: f64,
    pub step_ms_p50: f64,
    pub step_ms_p99: f64,
    pub step_ms_max: f64,
    /// Median time of a re-planning policy call, milliseconds.
    pub chunk_ms: f64,
    /// Mean physics time per env step, milliseconds.
    pub env_ms: f64,
    /// Mean max reward of the episodes (a sanity check that the loop ran the policy, not a score:
    /// too few episodes for that).
    pub mean_score: f64,
    /// The strategy and simulated delay, the control steps spent waiting for chunks, and the
    /// executed actions' smoothness (pooled over the episodes' boundaries and steps, as `eval`'s).
    #[serde(flatten)]
    pub execution: ExecutionReport,
}

/// Runs `episodes` episodes (reset seeds `seed`, `seed + 1`, …, at most `max_steps` steps each)
/// with setting `s` and measures the rates.
///
/// # Errors
/// A setting that does not apply to the policy, or a failing policy call or env step.
pub fn run(policy: &mut Policy, s: &Sampling, episodes: usize, max_steps: usize, seed: u64, execution: Execution) -> anyhow::Result<ControlRate> {
    let steps_arg = policy.apply_sampling(s, 0)?;
    let _rng = crate::torch_rng_lock();
    tch::manual_seed(seed as i64);
    let mut step_ms = Vec::new();
    let (mut chunk_ms, mut env_s, mut scores) = (Vec::new(), 0.0, Vec::new());
    let (mut wait_steps, mut smooth) = (0usize, Vec::new());
    let t_all = Instant::now();
    for e in 0..episodes.max(1) {
        let mut env = VecPushT::new(1, EnvConfig { max_episode_steps: max_steps, ..Default::default() });
        env.reset(&[seed + e as u64])?;
        let mut runner = RecedingHorizon::new(1, policy);
        runner.set_execution(policy, execution)?;
        runner.reset(0, &keypoint_obs(&env));
        for _ in 0..max_steps {
            if env.done()[0] {
                break;
            }
            let t0 = Instant::now();
            let (plans, policy_s) = (runner.plans, runner.policy_s);
            let action = runner.act(policy, &[true], steps_arg, &mut TorchNoise)?;
            let a = action.first().cloned().flatten().ok_or_else(|| anyhow::anyhow!("the runner returned no action"))?;
            if runner.plans > plans {
                chunk_ms.push((runner.policy_s - policy_s) * 1e3);
            }
            let te = Instant::now();
            env.step(&[[a[0] as f64, a[1] as f64]])?;
            env_s += te.elapsed().as_secs_f64();
            runner.observe(0, &keypoint_obs(&env));
            step_ms.push(t0.elapsed().as_secs_f64() * 1e3);
        }
        scores.push(env.max_reward()[0]);
        wait_steps += runner.wait_steps;
        smooth.push(runner.smoothness());
    }
    // Pooled over every boundary and step of every episode, as `eval` reports them.
    let smoothness = Smoothness::pooled(&smooth);
    let wall_s = t_all.elapsed().as_secs_f64();
    let n = step_ms.len();
    let mut sorted = step_ms.clone();
    sorted.sort_by(f64::total_cmp);
    let pct = |q: f64| sorted.get(((n as f64 * q).ceil() as usize).saturating_sub(1).min(n.saturating_sub(1))).copied().unwrap_or(f64::NAN);
    let chunk = median(&chunk_ms);
    let actions_per_call = if policy.is_recurrent() { 1 } else { policy.cfg.n_action_steps };
    Ok(ControlRate {
        kind: policy.kind().name().to_string(),
        sampler: s.name(),
        episodes: episodes.max(1),
        env_steps: n,
        wall_s,
        mean_hz: n as f64 / wall_s,
        sync_hz: 1e3 / pct(0.99),
        pipelined_hz: 1e3 * actions_per_call as f64 / chunk,
        step_ms_p50: pct(0.5),
        step_ms_p99: pct(0.99),
        step_ms_max: sorted.last().copied().unwrap_or(f64::NAN),
        chunk_ms: chunk,
        env_ms: env_s * 1e3 / n.max(1) as f64,
        mean_score: scores.iter().sum::<f64>() / scores.len().max(1) as f64,
        execution: ExecutionReport { execution: execution.strategy.name().into(), delay_steps: execution.delay, wait_steps, smoothness },
    })
}

/// Environment 0's keypoint observation, as the policy reads it.
pub(super) fn keypoint_obs(env: &VecPushT) -> Vec<f32> {
    env.env(0).map(|e| e.keypoint_obs().iter().map(|&v| v as f32).collect()).unwrap_or_default()
}

/// The rates as a Markdown table.
pub fn table(rows: &[ControlRate]) -> String {
    let mut s = String::from(
        "| kind | sampler | execution (delay) | env steps | mean rate (Hz) | synchronous rate, 1/p99 (Hz) | pipelined rate, T_e/chunk (Hz) | step p50 / p99 / max (ms) | chunk (ms) | physics (ms/step) | boundary jump / jerk |\n|---|---|---|---:|---:|---:|---:|---|---:|---:|---|\n",
    );
    for r in rows {
        s += &format!(
            "| {} | {} | {} ({}) | {} | {:.0} | {:.0} | {:.0} | {:.3} / {:.2} / {:.2} | {:.2} | {:.3} | {:.3} / {:.3} |\n",
            r.kind,
            r.sampler,
            r.execution.execution,
            r.execution.delay_steps,
            r.env_steps,
            r.mean_hz,
            r.sync_hz,
            r.pipelined_hz,
            r.step_ms_p50,
            r.step_ms_p99,
            r.step_ms_max,
            r.chunk_ms,
            r.env_ms,
            r.execution.smoothness.boundary_jump,
            r.execution.smoothness.jerk
        );
    }
    s
}
