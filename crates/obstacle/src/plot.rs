//! PNG plots of obstacle-task trajectories (rollouts coloured by success, demos by side).

use std::path::{Path, PathBuf};

use plotters::prelude::*;

use crate::{Demo, ObstacleConfig, Side, WORKSPACE_HALF_WIDTH};

const SUCCESS: RGBColor = RGBColor(20, 150, 40);
const FAILURE: RGBColor = RGBColor(210, 30, 30);
const LEFT: RGBColor = RGBColor(30, 90, 220);
const RIGHT: RGBColor = RGBColor(235, 130, 0);
const OTHER: RGBColor = RGBColor(120, 120, 120);

/// Errors from writing a plot.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    #[error("cannot create the directory for {path}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("cannot draw {path}: {message}")]
    Draw { path: PathBuf, message: String },
}

/// Writes a PNG of rollouts: obstacle (grey disc), goal (green disc), start box (blue), and each
/// trajectory in green (success) or red (failure). The title gets "k/n succeeded" appended.
/// Parent directories are created. If no system font is available the plot is drawn without
/// text rather than failing.
pub fn plot_rollouts(
    path: &Path,
    cfg: &ObstacleConfig,
    trajectories: &[(Vec<[f32; 2]>, bool)],
    title: &str,
) -> Result<(), PlotError> {
    let ok = trajectories.iter().filter(|(_, s)| *s).count();
    let title = format!("{title} | {ok}/{} succeeded", trajectories.len());
    let paths: Vec<_> = trajectories
        .iter()
        .map(|(t, s)| (t.as_slice(), if *s { SUCCESS } else { FAILURE }))
        .collect();
    render(path, cfg, &paths, &title)
}

/// Writes a PNG of demonstrations (their observed positions), blue for left and orange for right.
pub fn plot_demos(
    path: &Path,
    cfg: &ObstacleConfig,
    demos: &[Demo],
    title: &str,
) -> Result<(), PlotError> {
    let left = demos.iter().filter(|d| d.side == Side::Left).count();
    let right = demos.iter().filter(|d| d.side == Side::Right).count();
    let title = format!("{title} | {left} left (blue), {right} right (orange)");
    let colour = |s: Side| match s {
        Side::Left => LEFT,
        Side::Right => RIGHT,
        Side::None => OTHER,
    };
    let paths: Vec<_> = demos
        .iter()
        .map(|d| (d.obs.as_slice(), colour(d.side)))
        .collect();
    render(path, cfg, &paths, &title)
}

fn render(
    path: &Path,
    cfg: &ObstacleConfig,
    paths: &[(&[[f32; 2]], RGBColor)],
    title: &str,
) -> Result<(), PlotError> {
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|source| PlotError::Io {
            path: path.to_path_buf(),
            source,
        })?;
    }
    // Text needs a system font; fall back to a text-free plot rather than failing.
    draw(path, cfg, paths, title, true)
        .or_else(|first| {
            draw(path, cfg, paths, title, false).map_err(|second| format!("{first}; {second}"))
        })
        .map_err(|message| PlotError::Draw {
            path: path.to_path_buf(),
            message,
        })
}

fn draw(
    path: &Path,
    cfg: &ObstacleConfig,
    paths: &[(&[[f32; 2]], RGBColor)],
    title: &str,
    with_text: bool,
) -> Result<(), String> {
    let e = |e: &dyn std::fmt::Display| e.to_string();
    let root = BitMapBackend::new(path, (640, 680)).into_drawing_area();
    root.fill(&WHITE).map_err(|x| e(&x))?;
    let (top, body) = root.split_vertically(40);
    let w = WORKSPACE_HALF_WIDTH;
    let mut builder = ChartBuilder::on(&body);
    builder
        .margin(10)
        .x_label_area_size(30)
        .y_label_area_size(30);
    let mut chart = builder
        .build_cartesian_2d(-w..w, -w..w)
        .map_err(|x| e(&x))?;
    if with_text {
        top.draw_text(title, &("sans-serif", 17).into_text_style(&top), (12, 12))
            .map_err(|x| e(&x))?;
        chart
            .configure_mesh()
            .disable_mesh()
            .x_labels(5)
            .y_labels(5)
            .draw()
            .map_err(|x| e(&x))?;
    } else {
        chart
            .draw_series(std::iter::once(Rectangle::new([(-w, -w), (w, w)], BLACK)))
            .map_err(|x| e(&x))?;
    }
    let [sx, sy] = cfg.start_center;
    let j = cfg.start_jitter;
    let regions = [
        Polygon::new(
            disc(cfg.obstacle_center, cfg.obstacle_radius),
            RGBColor(110, 110, 110).filled(),
        ),
        Polygon::new(
            disc(cfg.goal_center, cfg.goal_radius),
            SUCCESS.mix(0.3).filled(),
        ),
        Polygon::new(
            vec![
                (sx - j, sy - j),
                (sx + j, sy - j),
                (sx + j, sy + j),
                (sx - j, sy + j),
            ],
            LEFT.mix(0.2).filled(),
        ),
    ];
    chart.draw_series(regions).map_err(|x| e(&x))?;
    for (traj, colour) in paths {
        let pts = traj.iter().map(|p| (p[0], p[1]));
        chart
            .draw_series(LineSeries::new(pts, colour.mix(0.75).stroke_width(2)))
            .map_err(|x| e(&x))?;
        if let Some(last) = traj.last() {
            chart
                .draw_series(std::iter::once(Circle::new(
                    (last[0], last[1]),
                    3,
                    colour.filled(),
                )))
                .map_err(|x| e(&x))?;
        }
    }
    root.present().map_err(|x| e(&x))
}

fn disc(c: [f32; 2], r: f32) -> Vec<(f32, f32)> {
    (0..72)
        .map(|i| {
            let a = i as f32 * std::f32::consts::TAU / 72.0;
            (c[0] + r * a.cos(), c[1] + r * a.sin())
        })
        .collect()
}
