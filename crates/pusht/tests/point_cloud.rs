//! DP3-style point clouds of Push-T: surfaces, visibility, determinism, the depth camera and
//! the replay-buffer attachment.
mod common;

use diffpolicy_pusht::geometry::{AGENT_RADIUS, BAR, STEM};
use diffpolicy_pusht::point_cloud::scene::{AGENT_COLOR, BLOCK_COLOR};
use diffpolicy_pusht::point_cloud::{
    attach_point_clouds, cropped_points, depth_image, point_cloud, render_rgbd, DepthCamera, PointCloudConfig,
    AGENT_HEIGHT, BLOCK_HEIGHT, CROP_MIN_Z,
};
use diffpolicy_pusht::PushTError;
use diffpolicy_replay_buffer::{Column, Dtype, Field, ReplayBuffer, ReplayBufferWriter, WriterOptions};

/// Distance tolerance of the surface checks (the cloud is exact up to f32 rounding).
const TOL: f64 = 0.02;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Surf {
    BlockTop,
    /// A vertical side face of the T (on its outline).
    BlockSide,
    AgentTop,
    AgentSide,
}

fn boxes() -> [[f64; 4]; 2] {
    [BAR, STEM].map(|p| [p[0][0], p[1][0], p[0][1], p[2][1]])
}

/// Signed distance of a block-local point to an axis-aligned rectangle (outside positive).
fn sd_rect(l: [f64; 2], b: [f64; 4]) -> f64 {
    let dx = (b[0] - l[0]).max(l[0] - b[1]);
    let dy = (b[2] - l[1]).max(l[1] - b[3]);
    if dx > 0.0 || dy > 0.0 {
        (dx.max(0.0).powi(2) + dy.max(0.0).powi(2)).sqrt()
    } else {
        dx.max(dy)
    }
}

fn to_local(s: &[f64; 5], p: [f64; 2]) -> [f64; 2] {
    let (sn, c) = s[4].sin_cos();
    let (x, y) = (p[0] - s[2], p[1] - s[3]);
    [c * x + sn * y, -sn * x + c * y]
}

/// World outward normals (xy) of the T's side faces through the point `p` (on the outline):
/// every edge within `TOL` of a box whose boundary `p` is on, outside the other box.
fn side_normals(s: &[f64; 5], p: [f64; 3]) -> Vec<[f64; 2]> {
    let l = to_local(s, [p[0], p[1]]);
    let bs = boxes();
    let (sn, c) = s[4].sin_cos();
    let mut out = Vec::new();
    for (k, b) in bs.iter().enumerate() {
        if sd_rect(l, *b).abs() > TOL || sd_rect(l, bs[1 - k]) < -TOL {
            continue;
        }
        let d = [(l[0] - b[0]).abs(), (l[0] - b[1]).abs(), (l[1] - b[2]).abs(), (l[1] - b[3]).abs()];
        for (e, nl) in [[-1.0, 0.0], [1.0, 0.0], [0.0, -1.0], [0.0, 1.0]].iter().enumerate() {
            if d[e] <= TOL {
                out.push([c * nl[0] - sn * nl[1], sn * nl[0] + c * nl[1]]);
            }
        }
    }
    out
}

/// cos of the angle between the xy normal `n` and the direction from `p` to the eye.
fn facing(n: [f64; 2], p: [f64; 3], eye: [f64; 3]) -> f64 {
    let v = [eye[0] - p[0], eye[1] - p[1], eye[2] - p[2]];
    let nv = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    let nn = (n[0] * n[0] + n[1] * n[1]).sqrt();
    (n[0] * v[0] + n[1] * v[1]) / (nv * nn)
}

/// Which true surface of the scene `p` lies on (within `TOL`), if any.
fn classify(s: &[f64; 5], p: [f64; 3]) -> Option<Surf> {
    let l = to_local(s, [p[0], p[1]]);
    let [b0, b1] = boxes();
    let (d0, d1) = (sd_rect(l, b0), sd_rect(l, b1));
    let rho = ((p[0] - s[0]).powi(2) + (p[1] - s[1]).powi(2)).sqrt();
    if (p[2] - BLOCK_HEIGHT).abs() <= TOL && d0.min(d1) <= TOL {
        return Some(Surf::BlockTop);
    }
    let in_z = |h: f64| p[2] >= -TOL && p[2] <= h + TOL;
    if in_z(BLOCK_HEIGHT) && ((d0.abs() <= TOL && d1 >= -TOL) || (d1.abs() <= TOL && d0 >= -TOL)) {
        return Some(Surf::BlockSide);
    }
    if (p[2] - AGENT_HEIGHT).abs() <= TOL && rho <= AGENT_RADIUS + TOL {
        return Some(Surf::AgentTop);
    }
    if (rho - AGENT_RADIUS).abs() <= TOL && in_z(AGENT_HEIGHT) {
        return Some(Surf::AgentSide);
    }
    None
}

/// Strictly inside (by `m`) the block or the agent.
fn inside_solid(s: &[f64; 5], q: [f64; 3], m: f64) -> bool {
    let l = to_local(s, [q[0], q[1]]);
    let [b0, b1] = boxes();
    let in_block = q[2] > m && q[2] < BLOCK_HEIGHT - m && sd_rect(l, b0).min(sd_rect(l, b1)) < -m;
    let rho = ((q[0] - s[0]).powi(2) + (q[1] - s[1]).powi(2)).sqrt();
    let in_agent = q[2] > m && q[2] < AGENT_HEIGHT - m && rho < AGENT_RADIUS - m;
    in_block || in_agent
}

fn rows(pc: &[f32], ch: usize) -> Vec<[f64; 3]> {
    pc.chunks_exact(ch).map(|p| [p[0] as f64, p[1] as f64, p[2] as f64]).collect()
}

fn cam(yaw: f64, elevation: f64, distance: f64) -> DepthCamera {
    DepthCamera { yaw_deg: yaw, elevation_deg: elevation, distance, ..DepthCamera::default() }
}

fn camera_position(c: &DepthCamera) -> [f64; 3] {
    c.model().map(|m| m.position).unwrap_or([f64::NAN; 3])
}

/// States with various block angles, the agent touching, near and far from the block, and
/// near the workspace edges.
fn states() -> Vec<[f64; 5]> {
    vec![
        [100.0, 400.0, 256.0, 256.0, 0.0],
        [256.0, 380.0, 256.0, 256.0, 0.0],   // agent touching the stem's end
        [330.0, 240.0, 250.0, 230.0, 0.7],   // agent close to the bar
        [420.0, 90.0, 200.0, 300.0, 2.4],
        [60.0, 60.0, 300.0, 180.0, -1.2],
        [256.0, 256.0, 400.0, 420.0, 3.9],
        [30.0, 480.0, 480.0, 40.0, 5.5],     // block partly outside the workspace
        [256.0, 150.0, 256.0, 256.0, std::f64::consts::FRAC_PI_4],
    ]
}

fn cameras() -> Vec<DepthCamera> {
    vec![
        DepthCamera::default(),
        cam(135.0, 35.0, 650.0),
        cam(270.0, 90.0, 750.0),
        cam(45.0, 20.0, 800.0),
    ]
}

#[test]
fn every_point_lies_on_a_true_surface_and_sees_the_camera() {
    for c in cameras() {
        let eye = camera_position(&c);
        for color in [false, true] {
            let cfg = PointCloudConfig { num_points: 512, color, camera: c.clone() };
            for (k, s) in states().iter().enumerate() {
                let pc = point_cloud(s, &cfg, k as u64).unwrap_or_else(|e| panic!("{s:?} {c:?}: {e}"));
                assert_eq!(pc.len(), 512 * cfg.channels());
                // Every sampled point and also every cropped point (the full cloud).
                let full = cropped_points(s, &c, false).unwrap_or_else(|e| panic!("{e}"));
                for p in rows(&pc, cfg.channels()).into_iter().chain(rows(&full, 3)) {
                    assert!(p[2] > CROP_MIN_Z && (0.0..=512.0).contains(&p[0]) && (0.0..=512.0).contains(&p[1]));
                    let surf = classify(s, p);
                    assert!(surf.is_some(), "point {p:?} of state {s:?} (camera {c:?}) is on no surface");
                    // Visible side faces face the camera.
                    if surf == Some(Surf::BlockSide) {
                        let best = side_normals(s, p).into_iter().map(|n| facing(n, p, eye)).fold(f64::NEG_INFINITY, f64::max);
                        assert!(best > -1e-4, "back-facing block side point {p:?} ({best}), state {s:?}, camera {c:?}");
                    }
                    if surf == Some(Surf::AgentSide) {
                        let f = facing([p[0] - s[0], p[1] - s[1]], p, eye);
                        assert!(f > -1e-4, "back-facing agent side point {p:?} ({f})");
                    }
                }
            }
        }
    }
}

#[test]
fn colours_are_the_reference_colours_shaded() {
    let cfg = PointCloudConfig { color: true, ..PointCloudConfig::default() };
    let s = [120.0, 380.0, 256.0, 256.0, 0.5];
    let pc = point_cloud(&s, &cfg, 3).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(pc.len(), 512 * 6);
    for p in pc.chunks_exact(6) {
        let surf = classify(&s, [p[0] as f64, p[1] as f64, p[2] as f64]);
        let base = match surf {
            Some(Surf::BlockTop | Surf::BlockSide) => BLOCK_COLOR,
            Some(Surf::AgentTop | Surf::AgentSide) => AGENT_COLOR,
            None => panic!("{p:?}"),
        };
        let shade = p[3] / base[0];
        assert!((0.5 - 1e-6..=1.0 + 1e-6).contains(&shade), "{p:?}");
        for k in 0..3 {
            assert!((p[3 + k] - base[k] * shade).abs() < 1e-5, "{p:?}");
            assert!((0.0..=1.0).contains(&p[3 + k]));
        }
    }
}

fn count(s: &[f64; 5], pc: &[f32], ch: usize) -> (usize, usize) {
    let pts = rows(pc, ch);
    let block = pts.iter().filter(|p| matches!(classify(s, **p), Some(Surf::BlockTop | Surf::BlockSide))).count();
    let agent = pts.iter().filter(|p| matches!(classify(s, **p), Some(Surf::AgentTop | Surf::AgentSide))).count();
    (block, agent)
}

#[test]
fn block_and_agent_are_both_represented() {
    for c in cameras() {
        let cfg = PointCloudConfig { camera: c.clone(), ..PointCloudConfig::default() };
        for s in states() {
            if s == [30.0, 480.0, 480.0, 40.0, 5.5] {
                continue; // the block is mostly outside the workspace there
            }
            let pc = point_cloud(&s, &cfg, 0).unwrap_or_else(|e| panic!("{e}"));
            let (block, agent) = count(&s, &pc, 3);
            assert_eq!(block + agent, 512);
            assert!(block >= 100 && agent >= 20, "block {block}, agent {agent}, state {s:?}, camera {c:?}");
        }
    }
    // Typical states: frames of the shared dataset, when it is there.
    let root = common::dataset_path();
    let rb = ReplayBuffer::open(&root).unwrap_or_else(|e| panic!("the shared Push-T dataset is required: {}: {e}", root.display()));
    let state: Vec<f32> = rb.read("state").unwrap_or_else(|e| panic!("{e}"));
    let cfg = PointCloudConfig::default();
    let (mut lo, mut hi, mut sum, mut n) = (usize::MAX, 0, 0, 0);
    for row in state.chunks_exact(5).step_by(97) {
        let s: [f64; 5] = std::array::from_fn(|k| row[k] as f64);
        let full = cropped_points(&s, &cfg.camera, false).unwrap_or_else(|e| panic!("{e}")).len() / 3;
        (lo, hi, sum, n) = (lo.min(full), hi.max(full), sum + full, n + 1);
        let pc = point_cloud(&s, &cfg, 11).unwrap_or_else(|e| panic!("{e}"));
        let (block, agent) = count(&s, &pc, 3);
        assert_eq!(block + agent, 512, "{s:?}");
        assert!(block >= 100 && agent >= 20, "block {block}, agent {agent}, state {s:?}");
    }
    println!("POINT_CLOUD dataset frames {n}: cropped points min {lo} mean {} max {hi}", sum / n.max(1));
}

#[test]
fn deterministic_under_a_seed() {
    for color in [false, true] {
        let cfg = PointCloudConfig { color, ..PointCloudConfig::default() };
        let s = [100.0, 400.0, 256.0, 256.0, 0.3];
        let a = point_cloud(&s, &cfg, 42).unwrap_or_else(|e| panic!("{e}"));
        let b = point_cloud(&s, &cfg, 42).unwrap_or_else(|e| panic!("{e}"));
        let bytes = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
        assert_eq!(bytes(&a), bytes(&b));
        let c = point_cloud(&s, &cfg, 43).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(a.len(), c.len());
        assert_ne!(a[..6], c[..6], "different seeds should start FPS elsewhere");
        assert_ne!(bytes(&a), bytes(&c));
        // Both are 512 distinct points of the same cropped cloud.
        let full = cropped_points(&s, &cfg.camera, color).unwrap_or_else(|e| panic!("{e}"));
        let ch = cfg.channels();
        let set: std::collections::HashSet<Vec<u32>> =
            full.chunks_exact(ch).map(|p| p.iter().map(|x| x.to_bits()).collect()).collect();
        for pc in [&a, &c] {
            let mine: std::collections::HashSet<Vec<u32>> =
                pc.chunks_exact(ch).map(|p| p.iter().map(|x| x.to_bits()).collect()).collect();
            assert_eq!(mine.len(), 512);
            assert!(mine.is_subset(&set));
        }
    }
}

#[test]
fn fewer_points_than_requested_repeat_cyclically() {
    // A tiny image: far fewer object pixels than num_points.
    let camera = DepthCamera { width: 32, height: 24, ..DepthCamera::default() };
    let cfg = PointCloudConfig { num_points: 512, color: false, camera: camera.clone() };
    let s = [100.0, 400.0, 256.0, 256.0, 0.0];
    let n = cropped_points(&s, &camera, false).unwrap_or_else(|e| panic!("{e}")).len() / 3;
    assert!(n > 0 && n < 512, "{n}");
    let pc = point_cloud(&s, &cfg, 5).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(pc.len(), 512 * 3);
    for k in n..512 {
        assert_eq!(pc[3 * k..3 * k + 3], pc[3 * (k - n)..3 * (k - n) + 3]);
    }
    // Nothing in view: a named error, not a panic.
    let away = [-5000.0, -5000.0, -5000.0, -5000.0, 0.0];
    assert!(matches!(point_cloud(&away, &cfg, 0), Err(PushTError::EmptyPointCloud)));
    assert!(matches!(point_cloud(&[f64::NAN, 0.0, 0.0, 0.0, 0.0], &cfg, 0), Err(PushTError::NonFiniteState { .. })));
    let bad = PointCloudConfig { num_points: 0, ..PointCloudConfig::default() };
    assert!(matches!(point_cloud(&s, &bad, 0), Err(PushTError::InvalidPointCloudConfig { .. })));
    let bad = PointCloudConfig { camera: cam(0.0, -10.0, 700.0), ..PointCloudConfig::default() };
    assert!(matches!(point_cloud(&s, &bad, 0), Err(PushTError::InvalidPointCloudConfig { .. })));
    assert!(depth_image(&s, &bad.camera).is_empty());
    let huge = DepthCamera { width: 1 << 20, height: 1 << 20, ..DepthCamera::default() };
    assert!(depth_image(&s, &huge).is_empty() && huge.validate().is_err());
    let nan = depth_image(&[0.0, f64::NAN, 0.0, 0.0, 0.0], &camera);
    assert!(nan.len() == 32 * 24 && nan.iter().all(|z| z.is_infinite()));
}

#[test]
fn centre_ray_hits_the_target_on_an_empty_table() {
    let away = [-5000.0, -5000.0, -5000.0, -5000.0, 0.0];
    for (target, yaw, elevation, distance) in [
        ([256.0, 256.0, 0.0], 0.0, 60.0, 700.0),
        ([256.0, 256.0, 0.0], 90.0, 30.0, 500.0),
        ([100.0, 300.0, 0.0], 200.0, 75.0, 900.0),
        ([400.0, 120.0, 0.0], -33.0, 90.0, 650.0),
    ] {
        // Odd sizes: the centre pixel's centre is the principal point.
        let camera = DepthCamera { target, yaw_deg: yaw, elevation_deg: elevation, distance, width: 161, height: 121, ..DepthCamera::default() };
        let depth = depth_image(&away, &camera);
        assert_eq!(depth.len(), 161 * 121);
        let z = depth[60 * 161 + 80];
        assert!((z as f64 - distance).abs() < 1e-3, "{z} vs {distance}");
        let model = camera.model().unwrap_or_else(|e| panic!("{e}"));
        let p = model.back_project(60, 80, z as f64);
        for k in 0..3 {
            assert!((p[k] - target[k]).abs() < 1e-3, "{p:?} vs {target:?}");
        }
        // Every finite pixel is the table, inside the workspace.
        for (k, &z) in depth.iter().enumerate() {
            if z.is_finite() {
                let p = model.back_project(k / 161, k % 161, z as f64);
                assert!(p[2].abs() < 1e-3 && (-1e-3..=512.001).contains(&p[0]) && (-1e-3..=512.001).contains(&p[1]), "{p:?}");
            }
        }
        assert!(cropped_points(&away, &camera, false).unwrap_or_else(|e| panic!("{e}")).is_empty());
    }
    // Beyond the workspace there is nothing: a low, wide view sees past the table.
    let wide = DepthCamera { elevation_deg: 15.0, fov_deg: 90.0, ..DepthCamera::default() };
    assert!(depth_image(&away, &wide).iter().any(|z| z.is_infinite()));
    // With the block on the target, the centre ray meets the T's top face.
    let camera = DepthCamera { width: 161, height: 121, ..DepthCamera::default() };
    let s = [100.0, 450.0, 256.0, 226.0, 0.0]; // the bar's centre over the target
    let img = render_rgbd(&s, &camera, false).unwrap_or_else(|e| panic!("{e}"));
    let p = img.model.back_project(60, 80, img.depth[60 * 161 + 80] as f64);
    assert!((p[2] - BLOCK_HEIGHT).abs() < 1e-3, "{p:?}");
    // The ray through the target, cut at z = 30.
    let c = img.model.position;
    let t = (c[2] - 30.0) / c[2];
    for k in 0..2 {
        assert!((p[k] - (c[k] + t * (256.0 - c[k]))).abs() < 1e-3, "{p:?}");
    }
}

#[test]
fn low_camera_sees_no_far_side_faces() {
    // Block upright at (256, 200): the bar's top edge y = 200 faces −y, the camera (yaw 0) is on
    // the +y side, so that face is hidden; the stem's end y = 320 faces the camera.
    let s = [420.0, 450.0, 256.0, 200.0, 0.0];
    let on_face = |pc: &[f32], y: f64| {
        rows(pc, 3)
            .into_iter()
            .filter(|p| (p[1] - y).abs() < TOL && p[2] < BLOCK_HEIGHT - 0.1 && (p[0] - 256.0).abs() < 60.0)
            .count()
    };
    for elevation in [10.0, 20.0, 35.0] {
        let front = PointCloudConfig { camera: cam(0.0, elevation, 700.0), ..PointCloudConfig::default() };
        let full = cropped_points(&s, &front.camera, false).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(on_face(&full, 200.0), 0, "elevation {elevation}: far face visible");
        assert!(on_face(&full, 320.0) > 20, "elevation {elevation}: near face missing");
        assert!(on_face(&full, 230.0) > 10, "elevation {elevation}: bar underside missing");
        // Seen from the other side, the same face is there.
        let back = DepthCamera { yaw_deg: 180.0, ..front.camera.clone() };
        let full = cropped_points(&s, &back, false).unwrap_or_else(|e| panic!("{e}"));
        assert!(on_face(&full, 200.0) > 20, "elevation {elevation}: yaw 180 misses the face");
        assert_eq!(on_face(&full, 320.0), 0);
    }
}

#[test]
fn objects_occlude_each_other() {
    // The agent stands between a low camera and the block: no visible point's line of sight
    // passes through a solid, and the agent hides part of the block.
    let camera = cam(0.0, 12.0, 700.0);
    let eye = camera_position(&camera);
    let s_hidden = [256.0, 390.0, 256.0, 240.0, 0.0];
    let s_alone = [30.0, 480.0, 256.0, 240.0, 0.0];
    let full = cropped_points(&s_hidden, &camera, false).unwrap_or_else(|e| panic!("{e}"));
    for p in rows(&full, 3) {
        for k in 1..400 {
            let t = k as f64 / 400.0;
            let q = [eye[0] + t * (p[0] - eye[0]), eye[1] + t * (p[1] - eye[1]), eye[2] + t * (p[2] - eye[2])];
            if (t - 1.0).abs() * 700.0 > 0.5 {
                assert!(!inside_solid(&s_hidden, q, 0.05), "line of sight to {p:?} passes through a solid at {q:?}");
            }
        }
    }
    let block_pixels = |s: &[f64; 5]| {
        rows(&cropped_points(s, &camera, false).unwrap_or_else(|e| panic!("{e}")), 3)
            .into_iter()
            .filter(|p| matches!(classify(s, *p), Some(Surf::BlockTop | Surf::BlockSide)))
            .count()
    };
    let (hidden, alone) = (block_pixels(&s_hidden), block_pixels(&s_alone));
    assert!(hidden + 30 < alone, "agent hides nothing: {hidden} vs {alone}");
}

/// The largest `max(|u − c_x|/c_x, |v − c_y|/c_y)` of the workspace corners (at the table and at
/// the agent's height) in the image: ≤ 1 means the whole workspace is in view.
fn workspace_extent(camera: &DepthCamera) -> f64 {
    let m = camera.model().unwrap_or_else(|e| panic!("{e}"));
    let mut worst: f64 = 0.0;
    for corner in [[0.0, 0.0], [512.0, 0.0], [512.0, 512.0], [0.0, 512.0]] {
        for z in [0.0, AGENT_HEIGHT] {
            let (u, v, _) = m.project([corner[0], corner[1], z]).unwrap_or((f64::INFINITY, 0.0, 0.0));
            worst = worst.max((u - m.cx).abs() / m.cx).max((v - m.cy).abs() / m.cy);
        }
    }
    worst
}

#[test]
fn default_view_holds_the_workspace() {
    // Defaults, and yaws that are multiples of 90°: the whole workspace with a margin.
    for yaw in [0.0, 90.0, 180.0, 270.0, -90.0] {
        let e = workspace_extent(&cam(yaw, 60.0, 700.0));
        assert!(e < 0.8, "yaw {yaw}: {e}");
    }
    assert!(workspace_extent(&DepthCamera::default()) < 0.8);
    // At 45° the corners leave the default image; from 800 px they are in view at every yaw.
    assert!(workspace_extent(&cam(45.0, 60.0, 700.0)) > 1.0);
    for yaw in (0..360).step_by(5) {
        let e = workspace_extent(&cam(yaw as f64, 60.0, 800.0));
        assert!(e <= 1.0, "yaw {yaw}: {e}");
    }
}

#[test]
fn config_serde_defaults_and_unknown_fields() {
    let cfg: PointCloudConfig = serde_json::from_str("{}").unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(cfg, PointCloudConfig::default());
    assert_eq!((cfg.num_points, cfg.color, cfg.channels()), (512, false, 3));
    let cfg: PointCloudConfig =
        serde_json::from_str(r#"{"color": true, "camera": {"yaw_deg": 90}}"#).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!((cfg.channels(), cfg.camera.yaw_deg, cfg.camera.distance), (6, 90.0, 700.0));
    assert!(serde_json::from_str::<PointCloudConfig>(r#"{"num_point": 3}"#).is_err());
    assert!(serde_json::from_str::<DepthCamera>(r#"{"fov": 3}"#).is_err());
}

/// A small replay buffer with every dtype: two episodes of 3 and 4 steps.
fn small_buffer(path: &std::path::Path) -> Vec<[f32; 5]> {
    let episodes: [Vec<[f32; 5]>; 2] = [
        vec![[100.0, 400.0, 256.0, 256.0, 0.0], [110.0, 390.0, 256.0, 256.0, 0.1], [120.0, 380.0, 257.0, 255.0, 0.2]],
        vec![
            [400.0, 100.0, 200.0, 300.0, 2.0],
            [390.0, 110.0, 201.0, 301.0, 2.1],
            [380.0, 120.0, 202.0, 302.0, 2.2],
            [370.0, 130.0, 203.0, 303.0, 2.3],
        ],
    ];
    let mut w = ReplayBufferWriter::create(path, WriterOptions { chunk_len_hint: Some(7), ..WriterOptions::default() })
        .unwrap_or_else(|e| panic!("{e}"));
    let mut all = Vec::new();
    for (e, ep) in episodes.iter().enumerate() {
        let n = ep.len();
        let state: Vec<f32> = ep.iter().flatten().copied().collect();
        let img: Vec<u8> = (0..n * 4 * 4 * 3).map(|k| (k * 7 + e) as u8).collect();
        let action: Vec<f32> = ep.iter().flat_map(|s| [s[0] + 1.0, s[1] - 1.0]).collect();
        let n_contacts: Vec<f64> = (0..n).map(|k| k as f64 * 0.5).collect();
        let ids: Vec<i64> = (0..n).map(|k| (e * 100 + k) as i64).collect();
        w.append_episode(&[
            Field::new("img", &[4, 4, 3], Column::U8(&img)),
            Field::new("state", &[5], Column::F32(&state)),
            Field::new("action", &[2], Column::F32(&action)),
            Field::new("n_contacts", &[1], Column::F64(&n_contacts)),
            Field::new("frame_id", &[], Column::I64(&ids)),
        ])
        .unwrap_or_else(|e| panic!("{e}"));
        all.extend_from_slice(ep);
    }
    w.finish().unwrap_or_else(|e| panic!("{e}"));
    all
}

#[test]
fn attach_point_clouds_to_a_small_buffer() {
    let dir = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
    let input = dir.path().join("in.zarr");
    let output = dir.path().join("out.zarr");
    let states = small_buffer(&input);
    for color in [false, true] {
        let cfg = PointCloudConfig { num_points: 64, color, ..PointCloudConfig::default() };
        let _ = std::fs::remove_dir_all(&output);
        let mut calls = Vec::new();
        let summary = attach_point_clouds(&input, &output, &cfg, 1000, |d, t| calls.push((d, t)))
            .unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(calls, vec![(3, 7), (7, 7)]);
        assert_eq!((summary.n_episodes, summary.n_steps, summary.channels), (2, 7, cfg.channels()));
        assert!(summary.cropped_min > 64 && summary.cropped_max >= summary.cropped_min);

        let (a, b) = (ReplayBuffer::open(&input).unwrap_or_else(|e| panic!("{e}")), ReplayBuffer::open(&output).unwrap_or_else(|e| panic!("{e}")));
        assert_eq!(a.episode_ends(), b.episode_ends());
        let mut keys: Vec<&str> = a.data_keys();
        keys.push("data/point_cloud");
        keys.sort();
        assert_eq!(b.data_keys(), keys);
        for key in a.data_keys() {
            let (ia, ib) = (a.info(key).unwrap_or_else(|e| panic!("{e}")), b.info(key).unwrap_or_else(|e| panic!("{e}")));
            assert_eq!((&ia.shape, &ia.chunks, ia.dtype), (&ib.shape, &ib.chunks, ib.dtype), "{key}");
            match ia.dtype {
                Dtype::U8 => assert_eq!(a.read::<u8>(key).unwrap_or_else(|e| panic!("{key}: {e}")), b.read::<u8>(key).unwrap_or_else(|e| panic!("{key}: {e}"))),
                Dtype::I64 => assert_eq!(a.read::<i64>(key).unwrap_or_else(|e| panic!("{key}: {e}")), b.read::<i64>(key).unwrap_or_else(|e| panic!("{key}: {e}"))),
                Dtype::F32 => assert_eq!(a.read::<f32>(key).unwrap_or_else(|e| panic!("{key}: {e}")), b.read::<f32>(key).unwrap_or_else(|e| panic!("{key}: {e}"))),
                Dtype::F64 => assert_eq!(a.read::<f64>(key).unwrap_or_else(|e| panic!("{key}: {e}")), b.read::<f64>(key).unwrap_or_else(|e| panic!("{key}: {e}"))),
            }
        }
        let info = b.info("point_cloud").unwrap_or_else(|e| panic!("{e}"));
        assert_eq!((info.shape.clone(), info.dtype), (vec![7, 64, cfg.channels() as u64], Dtype::F32));
        let pcs: Vec<f32> = b.read("point_cloud").unwrap_or_else(|e| panic!("{e}"));
        let row = 64 * cfg.channels();
        for (i, s) in states.iter().enumerate() {
            let s64: [f64; 5] = std::array::from_fn(|k| s[k] as f64);
            let want = point_cloud(&s64, &cfg, 1000 + i as u64).unwrap_or_else(|e| panic!("{e}"));
            assert_eq!(pcs[i * row..(i + 1) * row], want[..], "row {i}");
        }
    }
    // An existing output is refused and left as it is.
    let before = std::fs::read(output.join("meta/episode_ends/.zarray")).unwrap_or_else(|e| panic!("{e}"));
    let err = attach_point_clouds(&input, &output, &PointCloudConfig::default(), 0, |_, _| {});
    assert!(matches!(err, Err(PushTError::OutputExists { .. })), "{err:?}");
    assert_eq!(std::fs::read(output.join("meta/episode_ends/.zarray")).unwrap_or_else(|e| panic!("{e}")), before);
    // Attaching twice: the output already has data/point_cloud.
    let again = dir.path().join("again.zarr");
    let err = attach_point_clouds(&output, &again, &PointCloudConfig::default(), 0, |_, _| {});
    assert!(matches!(err, Err(PushTError::KeyExists { .. })), "{err:?}");
    assert!(!again.exists());
    // A missing input names the file.
    let err = attach_point_clouds(&dir.path().join("nope.zarr"), &again, &PointCloudConfig::default(), 0, |_, _| {});
    assert!(err.as_ref().is_err_and(|e| e.to_string().contains("nope.zarr")), "{err:?}");
}

#[test]
#[ignore = "timing; run with --ignored --nocapture"]
fn bench_point_cloud() {
    let cfg = PointCloudConfig::default();
    let states: Vec<[f64; 5]> = (0..400)
        .map(|k| {
            let t = k as f64 * 0.37;
            [256.0 + 200.0 * t.sin(), 256.0 + 200.0 * (1.3 * t).cos(), 256.0 + 100.0 * (0.7 * t).cos(), 256.0 + 100.0 * (0.9 * t).sin(), t]
        })
        .collect();
    for color in [false, true] {
        let cfg = PointCloudConfig { color, ..cfg.clone() };
        let t0 = std::time::Instant::now();
        let mut total = 0usize;
        for (k, s) in states.iter().enumerate() {
            total += point_cloud(s, &cfg, k as u64).map(|v| v.len()).unwrap_or(0);
        }
        let ms = t0.elapsed().as_secs_f64() * 1e3 / states.len() as f64;
        let t0 = std::time::Instant::now();
        for s in &states {
            total += depth_image(s, &cfg.camera).len();
        }
        let ms_depth = t0.elapsed().as_secs_f64() * 1e3 / states.len() as f64;
        let t0 = std::time::Instant::now();
        for s in &states {
            total += cropped_points(s, &cfg.camera, color).map(|v| v.len()).unwrap_or(0);
        }
        let ms_crop = t0.elapsed().as_secs_f64() * 1e3 / states.len() as f64;
        let counts: Vec<usize> = states.iter().map(|s| cropped_points(s, &cfg.camera, false).unwrap_or_else(|e| panic!("{e}")).len() / 3).collect();
        let mean = counts.iter().sum::<usize>() / counts.len();
        println!(
            "POINT_CLOUD color={color}: {ms:.3} ms per point_cloud, {ms_depth:.3} ms per depth_image, {ms_crop:.3} ms per cropped_points, cropped min {} mean {mean} max {} ({total})",
            counts.iter().min().unwrap_or(&0),
            counts.iter().max().unwrap_or(&0)
        );
    }
    let (mut nb, mut na) = (Vec::new(), Vec::new());
    for s in &states {
        let full = cropped_points(s, &cfg.camera, false).unwrap_or_else(|e| panic!("{e}"));
        let (block, agent) = count(s, &full, 3);
        nb.push(block);
        na.push(agent);
    }
    let stats = |v: &[usize]| (v.iter().min().copied().unwrap_or(0), v.iter().sum::<usize>() / v.len().max(1), v.iter().max().copied().unwrap_or(0));
    println!("POINT_CLOUD cropped block pixels (min, mean, max) {:?}, agent pixels {:?}", stats(&nb), stats(&na));
    // The T top face alone, for the module docs.
    let s = [60.0, 450.0, 256.0, 256.0, 0.0];
    let top = rows(&cropped_points(&s, &cfg.camera, false).unwrap_or_else(|e| panic!("{e}")), 3)
        .into_iter()
        .filter(|p| classify(&s, *p) == Some(Surf::BlockTop))
        .count();
    println!("POINT_CLOUD T top face pixels at the centre: {top}");
}

#[test]
fn attach_to_a_slice_of_the_shared_dataset() {
    let root = common::dataset_path();
    let src = ReplayBuffer::open(&root).unwrap_or_else(|e| panic!("the shared Push-T dataset is required: {}: {e}", root.display()));
    // The first two episodes, every array, into a small buffer.
    let dir = tempfile::tempdir().unwrap_or_else(|e| panic!("{e}"));
    let input = dir.path().join("slice.zarr");
    let mut w = ReplayBufferWriter::create(&input, WriterOptions::default()).unwrap_or_else(|e| panic!("{e}"));
    let keys: Vec<String> = src.data_keys().iter().map(|k| k.trim_start_matches("data/").to_string()).collect();
    for e in 0..2 {
        let infos: Vec<_> = keys.iter().map(|k| src.info(k).cloned().unwrap_or_else(|e| panic!("{e}"))).collect();
        let shapes: Vec<Vec<u64>> = infos.iter().map(|i| i.shape[1..].to_vec()).collect();
        let (mut u8s, mut f32s) = (Vec::new(), Vec::new());
        for (k, i) in keys.iter().zip(&infos) {
            match i.dtype {
                Dtype::U8 => u8s.push(src.read_episode::<u8>(k, e).unwrap_or_else(|e| panic!("{e}"))),
                Dtype::F32 => f32s.push(src.read_episode::<f32>(k, e).unwrap_or_else(|e| panic!("{e}"))),
                d => panic!("unexpected dtype {d} of {k}"),
            }
        }
        let (mut iu, mut if32) = (0, 0);
        let mut fields = Vec::new();
        for ((k, i), shape) in keys.iter().zip(&infos).zip(&shapes) {
            let col = if i.dtype == Dtype::U8 {
                iu += 1;
                Column::U8(&u8s[iu - 1])
            } else {
                if32 += 1;
                Column::F32(&f32s[if32 - 1])
            };
            fields.push(Field::new(k, shape, col));
        }
        w.append_episode(&fields).unwrap_or_else(|e| panic!("{e}"));
    }
    w.finish().unwrap_or_else(|e| panic!("{e}"));

    let output = dir.path().join("slice_pc.zarr");
    let cfg = PointCloudConfig::default();
    let summary = attach_point_clouds(&input, &output, &cfg, 7, |_, _| {}).unwrap_or_else(|e| panic!("{e}"));
    println!("POINT_CLOUD attach slice: {summary:?}");
    let (a, b) = (ReplayBuffer::open(&input).unwrap_or_else(|e| panic!("{e}")), ReplayBuffer::open(&output).unwrap_or_else(|e| panic!("{e}")));
    assert_eq!(summary.n_steps, a.n_steps());
    let read_u8 = |rb: &ReplayBuffer, k: &str| rb.read::<u8>(k).unwrap_or_else(|e| panic!("{k}: {e}"));
    assert_eq!(read_u8(&a, "img"), read_u8(&b, "img"));
    for k in ["state", "action", "keypoint", "n_contacts"] {
        let read = |rb: &ReplayBuffer| rb.read::<f32>(k).unwrap_or_else(|e| panic!("{k}: {e}"));
        assert_eq!(read(&a), read(&b), "{k}");
    }
    let info = b.info("point_cloud").unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(info.shape, vec![a.n_steps() as u64, 512, 3]);
    let state: Vec<f32> = a.read("state").unwrap_or_else(|e| panic!("{e}"));
    let pcs: Vec<f32> = b.read("point_cloud").unwrap_or_else(|e| panic!("{e}"));
    for i in [0, a.n_steps() / 2, a.n_steps() - 1] {
        let s: [f64; 5] = std::array::from_fn(|k| state[5 * i + k] as f64);
        let want = point_cloud(&s, &cfg, 7 + i as u64).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(pcs[i * 1536..(i + 1) * 1536], want[..], "row {i}");
        let (block, agent) = count(&s, &want, 3);
        assert!(block >= 100 && agent >= 20 && block + agent == 512, "row {i}: {block} {agent}");
    }
}
