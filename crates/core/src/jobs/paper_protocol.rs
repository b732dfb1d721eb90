//! The paper's evaluation protocol (Chi et al., RSS 2023, §5): every method trained for the
//! same number of steps, evaluated at fixed points during training, and reported per cell as
//! the **maximum** over the evaluations and the **mean of the last evaluations** (the paper:
//! "max / average of the last 10 checkpoints", over 3 training seeds).
//!
//! A [`Plan`] (a TOML file, e.g. `configs/compare/pusht-paper.toml`) names the rows: a preset,
//! its overrides and its training seeds. Each (row, seed) is one run folder,
//! `OUT/<row>/seed-<seed>/`, trained in segments up to each evaluation point:
//!
//! ```text
//! for point in steps/E, 2·steps/E, …, steps:
//!     if OUT/<row>/seed-<s>/evals/step-<point>/point.json exists: skip      (never redone)
//!     train (resuming) until step = point, checkpoint
//!     evaluate the checkpoint (EMA weights) with cfg.eval's protocol → eval.json, point.json
//! ```
//!
//! Training is exact across segments and interruptions (every random draw of step k is seeded
//! from (seed, k); see [`crate::train::trainer`]), so a run stopped anywhere and resumed gives
//! the same weights and evaluations as one uninterrupted run.
//!
//! # Statistics
//! For a row with seeds s = 1..S and evaluations e = 1..E of success rate (or mean score) y_se:
//! - max_s = max_e y_se, last_s = mean of y_se over the last L evaluations;
//! - the cell is mean_s(max_s) ± SE, with SE = sd_s / √S across seeds (none with one seed);
//! - beside it, the standard error of one 50-episode evaluation: sd(episode scores) / √n of the
//!   row's final evaluation (binomial √(p(1−p)/n) for success).
use std::path::{Path, PathBuf};

use anyhow::Context;
use plotters::prelude::*;
use serde::{Deserialize, Serialize};

use crate::atomic::write_json;
use crate::config::RunConfig;
use crate::train::{saved, TrainOptions};

/// A comparison table: rows of (preset, overrides, seeds) at one training budget.
#[derive(Deserialize, Serialize, Clone, Debug)]
#[serde(deny_unknown_fields)]
pub struct Plan {
    /// The table's title (plots and summary).
    pub title: String,
    /// Training steps of every row (equal budgets), unless a row sets its own.
    pub steps: usize,
    /// Evaluations per run, evenly spaced: steps/E, 2·steps/E, …, steps.
    pub evaluations: usize,
    /// How many of the last evaluations are averaged.
    pub last: usize,
    /// Where the first evaluation is, as a fraction of a run's steps (default 1/E: the E
    /// evaluations at steps/E, 2·steps/E, …, steps); the rest are evenly spaced up to the end.
    #[serde(default)]
    pub first_evaluation: Option<f64>,
    /// `key=value` overrides of every row (the task, its data and its evaluation), before the
    /// row's own.
    #[serde(default)]
    pub set: Vec<String>,
    #[serde(rename = "row")]
    pub rows: Vec<PlanRow>,
}

/// One row of the table.
#[derive(Deserialize, Serialize, Clone, Debug)]
#[serde(deny_unknown_fields)]
pub struct PlanRow {
    /// Row label and folder name (letters, digits, `-`, `_`, `.`).
    pub name: String,
    /// A built-in preset (`diffpolicy presets`).
    pub preset: String,
    /// Training seeds, one run each.
    pub seeds: Vec<u64>,
    /// `key=value` overrides of the preset.
    #[serde(default)]
    pub set: Vec<String>,
    /// This row's own budget (a method whose reference trains it longer than the table's).
    #[serde(default)]
    pub steps: Option<usize>,
    /// What the row is, for the summary.
    #[serde(default)]
    pub note: String,
}

/// The shipped plans (`configs/compare/<name>.toml`), built into the binary so that
/// `diffpolicy compare --plan NAME` and `--task PREFIX` work outside the source tree.
pub const PLANS: &[(&str, &str)] = &[
    ("pusht-paper", include_str!("../../../../configs/compare/pusht-paper.toml")),
    ("robomimic-can-image", include_str!("../../../../configs/compare/robomimic-can-image.toml")),
    ("robomimic-can-mh", include_str!("../../../../configs/compare/robomimic-can-mh.toml")),
    ("robomimic-can-ph", include_str!("../../../../configs/compare/robomimic-can-ph.toml")),
    ("robomimic-square-mh", include_str!("../../../../configs/compare/robomimic-square-mh.toml")),
    ("robomimic-square-ph", include_str!("../../../../configs/compare/robomimic-square-ph.toml")),
    ("robomimic-transport-mh", include_str!("../../../../configs/compare/robomimic-transport-mh.toml")),
    ("robomimic-transport-ph", include_str!("../../../../configs/compare/robomimic-transport-ph.toml")),
];

/// The shipped plans of a task, in [`PLANS`]' order: `robomimic-can` gives `robomimic-can-image`,
/// `robomimic-can-mh` and `robomimic-can-ph`, `robomimic` every robomimic plan, a full name that
/// plan alone.
pub fn task_plans(task: &str) -> anyhow::Result<Vec<&'static str>> {
    let names: Vec<&str> = PLANS.iter().map(|(n, _)| *n).filter(|n| *n == task || n.starts_with(&format!("{task}-"))).collect();
    anyhow::ensure!(!names.is_empty(), "no shipped plan for task `{task}` (the plans: {})", PLANS.iter().map(|(n, _)| *n).collect::<Vec<_>>().join(", "));
    Ok(names)
}

impl Plan {
    /// A plan file, or a shipped plan by name ([`PLANS`]); returns the plan's name (the file's
    /// stem) with it.
    pub fn resolve(arg: &Path) -> anyhow::Result<(String, Self)> {
        let name = arg.file_stem().unwrap_or_default().to_string_lossy().into_owned();
        if arg.is_file() {
            return Ok((name, Self::from_file(arg)?));
        }
        let text = arg.to_str().and_then(|a| PLANS.iter().find(|(n, _)| *n == a)).map(|(_, t)| *t).with_context(|| {
            format!("no plan file {} and no shipped plan of that name (the plans: {})", arg.display(), PLANS.iter().map(|(n, _)| *n).collect::<Vec<_>>().join(", "))
        })?;
        let plan: Plan = toml::from_str(text).with_context(|| format!("shipped plan {name}"))?;
        plan.validate().with_context(|| format!("shipped plan {name}"))?;
        Ok((name, plan))
    }

    /// Reads and checks a plan file.
    pub fn from_file(path: &Path) -> anyhow::Result<Self> {
        let text = std::fs::read_to_string(path).with_context(|| format!("cannot read plan {}", path.display()))?;
        let plan: Plan = toml::from_str(&text).with_context(|| format!("plan {} is not a comparison plan", path.display()))?;
        plan.validate().with_context(|| format!("plan {}", path.display()))?;
        Ok(plan)
    }

    fn validate(&self) -> anyhow::Result<()> {
        anyhow::ensure!(self.evaluations > 0, "`evaluations` must be at least 1");
        anyhow::ensure!((1..=self.evaluations).contains(&self.last), "`last` = {} must be between 1 and `evaluations` = {}", self.last, self.evaluations);
        anyhow::ensure!(!self.rows.is_empty(), "no [[row]]");
        if let Some(f) = self.first_evaluation {
            anyhow::ensure!(f > 0.0 && f <= 1.0, "`first_evaluation` = {f} must be a fraction of the run in (0, 1]");
        }
        for (i, r) in self.rows.iter().enumerate() {
            let steps = r.steps.unwrap_or(self.steps);
            anyhow::ensure!(steps >= self.evaluations, "row `{}`: {steps} steps cannot hold {} evaluations", r.name, self.evaluations);
            anyhow::ensure!(
                !r.name.is_empty() && r.name.chars().all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c)) && !r.name.starts_with('.'),
                "row {}: name `{}` must be letters, digits, `-`, `_` or `.` (it names a folder)",
                i + 1,
                r.name
            );
            anyhow::ensure!(!r.seeds.is_empty(), "row `{}`: no seeds", r.name);
            anyhow::ensure!(self.rows[..i].iter().all(|o| o.name != r.name), "row `{}` appears twice", r.name);
            let mut seeds = r.seeds.clone();
            seeds.sort_unstable();
            seeds.dedup();
            anyhow::ensure!(seeds.len() == r.seeds.len(), "row `{}`: a seed repeats", r.name);
        }
        Ok(())
    }

    /// The evaluation points of a run of `steps` steps: evenly spaced from the first
    /// ([`Self::first_evaluation`]) to `steps`.
    pub fn points(&self, steps: usize) -> Vec<usize> {
        let e = self.evaluations;
        match self.first_evaluation {
            None => (1..=e).map(|i| i * steps / e).collect(),
            Some(_) if e == 1 => vec![steps],
            Some(f) => {
                let first = ((f * steps as f64).round() as usize).clamp(1, steps);
                (0..e).map(|i| first + i * (steps - first) / (e - 1)).collect()
            }
        }
    }

    /// Row `r`'s config for `seed`, with the shared `overrides` (`train.threads=1`, …) last.
    pub fn run_config(&self, r: &PlanRow, seed: u64, overrides: &[String]) -> anyhow::Result<RunConfig> {
        let steps = r.steps.unwrap_or(self.steps);
        let mut set = self.set.clone();
        set.extend(r.set.iter().cloned());
        // The protocol evaluates between segments; in-loop evaluations would only repeat them.
        set.extend([format!("train.steps={steps}"), format!("train.seed={seed}"), "train.eval_every=0".into()]);
        set.extend(overrides.iter().cloned());
        let cfg = RunConfig::preset(&r.preset).with_context(|| format!("row `{}`", r.name))?;
        cfg.with_overrides(&set).with_context(|| format!("row `{}` (seed {seed})", r.name))
    }
}

/// One evaluation point of one run, written as `point.json` after its `eval.json`.
#[derive(Serialize, Deserialize, Clone, Debug)]
pub struct Point {
    pub step: usize,
    pub mean_score: f64,
    pub success_rate: f64,
    /// Per-episode scores (Push-T: the episode's maximum coverage reward; robomimic: 0/1).
    pub episode_scores: Vec<f64>,
    pub episode_success: Vec<bool>,
    pub eval_wall_s: f64,
    pub env_steps_per_s: f64,
    /// Training wall time up to this step (the checkpoint's clock).
    pub train_elapsed_s: f64,
}

/// What to do.
pub struct Options {
    pub plan: Plan,
    pub out: PathBuf,
    /// Shared `key=value` overrides (not results-relevant ones such as `train.threads=1`, or the
    /// run folders will refuse to resume).
    pub overrides: Vec<String>,
    /// Only these rows (all when empty).
    pub only: Vec<String>,
    /// Write the summary from what exists; train and evaluate nothing.
    pub summary_only: bool,
    pub quiet: bool,
}

/// One row of the summary.
#[derive(Serialize, Deserialize, Clone, Debug)]
pub struct Cell {
    pub name: String,
    pub method: String,
    pub preset: String,
    pub note: String,
    pub params: i64,
    pub steps: usize,
    pub seeds: Vec<u64>,
    /// Evaluations finished per seed (of `evaluations`).
    pub finished: Vec<usize>,
    pub evaluations: usize,
    pub max_success: Stat,
    pub last_success: Stat,
    pub max_score: Stat,
    pub last_score: Stat,
    /// Standard errors of the final evaluation's 50-episode means (first seed).
    pub episode_se_success: f64,
    pub episode_se_score: f64,
    /// Median wall time of one batch-1 policy call on the final checkpoint (one chunk), ms; NaN
    /// until the row's first run is finished.
    pub latency_ms: f64,
    /// The latency was timed alone ([`remeasure_latency`]), not beside the other jobs.
    #[serde(default)]
    pub latency_alone: bool,
    pub env_steps_per_s: f64,
    /// Training seconds per step and per evaluation (first seed, wall clock).
    pub train_s_per_step: f64,
    pub eval_s: f64,
    /// (seed, step, success, score) of every evaluation.
    pub curve: Vec<(u64, usize, f64, f64)>,
}

/// Mean over seeds and its standard error (None with one seed).
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq)]
pub struct Stat {
    pub mean: f64,
    pub se: Option<f64>,
}

impl Stat {
    pub fn of(values: &[f64]) -> Self {
        let n = values.len() as f64;
        let mean = values.iter().sum::<f64>() / n;
        let se = (values.len() > 1).then(|| (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt() / n.sqrt());
        Self { mean, se }
    }
}

/// Standard error of the mean of `values` (sample standard deviation / √n; 0 for one value).
pub fn standard_error(values: &[f64]) -> f64 {
    Stat::of(values).se.unwrap_or(0.0)
}

/// Runs (or resumes) every run of the plan, then writes `OUT/summary.{md,json}` and
/// `OUT/curves.png`. Runs are taken in the plan's order, row by row and seed by seed, so a plan
/// lists first what must finish first.
pub fn run(opts: &Options) -> anyhow::Result<Vec<Cell>> {
    let plan = &opts.plan;
    let rows = chosen_rows(plan, &opts.only)?;
    // Every config first: a typo in the plan fails before hours of training.
    for r in &rows {
        for &seed in &r.seeds {
            plan.run_config(r, seed, &opts.overrides)?;
        }
    }
    if !opts.summary_only {
        for r in &rows {
            for &seed in &r.seeds {
                run_one(plan, r, seed, opts)?;
            }
        }
    }
    summarize(plan, &opts.out, &opts.overrides)
}

/// The rows `--only` names (every row when it names none), each checked to be the plan's.
fn chosen_rows<'a>(plan: &'a Plan, only: &[String]) -> anyhow::Result<Vec<&'a PlanRow>> {
    for name in only {
        anyhow::ensure!(plan.rows.iter().any(|r| &r.name == name), "--only {name}: the plan has no row `{name}` (rows: {})", row_names(plan));
    }
    Ok(plan.rows.iter().filter(|r| only.is_empty() || only.contains(&r.name)).collect())
}

fn row_names(plan: &Plan) -> String {
    plan.rows.iter().map(|r| r.name.as_str()).collect::<Vec<_>>().join(", ")
}

/// `OUT/<row>/seed-<seed>`.
pub fn run_dir(out: &Path, row: &PlanRow, seed: u64) -> PathBuf {
    out.join(&row.name).join(format!("seed-{seed}"))
}

fn point_dir(run_dir: &Path, step: usize) -> PathBuf {
    run_dir.join("evals").join(format!("step-{step:07}"))
}

/// Trains and evaluates one (row, seed) up to its last evaluation point, skipping finished points.
fn run_one(plan: &Plan, row: &PlanRow, seed: u64, opts: &Options) -> anyhow::Result<()> {
    let cfg = plan.run_config(row, seed, &opts.overrides)?;
    let dir = run_dir(&opts.out, row, seed);
    let points = plan.points(cfg.train.steps);
    let videos = cfg.eval.videos;
    for (i, &point) in points.iter().enumerate() {
        let marker = point_dir(&dir, point).join("point.json");
        if marker.exists() {
            continue;
        }
        if !opts.quiet {
            eprintln!("== {} seed {seed}: train to step {point}, then evaluate ({}/{}) ==", row.name, i + 1, points.len());
        }
        let latest = saved::latest_path(&dir);
        if latest.exists() {
            let step = saved::read_state(&latest)?.step;
            anyhow::ensure!(
                step <= point,
                "{}: the run is at step {step}, past the unevaluated point {point}; evaluations are made from the checkpoint at their step, so remove the run folder (or {}) to redo it",
                dir.display(),
                latest.display()
            );
        }
        let train_opts = TrainOptions { resume: true, quiet: opts.quiet, stop_at: Some(point), ..Default::default() };
        let outcome = super::prepare_and_train(&cfg, &dir, &train_opts)?;
        anyhow::ensure!(outcome.step == point, "{}: training stopped at step {} instead of {point}", dir.display(), outcome.step);
        let (policy, mut eval_cfg, state) = saved::load_policy(&outcome.checkpoint, true)?;
        // Videos only of the final evaluation (the run's own config stays as it is: a changed
        // one would refuse the next segment's resume).
        eval_cfg.eval.videos = if i + 1 == points.len() { videos } else { 0 };
        let out = point_dir(&dir, point);
        let t0 = std::time::Instant::now();
        let report = super::evaluate_checkpoint(&policy, &outcome.checkpoint, &out, &eval_cfg, opts.quiet)?;
        let (episode_scores, episode_success) = report.episode_outcomes();
        let score = report.score();
        let p = Point {
            step: point,
            mean_score: score.mean_score,
            success_rate: score.success_rate,
            episode_scores,
            episode_success,
            eval_wall_s: t0.elapsed().as_secs_f64(),
            env_steps_per_s: report.env_steps_per_s(),
            train_elapsed_s: state.elapsed_s,
        };
        if i + 1 == points.len() {
            // Measured once, on the final checkpoint (11 batch-1 calls), not at every summary;
            // before the point's marker, so an interrupted run cannot end without it.
            write_json(&dir.join("final.json"), &Final::measure(&policy, eval_cfg.eval.num_inference_steps, false)?)?;
        }
        write_json(&marker, &p)?;
        if !opts.quiet {
            eprintln!("{} seed {seed} @ {point}: {}", row.name, report.summary());
        }
        // The summary after every point, so the table fills in while the runs go on.
        summarize(plan, &opts.out, &opts.overrides)?;
    }
    Ok(())
}

/// The measured cost of one row: training seconds per step and seconds per evaluation.
#[derive(Serialize, Deserialize, Clone, Debug)]
pub struct Cost {
    pub name: String,
    pub s_per_step: f64,
    pub eval_s: f64,
    pub steps: usize,
    pub runs: usize,
    /// `runs × (steps × s_per_step + evaluations × eval_s)`, hours.
    pub hours: f64,
}

/// The episodes [`estimate`] runs of an evaluation (scaled to the evaluation's count).
pub const ESTIMATE_EPISODES: usize = 10;

/// Measures every row's cost before the table is run: `steps` training steps (timed as the
/// difference between runs of `steps + 5` and 5 steps, so start-up and the first steps' warm-up
/// cancel) and an evaluation ([`ESTIMATE_EPISODES`] episodes, scaled), on the machine as it is
/// (give `train.threads=1` to measure the background setting). Writes `OUT/estimate.{md,json}`;
/// the runs go to a scratch folder.

pub fn estimate(plan: &Plan, out: &Path, overrides: &[String], only: &[String], steps: usize, quiet: bool) -> anyhow::Result<Vec<Cost>> {
    let rows = chosen_rows(plan, only)?;
    let scratch = out.join("estimate-runs");
    let mut costs = Vec::new();
    for r in rows {
        let cfg = plan.run_config(r, r.seeds[0], overrides)?;
        let timed = |n: usize| -> anyhow::Result<(f64, PathBuf)> {
            let dir = scratch.join(format!("{}-{n}", r.name));
            if dir.exists() {
                std::fs::remove_dir_all(&dir).with_context(|| format!("cannot remove {}", dir.display()))?;
            }
            // The same schedule as the real run (train.steps unchanged): only the stop differs.
            let t0 = std::time::Instant::now();
            let outcome = super::prepare_and_train(&cfg, &dir, &TrainOptions { quiet: true, stop_at: Some(n), ..Default::default() })?;
            Ok((t0.elapsed().as_secs_f64(), outcome.checkpoint))
        };
        let (short, _) = timed(5)?;
        let (long, checkpoint) = timed(5 + steps)?;
        let s_per_step = ((long - short) / steps as f64).max(0.0);
        let (policy, mut eval_cfg, _) = saved::load_policy(&checkpoint, true)?;
        eval_cfg.eval.videos = 0;
        // An untrained policy's episodes all run to max_steps, so each costs about the same: a
        // few of them, scaled, measure an evaluation (an upper bound: trained ones end earlier).
        let episodes = eval_cfg.eval.episodes;
        eval_cfg.eval.episodes = episodes.min(ESTIMATE_EPISODES);
        let t0 = std::time::Instant::now();
        super::evaluate_checkpoint(&policy, &checkpoint, &scratch.join(format!("{}-eval", r.name)), &eval_cfg, true)?;
        let eval_s = t0.elapsed().as_secs_f64() * episodes as f64 / eval_cfg.eval.episodes.max(1) as f64;
        let hours = r.seeds.len() as f64 * (cfg.train.steps as f64 * s_per_step + plan.evaluations as f64 * eval_s) / 3600.0;
        if !quiet {
            eprintln!("{}: {s_per_step:.3} s/step, {eval_s:.0} s per evaluation: {hours:.1} h for {} run(s) of {} steps", r.name, r.seeds.len(), cfg.train.steps);
        }
        costs.push(Cost { name: r.name.clone(), s_per_step, eval_s, steps: cfg.train.steps, runs: r.seeds.len(), hours });
    }
    std::fs::remove_dir_all(&scratch).with_context(|| format!("cannot remove {}", scratch.display()))?;
    let total: f64 = costs.iter().map(|c| c.hours).sum();
    let mut md = format!(
        "# Cost of `{}`\n\nTraining: the time of {steps} steps after 5 warm-up ones; an evaluation: {ESTIMATE_EPISODES} episodes of an untrained policy (each to max_steps), scaled to the protocol's count (an upper bound).\n\n| row | s/step | s/evaluation | steps | runs | hours |\n|---|---:|---:|---:|---:|---:|\n",
        plan.title
    );
    for c in &costs {
        md += &format!("| {} | {:.3} | {:.0} | {} | {} | {:.1} |\n", c.name, c.s_per_step, c.eval_s, c.steps, c.runs, c.hours);
    }
    md += &format!("| **total** | | | | {} | **{total:.1}** |\n", costs.iter().map(|c| c.runs).sum::<usize>());
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    write_json(&out.join("estimate.json"), &costs)?;
    crate::atomic::write_atomic(&out.join("estimate.md"), md.as_bytes())?;
    Ok(costs)
}

/// A finished run's size and the batch-1 latency of its final checkpoint (`final.json`).
#[derive(Serialize, Deserialize, Clone, Debug)]
pub struct Final {
    pub params: i64,
    pub latency_ms: f64,
    /// Timed by [`remeasure_latency`] with nothing else running, not at the end of training
    /// beside the other lane's jobs.
    #[serde(default)]
    pub alone: bool,
    /// The CPU it was timed on (absent in files written before it was recorded).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub cpu: Option<String>,
}

/// Batch-1 calls timed per latency (the median is kept).
const LATENCY_CALLS: usize = 11;

impl Final {
    /// `policy`'s size and its median batch-1 chunk latency over [`LATENCY_CALLS`] calls, on
    /// this CPU; `alone`: nothing else ran ([`remeasure_latency`]).
    fn measure(policy: &crate::policy::Policy, num_inference_steps: usize, alone: bool) -> anyhow::Result<Self> {
        let latency_ms = crate::bench::policy::chunk_latency_ms(policy, num_inference_steps, LATENCY_CALLS)?;
        Ok(Self { params: policy.num_params(), latency_ms, alone, cpu: Some(crate::runtime::cpu::CpuFeatures::detect().describe()) })
    }
}

/// Re-times every finished row's final checkpoint (its first seed) on the machine as it is now,
/// for a latency column not inflated by the jobs that shared the cores at the end of training:
/// run it when nothing else runs. `train.threads` of the row's config (the table's
/// `--set train.threads=1`) sets the libtorch threads. Rewrites each `final.json` (marked
/// `alone`) and the summary.
pub fn remeasure_latency(plan: &Plan, out: &Path, overrides: &[String], only: &[String]) -> anyhow::Result<Vec<Cell>> {
    for r in chosen_rows(plan, only)? {
        let dir = run_dir(out, r, r.seeds[0]);
        if !dir.join("final.json").exists() {
            continue;
        }
        let cfg = plan.run_config(r, r.seeds[0], overrides)?;
        if cfg.train.threads > 0 {
            tch::set_num_threads(cfg.train.threads as i32);
        }
        let (policy, eval_cfg, _) = saved::load_policy(&saved::latest_path(&dir), true)?;
        let f = Final::measure(&policy, eval_cfg.eval.num_inference_steps, true)?;
        eprintln!("{}: {:.1} ms per chunk (batch 1, {} thread(s))", r.name, f.latency_ms, tch::get_num_threads());
        write_json(&dir.join("final.json"), &f)?;
    }
    summarize(plan, out, overrides)
}

/// The finished points of a run, in step order.
fn read_points(dir: &Path) -> anyhow::Result<Vec<Point>> {
    let evals = dir.join("evals");
    let mut points = Vec::new();
    let entries = match std::fs::read_dir(&evals) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(points),
        Err(e) => return Err(e).with_context(|| format!("cannot read {}", evals.display())),
    };
    for entry in entries {
        let path = entry.with_context(|| format!("cannot read {}", evals.display()))?.path().join("point.json");
        if path.exists() {
            points.push(crate::atomic::read_json::<Point>(&path, "an evaluation point")?);
        }
    }
    points.sort_by_key(|p| p.step);
    Ok(points)
}

/// Reads every run folder of the plan and writes `OUT/summary.{json,md}` and `OUT/curves.png`.
pub fn summarize(plan: &Plan, out: &Path, overrides: &[String]) -> anyhow::Result<Vec<Cell>> {
    let mut cells = Vec::new();
    // Each row's latest evaluation of its first started seed: (label, evaluation folder).
    let mut latest = Vec::new();
    for r in &plan.rows {
        let cfg = plan.run_config(r, r.seeds[0], overrides)?;
        let per_seed: Vec<(u64, Vec<Point>)> = r.seeds.iter().map(|&s| Ok((s, read_points(&run_dir(out, r, s))?))).collect::<anyhow::Result<_>>()?;
        let started: Vec<&(u64, Vec<Point>)> = per_seed.iter().filter(|(_, p)| !p.is_empty()).collect();
        if started.is_empty() {
            continue;
        }
        let stat = |f: &dyn Fn(&[Point]) -> f64| Stat::of(&started.iter().map(|(_, p)| f(p)).collect::<Vec<_>>());
        let last = plan.last;
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
        let last_mean = |p: &[Point], f: fn(&Point) -> f64| mean(&p[p.len().saturating_sub(last)..].iter().map(f).collect::<Vec<_>>());
        let (first_seed, first) = (started[0].0, &started[0].1);
        let final_point = first.last().context("no points")?;
        latest.push((format!("{} @ {}", r.name, final_point.step), point_dir(&run_dir(out, r, first_seed), final_point.step)));
        // Size and latency once the first seed's run is finished (NaN before).
        let fin: Option<Final> = std::fs::read_to_string(run_dir(out, r, first_seed).join("final.json")).ok().and_then(|t| serde_json::from_str(&t).ok());
        let (params, latency_ms, latency_alone) = fin.map_or((0, f64::NAN, false), |f| (f.params, f.latency_ms, f.alone));
        let n = final_point.episode_success.len().max(1) as f64;
        let p = final_point.success_rate;
        let train_s_per_step = final_point.train_elapsed_s / final_point.step.max(1) as f64;
        cells.push(Cell {
            name: r.name.clone(),
            method: cfg.policy.method_name().into(),
            preset: r.preset.clone(),
            note: r.note.clone(),
            params,
            steps: cfg.train.steps,
            seeds: r.seeds.clone(),
            finished: per_seed.iter().map(|(_, p)| p.len()).collect(),
            evaluations: plan.evaluations,
            max_success: stat(&|p| p.iter().map(|q| q.success_rate).fold(f64::MIN, f64::max)),
            last_success: stat(&|p| last_mean(p, |q| q.success_rate)),
            max_score: stat(&|p| p.iter().map(|q| q.mean_score).fold(f64::MIN, f64::max)),
            last_score: stat(&|p| last_mean(p, |q| q.mean_score)),
            episode_se_success: (p * (1.0 - p) / n).sqrt(),
            episode_se_score: standard_error(&final_point.episode_scores),
            latency_ms,
            latency_alone,
            env_steps_per_s: final_point.env_steps_per_s,
            train_s_per_step,
            eval_s: mean(&first.iter().map(|q| q.eval_wall_s).collect::<Vec<_>>()),
            curve: per_seed.iter().flat_map(|(s, p)| p.iter().map(move |q| (*s, q.step, q.success_rate, q.mean_score))).collect(),
        });
    }
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    write_json(&out.join("summary.json"), &cells)?;
    crate::atomic::write_atomic(&out.join("summary.md"), table(plan, &cells).as_bytes())?;
    curves(&out.join("curves.png"), plan, &cells)?;
    // A picture that cannot be drawn (say, the demonstrations' file moved) must not stop the
    // table: it is reported and the summary stands.
    if let Err(e) = eef_paths_picture(plan, out, overrides, &latest) {
        tracing::warn!("{}: no end-effector picture: {e:#}", out.display());
    }
    Ok(cells)
}

/// On a robomimic plan: `OUT/eef_paths.png`, the demonstrations' end-effector paths under the
/// first 10 rollouts of each row's `latest` evaluation (label, folder), once one has them.
fn eef_paths_picture(plan: &Plan, out: &Path, overrides: &[String], latest: &[(String, PathBuf)]) -> anyhow::Result<()> {
    use crate::eval::eef_paths::{self, EefPaths, FILE};
    let cfg = plan.run_config(&plan.rows[0], plan.rows[0].seeds[0], overrides)?;
    let (Some(task), data) = (&cfg.task.robomimic, Path::new(&cfg.task.dataset)) else { return Ok(()) };
    let mut rows = Vec::new();
    for (label, dir) in latest {
        if dir.join(FILE).exists() {
            rows.push((label.clone(), EefPaths::read(dir)?));
        }
    }
    if rows.is_empty() || !data.is_file() {
        return Ok(());
    }
    let demos = eef_paths::demo_paths(data, 100).with_context(|| format!("the end-effector picture's demonstrations ({})", data.display()))?;
    let title = format!("{}: {} demonstrations (grey), each row's first 10 test seeds (green: success, red: failure)", task.task, demos.len());
    eef_paths::plot(&out.join("eef_paths.png"), &title, &demos, &rows, 10)
}

fn fmt_stat(s: &Stat, pct: bool) -> String {
    let k = if pct { 100.0 } else { 1.0 };
    let (m, digits) = (s.mean * k, if pct { 0 } else { 3 });
    match s.se {
        Some(se) => format!("{m:.digits$} ± {:.digits$}", se * k),
        None => format!("{m:.digits$}"),
    }
}

/// The summary as Markdown: one row per plan row, success (and score) as max / last-L mean.
pub fn table(plan: &Plan, cells: &[Cell]) -> String {
    let mut s = format!(
        "# {}\n\n{} steps per run (unless a row says otherwise), {} evaluations at evenly spaced steps; \
         max = the best evaluation, last = the mean of the last {}; ± = standard error across seeds; \
         ±ep = the standard error of the final 50-episode evaluation.\n\n",
        plan.title, plan.steps, plan.evaluations, plan.last
    );
    s += "| row | method | seeds | evals done | success max | success last | score max | score last | ±ep (success / score) | params | s/step | eval s | chunk latency (b=1) | env steps/s |\n";
    s += "|---|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n";
    for c in cells {
        s += &format!(
            "| {} | {} | {} | {} | {}% | {}% | {} | {} | {:.0}% / {:.3} | {} | {:.2} | {:.0} | {} | {:.0} |\n",
            c.name,
            c.method,
            c.seeds.iter().map(u64::to_string).collect::<Vec<_>>().join(", "),
            c.finished.iter().map(|f| format!("{f}/{}", c.evaluations)).collect::<Vec<_>>().join(", "),
            fmt_stat(&c.max_success, true),
            fmt_stat(&c.last_success, true),
            fmt_stat(&c.max_score, false),
            fmt_stat(&c.last_score, false),
            100.0 * c.episode_se_success,
            c.episode_se_score,
            // Size and latency come with the row's first finished run.
            if c.params > 0 { format!("{:.2}M", c.params as f64 / 1e6) } else { "-".into() },
            c.train_s_per_step,
            c.eval_s,
            match (c.latency_ms.is_finite(), c.latency_alone) {
                (false, _) => "-".into(),
                (true, true) => format!("{:.1} ms", c.latency_ms),
                (true, false) => format!("{:.1} ms *", c.latency_ms),
            },
            c.env_steps_per_s,
        );
    }
    let notes: Vec<String> = cells.iter().filter(|c| !c.note.is_empty()).map(|c| format!("- **{}**: {}", c.name, c.note)).collect();
    if !notes.is_empty() {
        s += &format!("\n{}\n", notes.join("\n"));
    }
    if cells.iter().any(|c| c.latency_ms.is_finite() && !c.latency_alone) {
        s += "\n\\* timed at the end of training, beside the other jobs on the cores (an upper bound); `diffpolicy compare --plan P --latency` re-times them alone.\n";
    }
    s
}

const PALETTE: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
];

/// Success rate (left) and mean score (right) against training step, one line per run.
fn curves(path: &Path, plan: &Plan, cells: &[Cell]) -> anyhow::Result<()> {
    if cells.is_empty() {
        return Ok(());
    }
    let max_step = cells.iter().map(|c| c.steps).max().unwrap_or(1).max(1) as f64;
    let root = BitMapBackend::new(path, (1400, 560)).into_drawing_area();
    root.fill(&WHITE)?;
    let (left, right) = root.split_horizontally(700);
    for (area, label, pick) in [(&left, "success rate", 0usize), (&right, "mean score", 1)] {
        let mut chart = ChartBuilder::on(area)
            .caption(format!("{}: {label}", plan.title), ("sans-serif", 18))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(50)
            .build_cartesian_2d(0f64..max_step, 0f64..1.05)?;
        chart.configure_mesh().x_desc("training step").y_desc(label).draw()?;
        for (i, c) in cells.iter().enumerate() {
            let color = PALETTE[i % PALETTE.len()];
            for (k, &seed) in c.seeds.iter().enumerate() {
                let pts: Vec<(f64, f64)> = c.curve.iter().filter(|p| p.0 == seed).map(|p| (p.1 as f64, if pick == 0 { p.2 } else { p.3 })).collect();
                if pts.is_empty() {
                    continue;
                }
                let style = ShapeStyle { color: color.to_rgba(), filled: k == 0, stroke_width: if k == 0 { 2 } else { 1 } };
                let series = chart.draw_series(LineSeries::new(pts.iter().copied(), style).point_size(3))?;
                if k == 0 {
                    series.label(c.name.clone()).legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color));
                }
            }
        }
        chart.configure_series_labels().position(SeriesLabelPosition::LowerRight).background_style(WHITE.mix(0.8)).border_style(BLACK).draw()?;
    }
    root.present().with_context(|| format!("cannot write {}", path.display()))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stat_is_the_mean_and_its_standard_error_across_seeds() {
        let s = Stat::of(&[0.5, 0.7]);
        assert!((s.mean - 0.6).abs() < 1e-12);
        // sd = 0.1414…, / √2 = 0.1
        assert!((s.se.unwrap() - 0.1).abs() < 1e-12);
        assert_eq!(Stat::of(&[0.3]).se, None);
    }

    /// Every shipped plan parses, and every row and seed gives a valid run config: a typo in a
    /// plan fails here, not hours into a background table.
    #[test]
    fn every_shipped_plan_resolves() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../configs/compare");
        let mut n = 0;
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.extension().is_some_and(|e| e == "toml") {
                let plan = Plan::from_file(&path).unwrap();
                for r in &plan.rows {
                    for &seed in &r.seeds {
                        let cfg = plan.run_config(r, seed, &["train.threads=1".into()]).unwrap();
                        assert_eq!((cfg.train.seed, cfg.train.eval_every), (seed, 0), "{}: {}", path.display(), r.name);
                        assert!(plan.points(cfg.train.steps).windows(2).all(|w| w[0] < w[1]));
                    }
                }
                n += 1;
            }
        }
        assert!(n >= 1, "no plans in {}", dir.display());
        // Every file is shipped, under its own name, with the file's text.
        assert_eq!(n, PLANS.len(), "configs/compare and PLANS differ");
        for (name, text) in PLANS {
            assert_eq!(std::fs::read_to_string(dir.join(format!("{name}.toml"))).unwrap(), *text, "{name}");
        }
    }

    #[test]
    fn a_task_names_its_plans_and_a_plan_resolves_by_name() {
        assert_eq!(task_plans("robomimic-can").unwrap(), ["robomimic-can-image", "robomimic-can-mh", "robomimic-can-ph"]);
        assert_eq!(task_plans("robomimic").unwrap().len(), 7);
        assert_eq!(task_plans("pusht-paper").unwrap(), ["pusht-paper"]);
        let err = task_plans("robomimic-ca").unwrap_err().to_string();
        assert!(err.contains("robomimic-ca") && err.contains("robomimic-can-mh"), "{err}");
        let (name, plan) = Plan::resolve(Path::new("robomimic-square-mh")).unwrap();
        assert_eq!((name.as_str(), plan.rows[0].name.as_str()), ("robomimic-square-mh", "dp-c"));
        assert!(Plan::resolve(Path::new("no-such-plan")).unwrap_err().to_string().contains("pusht-paper"));
    }

    #[test]
    fn plans_are_checked_before_anything_runs() {
        let parse = |t: &str| toml::from_str::<Plan>(t).map_err(|e| e.to_string()).and_then(|p: Plan| p.validate().map(|_| p).map_err(|e| e.to_string()));
        let ok = "title='t'\nsteps=100\nevaluations=10\nlast=5\n[[row]]\nname='dp'\npreset='pusht-dp-cpu'\nseeds=[42,43]\n";
        let plan = parse(ok).unwrap();
        assert_eq!(plan.points(100), vec![10, 20, 30, 40, 50, 60, 70, 80, 90, 100]);
        assert_eq!(plan.points(15000)[0], 1500);
        assert!(parse(&ok.replace("last=5", "last=11")).unwrap_err().contains("`last`"));
        assert!(parse(&ok.replace("name='dp'", "name='../x'")).unwrap_err().contains("names a folder"));
        assert!(parse(&ok.replace("[42,43]", "[42,42]")).unwrap_err().contains("seed repeats"));
        assert!(parse(&ok.replace("[42,43]", "[42,43,42]")).unwrap_err().contains("seed repeats"), "not only adjacent repeats");
        assert!(parse(&ok.replace("seeds=", "sedes=")).unwrap_err().contains("sedes"));
        let cfg = plan.run_config(&plan.rows[0], 43, &["train.threads=1".into()]).unwrap();
        assert_eq!((cfg.train.steps, cfg.train.seed, cfg.train.eval_every, cfg.train.threads), (100, 43, 0, 1));
        // The evaluations may start later in the run; the plan's overrides come before the row's.
        let late = parse(&ok.replace("last=5\n", "last=5\nfirst_evaluation=0.5\nset=['train.batch_size=7', 'eval.max_steps=9']\n").replace("seeds=[42,43]", "seeds=[42,43]\nset=['eval.max_steps=11']")).unwrap();
        assert_eq!(late.points(100), vec![50, 55, 61, 66, 72, 77, 83, 88, 94, 100]);
        let cfg = late.run_config(&late.rows[0], 42, &[]).unwrap();
        assert_eq!((cfg.train.batch_size, cfg.eval.max_steps), (7, 11));
        assert!(parse(&ok.replace("last=5", "last=5\nfirst_evaluation=1.5")).unwrap_err().contains("first_evaluation"));
    }
}
