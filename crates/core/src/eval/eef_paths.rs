//! End-effector paths: where each gripper went, seen from above and from the side.
//!
//! On multimodal demonstrations (the `mh`-style robomimic data: several carrying routes, wrist
//! yaws and heights per task), a policy fitted by regression (BC-MSE) predicts the conditional
//! *mean* of the demonstrated actions. Where the demonstrations split into routes, the mean of
//! two routes lies between them, where no demonstration went: the gripper drifts to the middle,
//! hesitates between modes, or misses the object. Diffusion Policy samples one mode per chunk
//! and commits to it (Chi et al., RSS 2023, Sec. 4.1, "multi-modal action distributions").
//! This picture shows the difference on the robomimic tasks: every demonstration's path in
//! grey, and each method's rollouts from the same test seeds on top (green: the episode
//! succeeded, red: it failed), one row per method; the left panel looks down on the table, the
//! right one from the side.
//!
//! The paths are the simulator's `robot{r}_eef_pos` observations (world frame, metres) at every
//! control step, from the reset to the episode's end, written by the robomimic evaluation beside
//! its `eval.json` as [`FILE`]; the demonstrations' are the `obs/robot{r}_eef_pos` datasets of
//! the robomimic hdf5 file the policy was trained on, in the same frame.
use std::path::Path;

use anyhow::Context;
use plotters::prelude::*;
use serde::{Deserialize, Serialize};

use diffpolicy_robomimic::{DemoRead, RobomimicFile};

/// The file an evaluation writes beside its `eval.json`.
pub const FILE: &str = "eef_paths.json";

/// One gripper's positions, one per control step.
pub type Path3 = Vec<[f32; 3]>;

/// Every episode's end-effector paths of one evaluation.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct EefPaths {
    /// `lift`, `can`, `square` or `transport`.
    pub task: String,
    pub episodes: Vec<EpisodePath>,
}

/// One episode: a path per arm, from the reset's position to the last step's.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
pub struct EpisodePath {
    pub seed: u64,
    pub success: bool,
    pub arms: Vec<Path3>,
}

/// The observation key of arm `r`'s end-effector position.
pub fn key(arm: usize) -> String {
    format!("robot{arm}_eef_pos")
}

impl EefPaths {
    /// Reads `dir/eef_paths.json` (or the file itself, if `path` is one).
    pub fn read(path: &Path) -> anyhow::Result<Self> {
        let file = if path.is_dir() { path.join(FILE) } else { path.to_path_buf() };
        crate::atomic::read_json(&file, "an evaluation's end-effector paths")
    }
}

/// The first `max` demonstrations' end-effector paths of a robomimic file (every arm: the keys
/// `robot0_eef_pos`, `robot1_eef_pos`, … that the file has).
pub fn demo_paths(path: &Path, max: usize) -> anyhow::Result<Vec<Vec<Path3>>> {
    let file = RobomimicFile::open(path)?;
    let info = file.info()?;
    let has = |r: usize| info.keys.iter().any(|k| k.key == format!("obs/{}", key(r)) && k.demos == info.demos.len());
    let arms = (0..).take_while(|&r| has(r)).count();
    anyhow::ensure!(arms > 0, "{}: not every demonstration has `obs/robot0_eef_pos`", path.display());
    let read = DemoRead { obs_keys: Some((0..arms).map(key).collect()), next_obs: false, states: false };
    let mut out = Vec::new();
    for demo in file.demos().iter().take(max) {
        let d = file.read_demo_with(demo, &read)?;
        let mut per_arm = Vec::with_capacity(arms);
        for r in 0..arms {
            let a = &d.obs[&key(r)];
            anyhow::ensure!(a.shape().get(1) == Some(&3), "{}: {demo}/obs/{} has shape {:?}, not (T, 3)", path.display(), key(r), a.shape());
            per_arm.push(a.to_f64_vec().chunks_exact(3).map(|p| [p[0] as f32, p[1] as f32, p[2] as f32]).collect());
        }
        out.push(per_arm);
    }
    Ok(out)
}

/// The two views' axes from the demonstrations' extent: the horizontal axis is whichever of x
/// and y the grippers travel further along (Can carries along y, from one bin to the other), the
/// top view plots it against the other one, the side view against z. Returns
/// `(horizontal, depth)` as indices into a position.
pub fn view_axes(demos: &[Vec<Path3>]) -> (usize, usize) {
    let range = |axis: usize| {
        let v = demos.iter().flatten().flatten().map(|p| p[axis]);
        let (lo, hi) = v.fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), x| (lo.min(x), hi.max(x)));
        hi - lo
    };
    if range(1) >= range(0) {
        (1, 0)
    } else {
        (0, 1)
    }
}

/// Bounds of `axis` over every point drawn, with a 5 % margin.
fn bounds<'a>(points: impl Iterator<Item = &'a [f32; 3]>, axis: usize) -> std::ops::Range<f64> {
    let (lo, hi) = points.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| (lo.min(p[axis] as f64), hi.max(p[axis] as f64)));
    if !lo.is_finite() {
        return 0.0..1.0;
    }
    let pad = ((hi - lo) * 0.05).max(0.01);
    lo - pad..hi + pad
}

/// Draws the demonstrations under each `(label, evaluation)` row's first `episodes` rollouts
/// into a PNG at `out`: a row per method, a top view and a side view per row.
pub fn plot(out: &Path, title: &str, demos: &[Vec<Path3>], rows: &[(String, EefPaths)], episodes: usize) -> anyhow::Result<()> {
    anyhow::ensure!(!rows.is_empty(), "no evaluation to draw");
    anyhow::ensure!(!demos.is_empty(), "no demonstration to draw");
    let (h, depth) = view_axes(demos);
    let names = ["x", "y", "z"];
    let rollouts = rows.iter().flat_map(|(_, r)| r.episodes.iter().take(episodes)).flat_map(|e| e.arms.iter()).flatten();
    let all: Vec<&[f32; 3]> = demos.iter().flatten().flatten().chain(rollouts).collect();
    let hb = bounds(all.iter().copied(), h);
    let views = [(depth, "top view"), (2, "side view")];
    let (pw, ph) = (480u32, 300u32);
    let root = BitMapBackend::new(out, (pw * 2, ph * rows.len() as u32 + 40)).into_drawing_area();
    root.fill(&WHITE)?;
    let (head, body) = root.split_vertically(40);
    head.titled(title, ("sans-serif", 20))?;
    let panels = body.split_evenly((rows.len(), 2));
    for (i, (label, paths)) in rows.iter().enumerate() {
        let shown = &paths.episodes[..episodes.min(paths.episodes.len())];
        let ok = shown.iter().filter(|e| e.success).count();
        for (j, &(v, view)) in views.iter().enumerate() {
            let vb = bounds(all.iter().copied(), v);
            let caption = format!("{label}: {view} ({ok}/{} of these seeds succeed)", shown.len());
            let mut chart = ChartBuilder::on(&panels[i * 2 + j])
                .caption(caption, ("sans-serif", 14))
                .margin(6)
                .x_label_area_size(28)
                .y_label_area_size(44)
                .build_cartesian_2d(hb.clone(), vb)?;
            chart.configure_mesh().disable_mesh().x_desc(format!("{} (m)", names[h])).y_desc(format!("{} (m)", names[v])).label_style(("sans-serif", 11)).draw()?;
            for arm in demos.iter().flatten() {
                chart.draw_series(LineSeries::new(arm.iter().map(|p| (p[h] as f64, p[v] as f64)), RGBColor(150, 150, 150).mix(0.35)))?;
            }
            for e in shown {
                let colour = if e.success { RGBColor(0, 150, 60) } else { RGBColor(210, 30, 30) };
                for arm in &e.arms {
                    chart.draw_series(LineSeries::new(arm.iter().map(|p| (p[h] as f64, p[v] as f64)), colour.mix(0.8).stroke_width(2)))?;
                    if let Some(p) = arm.last() {
                        chart.draw_series(std::iter::once(Circle::new((p[h] as f64, p[v] as f64), 3, colour.filled())))?;
                    }
                }
            }
        }
    }
    root.present().with_context(|| format!("cannot write {}", out.display()))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn line(from: [f32; 3], to: [f32; 3], n: usize) -> Path3 {
        (0..n).map(|k| {
            let t = k as f32 / (n - 1) as f32;
            [from[0] + t * (to[0] - from[0]), from[1] + t * (to[1] - from[1]), from[2] + t * (to[2] - from[2])]
        }).collect()
    }

    #[test]
    fn the_horizontal_axis_is_the_one_the_grippers_travel_along() {
        let along_y = vec![vec![line([0.1, -0.25, 1.0], [0.12, 0.28, 1.1], 20)]];
        assert_eq!(view_axes(&along_y), (1, 0));
        let along_x = vec![vec![line([-0.3, 0.0, 1.0], [0.2, 0.05, 0.9], 20)]];
        assert_eq!(view_axes(&along_x), (0, 1));
    }

    #[test]
    fn the_picture_has_a_row_per_method_and_refuses_nothing_to_draw() {
        let dir = tempfile::tempdir().unwrap();
        let demos = vec![vec![line([0.1, -0.25, 1.0], [0.1, 0.28, 1.0], 30)], vec![line([0.1, -0.25, 1.0], [0.0, 0.28, 1.2], 30)]];
        let eval = |success| EefPaths { task: "can".into(), episodes: vec![EpisodePath { seed: 100000, success, arms: vec![line([0.1, -0.25, 1.0], [0.05, 0.0, 1.1], 12)] }] };
        let rows = vec![("dp-c".to_string(), eval(true)), ("bc-mse".to_string(), eval(false))];
        let out = dir.path().join("paths.png");
        plot(&out, "Can", &demos, &rows, 10).unwrap();
        let img = image::open(&out).unwrap();
        assert_eq!((img.width(), img.height()), (960, 2 * 300 + 40));
        assert!(plot(&out, "Can", &demos, &[], 10).is_err());
        assert!(plot(&out, "Can", &[], &rows, 10).is_err());
    }

    #[test]
    fn the_paths_file_round_trips() {
        let dir = tempfile::tempdir().unwrap();
        let p = EefPaths { task: "transport".into(), episodes: vec![EpisodePath { seed: 7, success: false, arms: vec![vec![[0.0, 1.0, 2.0]], vec![[3.0, 4.0, 5.0]]] }] };
        crate::atomic::write_json(&dir.path().join(FILE), &p).unwrap();
        assert_eq!(EefPaths::read(dir.path()).unwrap(), p);
        assert!(EefPaths::read(&dir.path().join("missing")).unwrap_err().to_string().contains("missing"));
    }
}
