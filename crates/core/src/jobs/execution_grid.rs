//! The execution strategies under inference delay, measured in the closed loop of keypoint Push-T
//! (`diffpolicy bench execution`): for each sampler, simulated delay d and strategy, one
//! evaluation with the task's protocol (50 episodes, reset seeds 100000–100049), and a table of
//! score, success and smoothness with the two ratios real-time chunking is judged by.
//!
//! A robot that must wait d control steps for every chunk (`sync`) loses time; one that starts
//! the next chunk d steps early and switches when it arrives (`async`) jumps at every boundary,
//! since the new chunk was sampled from an observation d steps old without knowing the actions
//! committed meanwhile; real-time chunking (`rtc`, Black, Galliker & Levine 2025) samples the
//! new chunk to continue the committed ones (`rtc-inpaint`: inpainting only). The ratios:
//! - score kept: `rtc`'s mean score at delay d over the zero-delay score (the bar: ≥ 0.95 at d = 3);
//! - boundary jump: `rtc`'s mean ‖a_b − a_{b−1}‖² at the chunk boundaries over `async`'s at the
//!   same d (the bar: ≤ 0.5).
//!
//! At d = 0 every strategy is the same loop, bit for bit (`cargo test --test execution`), so
//! d = 0 is evaluated once, as `sync`, and stands for all of them.
//!
//! Resumable: a cell's `eval.json` lives at `OUT/<sampler>/<strategy>-d<d>/eval.json` and a cell
//! whose file exists is read back (after checking it is the same checkpoint, sampler, strategy,
//! delay and episode count), never rerun; a grid stopped half-way continues where it stopped.
use std::path::{Path, PathBuf};

use anyhow::Context;
use plotters::prelude::*;
use serde::{Deserialize, Serialize};

use crate::atomic::{read_json, write_atomic, write_json};
use crate::config::{RunConfig, TaskName};
use super::paper_protocol::standard_error;
use crate::eval::pusht::PushTReport;
use crate::policy::{Sampling, Strategy};
use crate::train::saved;

/// What to measure.
pub struct ExecutionGridOptions {
    /// diffpolicy checkpoints trained on keypoint Push-T; each is run with the samplers that apply
    /// to its kind.
    pub checkpoints: Vec<PathBuf>,
    pub samplers: Vec<Sampling>,
    /// Delays in control steps; 0 is evaluated once, as `sync`.
    pub delays: Vec<usize>,
    pub strategies: Vec<Strategy>,
    pub episodes: usize,
    /// libtorch threads of the evaluations (set by the caller; recorded in summary.md).
    pub threads: usize,
    pub quiet: bool,
}

/// One evaluation of the grid.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct Cell {
    pub sampler: String,
    pub checkpoint: String,
    /// The strategy (`sync` at d = 0 stands for every strategy).
    pub execution: String,
    pub delay_steps: usize,
    pub episodes: usize,
    pub mean_score: f64,
    /// The standard error of the mean score over the episodes.
    pub score_se: f64,
    pub success_rate: f64,
    /// Mean ‖a_b − a_{b−1}‖² at the chunk boundaries (px²).
    pub boundary_jump: f64,
    /// Mean squared third difference of the executed actions (px²).
    pub jerk: f64,
    /// Control steps an episode spent waiting for chunks, on average.
    pub wait_steps_per_episode: f64,
    /// Milliseconds per batched policy call (all episodes that needed a chunk at once).
    pub chunk_ms: f64,
    pub wall_s: f64,
    /// The `eval.json` of the cell.
    pub eval_json: String,
}

/// Control period of Push-T (10 Hz), for the waiting time of `sync`.
pub const CONTROL_PERIOD_S: f64 = 0.1;

fn cell_dir(out: &Path, sampler: &str, strategy: &str, delay: usize) -> PathBuf {
    out.join(sampler).join(format!("{strategy}-d{delay}"))
}

/// Runs every cell not yet in `out` and returns all of them, in sampler, delay, strategy order.
///
/// # Errors
/// A checkpoint that is not a keypoint Push-T policy, a sampler that applies to none of the
/// checkpoints, a strategy the policy cannot run, a delay its horizon cannot hold, or an existing
/// `eval.json` that belongs to another setting (named, so it can be moved away).
pub fn run(opts: &ExecutionGridOptions, out: &Path) -> anyhow::Result<Vec<Cell>> {
    anyhow::ensure!(opts.episodes > 0, "the grid needs at least one episode per cell");
    let mut cells = Vec::new();
    let mut covered = vec![false; opts.samplers.len()];
    for checkpoint in &opts.checkpoints {
        let (mut policy, base, _) = saved::load_policy(checkpoint, true)?;
        anyhow::ensure!(base.task.name == TaskName::PushtLowdim, "bench execution runs keypoint Push-T; {} is a {} policy", checkpoint.display(), base.task.name);
        for (k, s) in opts.samplers.iter().enumerate() {
            if !s.applies_to(base.policy.kind) {
                continue;
            }
            covered[k] = true;
            let mut cfg = base.clone();
            cfg.apply_sampling(&mut policy, s)?;
            for &delay in &opts.delays {
                let strategies: Vec<Strategy> = if delay == 0 { vec![Strategy::Sync] } else { opts.strategies.clone() };
                for strategy in strategies {
                    cells.push(cell(&policy, &cfg, checkpoint, &s.name(), strategy, delay, opts, out)?);
                }
            }
        }
    }
    if let Some(k) = covered.iter().position(|c| !c) {
        anyhow::bail!("sampler {} applies to none of the checkpoints given", opts.samplers[k].name());
    }
    Ok(cells)
}

#[allow(clippy::too_many_arguments)]
fn cell(policy: &crate::policy::Policy, base: &RunConfig, checkpoint: &Path, sampler: &str, strategy: Strategy, delay: usize, opts: &ExecutionGridOptions, out: &Path) -> anyhow::Result<Cell> {
    let dir = cell_dir(out, sampler, strategy.name(), delay);
    let path = dir.join("eval.json");
    let report: PushTReport = if path.exists() {
        let r: PushTReport = read_json(&path, "a Push-T eval.json")?;
        let same = r.run.checkpoint.as_deref() == Some(&*checkpoint.display().to_string())
            && r.run.execution.execution == strategy.name()
            && r.run.execution.delay_steps == delay
            && r.episodes.len() == opts.episodes;
        anyhow::ensure!(
            same,
            "{} holds another evaluation (checkpoint {:?}, {} with delay {}, {} episodes) than this grid's cell ({}, {} with delay {delay}, {} episodes): move it away to rerun the cell",
            path.display(),
            r.run.checkpoint,
            r.run.execution.execution,
            r.run.execution.delay_steps,
            r.episodes.len(),
            checkpoint.display(),
            strategy.name(),
            opts.episodes
        );
        r
    } else {
        let mut cfg = base.clone();
        cfg.eval.execution = strategy.name().into();
        cfg.eval.delay_steps = delay;
        cfg.eval.episodes = opts.episodes;
        cfg.eval.videos = 0;
        cfg.eval.execution().with_context(|| format!("cell {sampler} {} d={delay}", strategy.name()))?;
        if !opts.quiet {
            eprintln!("== {sampler}, {} with a {delay}-step delay: {} episodes into {}", strategy.name(), opts.episodes, dir.display());
        }
        match super::evaluate_checkpoint(policy, checkpoint, &dir, &cfg, opts.quiet)? {
            crate::eval::TaskReport::PushT(r) => r,
            _ => anyhow::bail!("{}: not a Push-T evaluation", checkpoint.display()),
        }
    };
    let scores: Vec<f64> = report.episodes.iter().map(|e| e.max_reward).collect();
    let run = &report.run;
    Ok(Cell {
        sampler: sampler.into(),
        checkpoint: checkpoint.display().to_string(),
        execution: strategy.name().into(),
        delay_steps: delay,
        episodes: scores.len(),
        mean_score: report.mean_score,
        score_se: standard_error(&scores),
        success_rate: report.success_rate,
        boundary_jump: run.execution.smoothness.boundary_jump,
        jerk: run.execution.smoothness.jerk,
        wait_steps_per_episode: run.execution.wait_steps as f64 / scores.len().max(1) as f64,
        chunk_ms: run.ms_per_call(),
        wall_s: run.wall_s,
        eval_json: path.display().to_string(),
    })
}

/// The two ratios of one sampler at one delay: `rtc`'s score over the zero-delay score, and
/// `rtc`'s boundary jump over `async`'s (`None` where a cell is missing).
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct Ratios {
    pub sampler: String,
    pub execution: String,
    pub delay_steps: usize,
    pub score_kept: Option<f64>,
    pub jump_vs_async: Option<f64>,
}

/// [`Ratios`] for every real-time-chunking cell with a delay.
pub fn ratios(cells: &[Cell]) -> Vec<Ratios> {
    let find = |sampler: &str, execution: &str, d: usize| cells.iter().find(|c| c.sampler == sampler && c.execution == execution && c.delay_steps == d);
    cells
        .iter()
        .filter(|c| c.delay_steps > 0 && c.execution.starts_with("rtc"))
        .map(|c| Ratios {
            sampler: c.sampler.clone(),
            execution: c.execution.clone(),
            delay_steps: c.delay_steps,
            score_kept: find(&c.sampler, "sync", 0).filter(|z| z.mean_score > 0.0).map(|z| c.mean_score / z.mean_score),
            jump_vs_async: find(&c.sampler, "async", c.delay_steps).filter(|a| a.boundary_jump > 0.0).map(|a| c.boundary_jump / a.boundary_jump),
        })
        .collect()
}

/// Writes `OUT/summary.md` (a header naming the episodes, threads and CPU, then [`table`]),
/// `OUT/summary.json` (the cells) and `OUT/execution.png` ([`plot`]); returns summary.md's text.
///
/// # Errors
/// A file cannot be written.
pub fn write_summary(cells: &[Cell], opts: &ExecutionGridOptions, out: &Path) -> anyhow::Result<String> {
    let cpu = crate::runtime::cpu::CpuFeatures::detect().describe();
    let md = format!("closed-loop keypoint Push-T, {} episodes per cell, libtorch threads: {}; CPU: {cpu}\n\n{}", opts.episodes, opts.threads, table(cells));
    write_atomic(&out.join("summary.md"), md.as_bytes())?;
    write_json(&out.join("summary.json"), &cells)?;
    plot(cells, &out.join("execution.png"), "Push-T under inference delay: score and boundary jump per strategy")?;
    Ok(md)
}

/// The grid as a markdown table, then the ratios.
pub fn table(cells: &[Cell]) -> String {
    let mut s = String::from(
        "| sampler | delay d | strategy | mean score | success | boundary jump (px²) | jerk (px²) | steps waited / episode | waiting at 10 Hz (s / episode) | ms / batched call |\n|---|---:|---|---:|---:|---:|---:|---:|---:|---:|\n",
    );
    for c in cells {
        let strategy = if c.delay_steps == 0 { "all (identical at d = 0)".to_string() } else { c.execution.clone() };
        s += &format!(
            "| {} | {} | {} | {:.3} ± {:.3} | {:.0}% | {:.1} | {:.1} | {:.1} | {:.1} | {:.0} |\n",
            c.sampler,
            c.delay_steps,
            strategy,
            c.mean_score,
            c.score_se,
            100.0 * c.success_rate,
            c.boundary_jump,
            c.jerk,
            c.wait_steps_per_episode,
            c.wait_steps_per_episode * CONTROL_PERIOD_S,
            c.chunk_ms
        );
    }
    let r = ratios(cells);
    if !r.is_empty() {
        s += "\n| sampler | delay d | strategy | score / zero-delay score (bar at d = 3: ≥ 0.95) | boundary jump / async's (bar at d = 3: ≤ 0.5) |\n|---|---:|---|---:|---:|\n";
        let f = |v: Option<f64>| v.map_or("-".into(), |v| format!("{v:.2}"));
        for x in r {
            s += &format!("| {} | {} | {} | {} | {} |\n", x.sampler, x.delay_steps, x.execution, f(x.score_kept), f(x.jump_vs_async));
        }
    }
    s
}

/// Score and boundary jump against the delay, one line per strategy, one row of two panels per
/// sampler (the d = 0 point, `sync`'s, starts every line).
///
/// # Errors
/// The file cannot be written.
pub fn plot(cells: &[Cell], path: &Path, title: &str) -> anyhow::Result<()> {
    let mut samplers: Vec<&str> = Vec::new();
    for c in cells {
        if !samplers.contains(&c.sampler.as_str()) {
            samplers.push(&c.sampler);
        }
    }
    let mut strategies: Vec<&str> = Vec::new();
    for c in cells.iter().filter(|c| c.delay_steps > 0) {
        if !strategies.contains(&c.execution.as_str()) {
            strategies.push(&c.execution);
        }
    }
    let rows = samplers.len().max(1);
    let root = BitMapBackend::new(path, (1100, 60 + 300 * rows as u32)).into_drawing_area();
    root.fill(&WHITE)?;
    let root = root.titled(title, ("sans-serif", 22))?;
    let max_d = cells.iter().map(|c| c.delay_steps).max().unwrap_or(1).max(1) as f64;
    let colors = [RGBColor(100, 100, 100), RGBColor(214, 39, 40), RGBColor(31, 119, 180), RGBColor(44, 160, 44), RGBColor(148, 103, 189)];
    let panels = root.split_evenly((rows, 2));
    for (r, sampler) in samplers.iter().enumerate() {
        let mine: Vec<&Cell> = cells.iter().filter(|c| c.sampler == *sampler).collect();
        let zero = mine.iter().find(|c| c.delay_steps == 0);
        for (p, (metric, label)) in [(0usize, "mean score"), (1, "boundary jump (px²)")].into_iter().enumerate() {
            let value = |c: &Cell| if metric == 0 { c.mean_score } else { c.boundary_jump };
            let hi = mine.iter().map(|c| value(c)).fold(0.0f64, f64::max);
            let hi = if metric == 0 { 1.0 } else { (hi * 1.1).max(1e-6) };
            let mut chart = ChartBuilder::on(&panels[2 * r + p])
                .caption(format!("{sampler}: {label}"), ("sans-serif", 16))
                .margin(10)
                .x_label_area_size(30)
                .y_label_area_size(55)
                .build_cartesian_2d(-0.2f64..max_d + 0.2, 0f64..hi)?;
            chart.configure_mesh().x_desc("inference delay d (control steps)").y_desc(label).light_line_style(WHITE).draw()?;
            for (k, strategy) in strategies.iter().enumerate() {
                let color = colors[k % colors.len()];
                let mut points: Vec<(f64, f64)> = zero.iter().map(|z| (0.0, value(z))).collect();
                let mut rest: Vec<(f64, f64)> = mine.iter().filter(|c| c.delay_steps > 0 && c.execution == *strategy).map(|c| (c.delay_steps as f64, value(c))).collect();
                rest.sort_by(|a, b| a.0.total_cmp(&b.0));
                points.extend(rest);
                chart
                    .draw_series(LineSeries::new(points.iter().copied(), color.stroke_width(2)))?
                    .label(*strategy)
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2)));
                chart.draw_series(points.iter().map(|&q| Circle::new(q, 3, color.filled())))?;
            }
            // Scores fall with the delay and jumps rise: keep the legend off the lines' ends.
            let corner = if metric == 0 { SeriesLabelPosition::LowerLeft } else { SeriesLabelPosition::UpperLeft };
            chart.configure_series_labels().position(corner).background_style(WHITE.mix(0.8)).border_style(BLACK).draw()?;
        }
    }
    root.present().with_context(|| format!("cannot write {}", path.display()))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn c(sampler: &str, execution: &str, d: usize, score: f64, jump: f64) -> Cell {
        Cell {
            sampler: sampler.into(),
            checkpoint: "x".into(),
            execution: execution.into(),
            delay_steps: d,
            episodes: 2,
            mean_score: score,
            score_se: 0.0,
            success_rate: 0.0,
            boundary_jump: jump,
            jerk: 0.0,
            wait_steps_per_episode: 0.0,
            chunk_ms: 0.0,
            wall_s: 0.0,
            eval_json: String::new(),
        }
    }

    #[test]
    fn the_ratios_compare_rtc_with_zero_delay_and_with_async_at_the_same_delay() {
        let cells = [c("ddim-10", "sync", 0, 0.8, 100.0), c("ddim-10", "async", 3, 0.6, 400.0), c("ddim-10", "rtc", 3, 0.76, 100.0), c("ddim-10", "rtc", 2, 0.4, 1.0)];
        let r = ratios(&cells);
        assert_eq!(r.len(), 2);
        assert!((r[0].score_kept.unwrap() - 0.95).abs() < 1e-12);
        assert!((r[0].jump_vs_async.unwrap() - 0.25).abs() < 1e-12);
        assert!((r[1].score_kept.unwrap() - 0.5).abs() < 1e-12);
        assert_eq!(r[1].jump_vs_async, None, "no async cell at d = 2");
        let t = table(&cells);
        assert!(t.contains("| ddim-10 | 3 | rtc | 0.95 | 0.25 |"), "{t}");
        assert!(t.contains("all (identical at d = 0)"), "{t}");
    }
}
