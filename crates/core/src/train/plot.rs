//! PNG plots of training curves (plotters, bitmap backend).
use std::path::Path;

use anyhow::Context;
use plotters::prelude::*;

use super::metrics::Record;

/// Train (and validation) loss against step, on a log scale.
pub fn loss_curve(path: &Path, records: &[Record], title: &str) -> anyhow::Result<()> {
    if records.is_empty() {
        return Ok(());
    }
    let root = BitMapBackend::new(path, (900, 540)).into_drawing_area();
    root.fill(&WHITE)?;
    let max_step = records.iter().map(|r| r.step).max().unwrap_or(1).max(1) as f64;
    let vals = records.iter().flat_map(|r| std::iter::once(r.train_loss).chain(r.val_loss)).filter(|v| v.is_finite() && *v > 0.0);
    let (lo, hi) = vals.fold((f64::INFINITY, 0.0f64), |(lo, hi), v| (lo.min(v), hi.max(v)));
    let (lo, hi) = if lo.is_finite() && hi > lo { (lo * 0.8, hi * 1.25) } else { (1e-3, 1.0) };
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 22))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(0f64..max_step, (lo..hi).log_scale())?;
    chart.configure_mesh().x_desc("step").y_desc("loss").draw()?;
    chart
        .draw_series(LineSeries::new(records.iter().map(|r| (r.step as f64, r.train_loss)), &BLUE))?
        .label("train")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLUE));
    let val: Vec<(f64, f64)> = records.iter().filter_map(|r| r.val_loss.map(|v| (r.step as f64, v))).collect();
    if !val.is_empty() {
        chart
            .draw_series(LineSeries::new(val, &RED))?
            .label("validation")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], RED));
    }
    chart.configure_series_labels().background_style(WHITE.mix(0.8)).border_style(BLACK).draw()?;
    root.present().with_context(|| format!("cannot write {}", path.display()))?;
    Ok(())
}
