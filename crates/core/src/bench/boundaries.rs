//! One Push-T episode's executed actions over time, around the chunk boundaries, for each
//! execution strategy under the same inference delay (`diffpolicy bench boundaries`): the
//! picture behind the smoothness figures (docs/SERVING.md, "When inference is slow").
//!
//! Each strategy runs the same reset seed from the same torch seed, on the runner of
//! [`crate::policy::runner`] (d simulated control steps of delay). A panel per strategy shows
//! both action coordinates against the step, a vertical line where each chunk's first action is
//! executed, and the strategy's boundary jump (mean ‖a_b − a_{b−1}‖² over the boundaries b) and
//! jerk over the episode.
use std::path::Path;

use anyhow::Context;
use plotters::prelude::*;
use serde::{Deserialize, Serialize};

use diffpolicy_pusht::{EnvConfig, VecPushT};

use super::control::keypoint_obs;
use crate::diffusion::TorchNoise;
use crate::policy::{Execution, Policy, RecedingHorizon, Sampling, Smoothness, Strategy};

/// One strategy's episode.
#[derive(Serialize, Deserialize, Clone, Debug)]
pub struct Trace {
    pub execution: String,
    pub delay_steps: usize,
    /// The executed actions, one per step (raw: pixels).
    pub actions: Vec<Vec<f32>>,
    /// The steps at which a chunk's first action was executed (the episode's first excluded).
    pub boundaries: Vec<usize>,
    /// Control steps spent waiting for chunks.
    pub wait_steps: usize,
    pub smoothness: Smoothness,
    /// The episode's max coverage.
    pub score: f64,
}

/// Runs reset seed `seed` for `steps` steps (or until done) under each strategy with `delay`.
///
/// # Errors
/// A delay the policy's horizon cannot hold, a strategy it cannot run (real-time chunking on a
/// policy without a sampler to guide), or an environment error.
pub fn run(policy: &mut Policy, s: &Sampling, strategies: &[Strategy], delay: usize, seed: u64, steps: usize) -> anyhow::Result<Vec<Trace>> {
    let steps_arg = policy.apply_sampling(s, 0)?;
    let _rng = crate::torch_rng_lock();
    let mut traces = Vec::new();
    for &strategy in strategies {
        tch::manual_seed(seed as i64);
        let mut env = VecPushT::new(1, EnvConfig { max_episode_steps: steps, ..Default::default() });
        env.reset(&[seed])?;
        let mut runner = RecedingHorizon::new(1, policy);
        runner.set_execution(policy, Execution { strategy, delay })?;
        runner.reset(0, &keypoint_obs(&env));
        for _ in 0..steps {
            if env.done()[0] {
                break;
            }
            let a = runner.act(policy, &[true], steps_arg, &mut TorchNoise)?.first().cloned().flatten().context("the runner returned no action")?;
            env.step(&[[f64::from(a[0]), f64::from(a[1])]])?;
            runner.observe(0, &keypoint_obs(&env));
        }
        traces.push(Trace {
            execution: strategy.name().into(),
            delay_steps: delay,
            actions: runner.executed(0).to_vec(),
            boundaries: runner.chunk_starts(0).to_vec(),
            wait_steps: runner.wait_steps,
            smoothness: runner.smoothness(),
            score: env.max_reward()[0],
        });
    }
    Ok(traces)
}

/// The traces as a PNG, one panel per strategy (action x in blue, y in red, boundaries grey).
///
/// # Errors
/// The file cannot be written.
pub fn plot(traces: &[Trace], path: &Path, title: &str) -> anyhow::Result<()> {
    let n = traces.len().max(1);
    let root = BitMapBackend::new(path, (1000, 60 + 220 * n as u32)).into_drawing_area();
    root.fill(&WHITE)?;
    let root = root.titled(title, ("sans-serif", 22))?;
    let steps = traces.iter().map(|t| t.actions.len()).max().unwrap_or(1).max(1) as f64;
    let values = || traces.iter().flat_map(|t| t.actions.iter().flatten().map(|&v| f64::from(v)));
    let (lo, hi) = values().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| (lo.min(v), hi.max(v)));
    let (lo, hi) = if lo < hi { (lo - 0.05 * (hi - lo), hi + 0.05 * (hi - lo)) } else { (0.0, 512.0) };
    for (t, area) in traces.iter().zip(root.split_evenly((n, 1))) {
        let caption = format!(
            "{} (delay {} steps): boundary jump {:.1} px², jerk {:.1} px², waited {} steps, score {:.2}",
            t.execution, t.delay_steps, t.smoothness.boundary_jump, t.smoothness.jerk, t.wait_steps, t.score
        );
        let mut chart = ChartBuilder::on(&area).caption(caption, ("sans-serif", 16)).margin(8).x_label_area_size(30).y_label_area_size(50).build_cartesian_2d(0f64..steps, lo..hi)?;
        chart.configure_mesh().x_desc("control step").y_desc("action (px)").light_line_style(WHITE).draw()?;
        for &b in &t.boundaries {
            chart.draw_series(LineSeries::new([(b as f64 - 0.5, lo), (b as f64 - 0.5, hi)], RGBColor(170, 170, 170)))?;
        }
        for (k, color, label) in [(0usize, BLUE, "x"), (1, RED, "y")] {
            let points: Vec<(f64, f64)> = t.actions.iter().enumerate().filter_map(|(i, a)| a.get(k).map(|&v| (i as f64, f64::from(v)))).collect();
            chart
                .draw_series(LineSeries::new(points.iter().copied(), color.stroke_width(2)))?
                .label(label)
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color));
            chart.draw_series(points.iter().map(|&p| Circle::new(p, 2, color.filled())))?;
        }
        chart.configure_series_labels().background_style(WHITE.mix(0.8)).border_style(BLACK).draw()?;
    }
    root.present().with_context(|| format!("cannot write {}", path.display()))?;
    Ok(())
}
