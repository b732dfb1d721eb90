//! The Push-T comparison of the paper (Chi et al., RSS 2023, Table 1, state-based): train
//! several policies on the same data, evaluate each last (EMA) checkpoint with the same
//! protocol and seeds, and write the table, a bar chart and per-run curves.
//!
//! A run is evaluated once per listed inference setting that applies to its kind (e.g. DDPM-100,
//! DDIM-16 and DDIM-8 for a diffusion run, `cm-1` and `cm-3` for a consistency student; see
//! [`Sampling`]) from the same checkpoint. Every row also carries the batch-1 latency of one policy
//! call (one action chunk), the number a robot cares about.
//!
//! Runs are resumable: a run folder whose checkpoint reached its last step is not retrained.
use std::path::{Path, PathBuf};

use anyhow::Context;
use plotters::prelude::*;
use serde::{Deserialize, Serialize};

use crate::config::RunConfig;
use crate::atomic::write_json;
use crate::policy::Sampling;
use crate::train::{saved, TrainOptions};

/// One row of the table: one checkpoint evaluated with one inference setting.
#[derive(Serialize, Deserialize, Clone, Debug)]
pub struct Row {
    pub method: String,
    pub preset: String,
    pub params: i64,
    pub train_steps: usize,
    /// Training wall time, including in-loop evaluations.
    pub train_wall_s: f64,
    /// `ddpm-100`, `ddim-16`, `cm-1`, `heun`, …; `-` for a kind's only (configured) inference.
    pub inference: String,
    pub mean_score: f64,
    pub success_rate: f64,
    /// Median wall time of one batch-1 policy call (one chunk), milliseconds.
    pub latency_ms: f64,
    pub checkpoint: PathBuf,
    pub eval_json: PathBuf,
}

/// What to run.
pub struct ComparisonOptions {
    /// (preset name, config) per policy.
    pub runs: Vec<(String, RunConfig)>,
    /// Inference settings, each used by the runs whose kind it applies to (e.g. DDPM-100,
    /// DDIM-16 and DDIM-8 for diffusion runs).
    pub samplers: Vec<Sampling>,
    pub quiet: bool,
}

/// Trains (or resumes) and evaluates every run into `out_dir/<preset>/`, then writes
/// `out_dir/summary.{json,md}` and `out_dir/scores.png` (keeping the rows of other presets
/// already in `summary.json`).
pub fn run(opts: &ComparisonOptions, out_dir: &Path) -> anyhow::Result<Vec<Row>> {
    let mut rows = Vec::new();
    for (preset, cfg) in &opts.runs {
        let run_dir = out_dir.join(preset);
        if !opts.quiet {
            eprintln!("== {preset}: {} ==", cfg.policy.method_name());
        }
        let train_opts = TrainOptions { resume: true, quiet: opts.quiet, ..Default::default() };
        let outcome = super::prepare_and_train(cfg, &run_dir, &train_opts)?;
        let (mut policy, cfg, _) = saved::load_policy(&outcome.checkpoint, true)?;
        for setting in Sampling::for_kind(&opts.samplers, cfg.policy.kind) {
            let mut cfg = cfg.clone();
            cfg.apply_sampling(&mut policy, &setting)?;
            let (inference, eval_dir) = match setting {
                Sampling::Default => ("-".to_string(), run_dir.join("eval")),
                s => (s.name(), run_dir.join(format!("eval-{}", s.name()))),
            };
            let report = super::evaluate_checkpoint(&policy, &outcome.checkpoint, &eval_dir, &cfg, opts.quiet)?;
            let score = report.score();
            let latency_ms = chunk_latency_ms(&policy, cfg.eval.num_inference_steps, 21)?;
            if !opts.quiet {
                eprintln!("{preset} {inference}: {}; batch-1 chunk {latency_ms:.1} ms", report.summary());
            }
            rows.push(Row {
                method: cfg.policy.method_name().into(),
                preset: preset.clone(),
                params: outcome.num_params,
                train_steps: outcome.step,
                train_wall_s: outcome.wall_s,
                inference,
                mean_score: score.mean_score,
                success_rate: score.success_rate,
                latency_ms,
                checkpoint: outcome.checkpoint.clone(),
                eval_json: eval_dir.join("eval.json"),
            });
        }
    }
    let rows = merge_with_previous(&out_dir.join("summary.json"), rows, &opts.runs)?;
    write_json(&out_dir.join("summary.json"), &rows)?;
    std::fs::write(out_dir.join("summary.md"), table(&rows)).with_context(|| format!("cannot write {}", out_dir.display()))?;
    bar_chart(&out_dir.join("scores.png"), &rows)?;
    Ok(rows)
}

/// The rows of an earlier `summary.json` in the same folder for presets this invocation did not
/// run, followed by this invocation's rows: one policy of the table can be rerun alone, and
/// invocations over disjoint presets build one table.
fn merge_with_previous(path: &Path, rows: Vec<Row>, runs: &[(String, RunConfig)]) -> anyhow::Result<Vec<Row>> {
    let mut merged: Vec<Row> = match std::fs::read_to_string(path) {
        Ok(text) => serde_json::from_str(&text).with_context(|| format!("{} is not a comparison summary", path.display()))?,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Vec::new(),
        Err(e) => return Err(e).with_context(|| format!("cannot read {}", path.display())),
    };
    merged.retain(|r| !runs.iter().any(|(p, _)| *p == r.preset));
    merged.extend(rows);
    Ok(merged)
}

pub use crate::bench::policy::chunk_latency_ms;

/// The comparison as a Markdown table.
pub fn table(rows: &[Row]) -> String {
    let mut s = String::from(
        "| method | preset | params | train steps | train time | inference | mean score | success | chunk latency (b=1) |\n|---|---|---:|---:|---:|---|---:|---:|---:|\n",
    );
    for r in rows {
        s += &format!(
            "| {} | {} | {:.2}M | {} | {:.0} min | {} | {:.3} | {:.0}% | {:.1} ms |\n",
            r.method,
            r.preset,
            r.params as f64 / 1e6,
            r.train_steps,
            r.train_wall_s / 60.0,
            r.inference,
            r.mean_score,
            100.0 * r.success_rate,
            r.latency_ms
        );
    }
    s
}

/// A bar per row: mean score (blue) and success rate (red).
pub fn bar_chart(path: &Path, rows: &[Row]) -> anyhow::Result<()> {
    if rows.is_empty() {
        return Ok(());
    }
    let root = BitMapBackend::new(path, (200 + 140 * rows.len() as u32, 540)).into_drawing_area();
    root.fill(&WHITE)?;
    let n = rows.len() as f64;
    let mut chart = ChartBuilder::on(&root)
        .caption("Push-T (keypoints): mean score and success rate", ("sans-serif", 22))
        .margin(12)
        .x_label_area_size(70)
        .y_label_area_size(50)
        .build_cartesian_2d(0f64..n, 0f64..1.05)?;
    let labels: Vec<String> = rows.iter().map(|r| if r.inference == "-" { r.preset.clone() } else { format!("{} {}", r.preset, r.inference) }).collect();
    chart
        .configure_mesh()
        .disable_x_mesh()
        .x_labels(rows.len() * 2 + 1)
        .x_label_formatter(&|x| {
            let i = x.floor() as usize;
            if (x - i as f64 - 0.5).abs() < 1e-6 && i < labels.len() { labels[i].clone() } else { String::new() }
        })
        .y_desc("score")
        .draw()?;
    for (i, r) in rows.iter().enumerate() {
        let x = i as f64;
        chart.draw_series([Rectangle::new([(x + 0.1, 0.0), (x + 0.5, r.mean_score)], BLUE.filled())])?;
        chart.draw_series([Rectangle::new([(x + 0.5, 0.0), (x + 0.9, r.success_rate)], RED.filled())])?;
    }
    chart.draw_series([Rectangle::new([(0.0, 0.0), (0.0, 0.0)], BLUE.filled())])?.label("mean score").legend(|(x, y)| Rectangle::new([(x, y - 5), (x + 15, y + 5)], BLUE.filled()));
    chart.draw_series([Rectangle::new([(0.0, 0.0), (0.0, 0.0)], RED.filled())])?.label("success rate").legend(|(x, y)| Rectangle::new([(x, y - 5), (x + 15, y + 5)], RED.filled()));
    chart.configure_series_labels().position(SeriesLabelPosition::UpperRight).background_style(WHITE.mix(0.8)).border_style(BLACK).draw()?;
    root.present().with_context(|| format!("cannot write {}", path.display()))?;
    Ok(())
}
