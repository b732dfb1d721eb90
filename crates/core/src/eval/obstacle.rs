//! Evaluation on the obstacle task: N seeded episodes stepped together, one batched policy
//! call per re-plan, with success rate and the share of left and right passes.

use anyhow::Context;
use crate::atomic::write_json;
use crate::progress::Progress;
use serde::{Deserialize, Serialize};

use diffpolicy_obstacle::{plot_rollouts, ObstacleConfig, Side, VecObstacleEnv};

use super::{EvalOptions, RunInfo};
use crate::diffusion::NoiseSource;
use crate::policy::{Policy, RecedingHorizon};

/// One episode's result.
#[derive(Serialize, Deserialize, Clone, Debug)]
pub struct EpisodeResult {
    pub seed: u64,
    pub success: bool,
    pub collided: bool,
    pub steps: usize,
    pub side: Side,
}

/// The whole evaluation, as written to `eval.json`.
#[derive(Serialize, Deserialize, Clone, Debug)]
pub struct EvalReport {
    #[serde(flatten)]
    pub run: RunInfo,
    pub success_rate: f64,
    pub collision_rate: f64,
    /// Share of all episodes that passed the obstacle on the left / right.
    pub left_share: f64,
    pub right_share: f64,
    pub episodes: Vec<EpisodeResult>,
}

/// Runs `opts.episodes` episodes with seeds `seed, seed+1, …`; writes `eval.json` and
/// `rollouts.png` into `out_dir` when given.
pub fn evaluate(
    policy: &Policy,
    env_cfg: &ObstacleConfig,
    opts: &EvalOptions,
    noise: &mut dyn NoiseSource,
) -> anyhow::Result<EvalReport> {
    let t0 = std::time::Instant::now();
    let mut cfg = env_cfg.clone();
    cfg.max_steps = opts.max_steps;
    let n = opts.episodes;
    let seeds: Vec<u64> = (0..n as u64).map(|i| opts.seed + i).collect();
    let mut env = VecObstacleEnv::new(cfg.clone(), n);
    let first = env.reset_all(&seeds);
    let mut runner = RecedingHorizon::new(n, policy);
    runner.set_execution(policy, opts.execution)?;
    for (i, o) in first.iter().enumerate() {
        runner.reset(i, o);
    }
    let pb = Progress::new(opts.max_steps as u64, format!("eval {}", opts.title), "env steps", opts.quiet);
    for _ in 0..opts.max_steps {
        let active = env.active();
        if !active.iter().any(|&a| a) {
            break;
        }
        let acts = runner.act(policy, &active, opts.num_inference_steps, noise)?;
        let actions: Vec<[f32; 2]> = acts.iter().map(|a| a.as_ref().map(|v| [v[0], v[1]]).unwrap_or([f32::NAN; 2])).collect();
        let results = env.step(&actions);
        for (i, r) in results.iter().enumerate() {
            if active[i] {
                runner.observe(i, &r.obs);
            }
        }
        pb.inc(1);
        pb.set_message(format!("{} running", env.active().iter().filter(|&&a| a).count()));
    }
    pb.finish();

    let outcomes = env.outcomes();
    let episodes: Vec<EpisodeResult> = outcomes
        .iter()
        .zip(&seeds)
        .map(|(o, &seed)| EpisodeResult { seed, success: o.success, collided: o.collided, steps: o.steps, side: o.side })
        .collect();
    let share = |f: &dyn Fn(&EpisodeResult) -> bool| episodes.iter().filter(|e| f(e)).count() as f64 / n.max(1) as f64;
    let report = EvalReport {
        run: RunInfo::new("obstacle", policy, opts, &runner, t0.elapsed().as_secs_f64())?,
        success_rate: share(&|e| e.success),
        collision_rate: share(&|e| e.collided),
        left_share: share(&|e| e.side == Side::Left),
        right_share: share(&|e| e.side == Side::Right),
        episodes,
    };
    if let Some(dir) = opts.out_dir {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
        let trajectories: Vec<(Vec<[f32; 2]>, bool)> =
            env.envs().iter().zip(&outcomes).map(|(e, o)| (e.trajectory().to_vec(), o.success)).collect();
        plot_rollouts(&dir.join("rollouts.png"), &cfg, &trajectories, &opts.title)?;
        write_json(&dir.join("eval.json"), &report)?;
    }
    Ok(report)
}
