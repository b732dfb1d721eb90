//! What DP3 sees on Push-T: one state's point clouds from several virtual cameras, drawn from
//! above (x right, y down as the env's render) and coloured by height, next to the outline of
//! the T and the agent. Points are in the world frame, so a moved camera changes which faces
//! are sampled and how densely, not where the points lie.
use std::path::Path;

use plotters::prelude::*;

use diffpolicy_pusht::geometry::{block_polygons, AGENT_RADIUS, WORKSPACE};
use diffpolicy_pusht::point_cloud::{point_cloud, PointCloudConfig, AGENT_HEIGHT};

/// Draws `state`'s point cloud under each (title, config) side by side into a PNG at `path`.
pub fn point_cloud_views(path: &Path, state: &[f64; 5], views: &[(String, PointCloudConfig)], seed: u64) -> anyhow::Result<()> {
    anyhow::ensure!(!views.is_empty(), "no camera to draw");
    let panel = 420u32;
    let root = BitMapBackend::new(path, (panel * views.len() as u32, panel + 30)).into_drawing_area();
    root.fill(&WHITE)?;
    let panels = root.split_evenly((1, views.len()));
    for ((title, cfg), area) in views.iter().zip(panels.iter()) {
        let points = point_cloud(state, cfg, seed)?;
        let c = cfg.channels();
        let mut chart = ChartBuilder::on(area)
            .caption(title, ("sans-serif", 16))
            .margin(8)
            .x_label_area_size(24)
            .y_label_area_size(34)
            .build_cartesian_2d(0f64..WORKSPACE, WORKSPACE..0f64)?;
        chart.configure_mesh().disable_mesh().draw()?;
        // The true outlines: the T's two boxes and the agent's circle.
        for poly in block_polygons([state[2], state[3], state[4]]) {
            let mut ring: Vec<(f64, f64)> = poly.iter().map(|p| (p[0], p[1])).collect();
            ring.push(ring[0]);
            chart.draw_series(LineSeries::new(ring, BLACK.mix(0.5)))?;
        }
        let circle: Vec<(f64, f64)> = (0..=48).map(|k| {
            let a = k as f64 / 48.0 * std::f64::consts::TAU;
            (state[0] + AGENT_RADIUS * a.cos(), state[1] + AGENT_RADIUS * a.sin())
        }).collect();
        chart.draw_series(LineSeries::new(circle, BLACK.mix(0.5)))?;
        // Points coloured by height: low = blue, high = red.
        chart.draw_series(points.chunks_exact(c).map(|p| {
            let h = (p[2] as f64 / AGENT_HEIGHT).clamp(0.0, 1.0);
            Circle::new((p[0] as f64, p[1] as f64), 2, HSLColor(0.66 * (1.0 - h), 0.9, 0.45).filled())
        }))?;
    }
    root.present()?;
    Ok(())
}
