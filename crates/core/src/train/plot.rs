//! PNG plots of training curves (plotters, bitmap backend).
use std::path::Path;

use anyhow::Context;
use plotters::coord::ranged1d::{AsRangedCoord, ValueFormatter};
use plotters::prelude::*;

use super::metrics::{EvalRecord, Record};

/// Train (and validation) loss against step: on a log scale when every loss is positive
/// (a negative log-likelihood, as LSTM-GMM's, can go below zero: then a linear scale).
pub fn loss_curve(path: &Path, records: &[Record], title: &str) -> anyhow::Result<()> {
    if records.is_empty() {
        return Ok(());
    }
    let max_step = records.iter().map(|r| r.step).max().unwrap_or(1).max(1) as f64;
    let train: Vec<(f64, f64)> = records.iter().map(|r| (r.step as f64, r.train_loss)).collect();
    let val: Vec<(f64, f64)> = records.iter().filter_map(|r| r.val_loss.map(|v| (r.step as f64, v))).collect();
    let series = [("train", train, BLUE), ("validation", val, RED)];
    let vals = || series.iter().flat_map(|s| s.1.iter().map(|p| p.1)).filter(|v| v.is_finite());
    let (lo, hi) = vals().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| (lo.min(v), hi.max(v)));
    if lo > 0.0 && hi > lo {
        line_chart(path, title, max_step, (lo * 0.8..hi * 1.25).log_scale(), "loss", &series)
    } else if lo.is_finite() && hi > lo {
        let pad = 0.05 * (hi - lo);
        line_chart(path, title, max_step, lo - pad..hi + pad, "loss", &series)
    } else {
        line_chart(path, title, max_step, (1e-3..1.0).log_scale(), "loss", &series)
    }
}

/// Closed-loop score and success rate of the in-loop evaluations against step.
pub fn score_curve(path: &Path, records: &[EvalRecord], title: &str) -> anyhow::Result<()> {
    if records.is_empty() {
        return Ok(());
    }
    let max_step = records.iter().map(|r| r.step).max().unwrap_or(1).max(1) as f64;
    let score: Vec<(f64, f64)> = records.iter().map(|r| (r.step as f64, r.mean_score)).collect();
    let success: Vec<(f64, f64)> = records.iter().map(|r| (r.step as f64, r.success_rate)).collect();
    let series = [("mean score", score, BLUE), ("success rate", success, RED)];
    line_chart(path, title, max_step, 0f64..1.05, "score", &series)
}

/// A line chart of labelled (step, value) series; empty series are left out.
fn line_chart<Y>(path: &Path, title: &str, max_step: f64, y: Y, y_desc: &str, series: &[(&str, Vec<(f64, f64)>, RGBColor)]) -> anyhow::Result<()>
where
    Y: AsRangedCoord<Value = f64>,
    Y::CoordDescType: ValueFormatter<f64>,
{
    let root = BitMapBackend::new(path, (900, 540)).into_drawing_area();
    root.fill(&WHITE)?;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 22))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(0f64..max_step, y)?;
    chart.configure_mesh().x_desc("step").y_desc(y_desc).draw()?;
    for (label, points, color) in series.iter().filter(|s| !s.1.is_empty()) {
        let color = *color;
        chart
            .draw_series(LineSeries::new(points.iter().copied(), &color).point_size(if points.len() < 40 { 3 } else { 0 }))?
            .label(*label)
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color));
    }
    chart.configure_series_labels().background_style(WHITE.mix(0.8)).border_style(BLACK).draw()?;
    root.present().with_context(|| format!("cannot write {}", path.display()))?;
    Ok(())
}
