//! Point-cloud observations of Push-T, as in DP3 ("3D Diffusion Policy", Ze et al., RSS 2024):
//! a virtual depth camera, back-projection to world xyz, a workspace crop and farthest-point
//! sampling.
//!
//! **Scene** ([`scene`]). Push-T read as extruded 3-D geometry in the world frame of the env's
//! pixels (`x` right, `y` down as pymunk/pygame, `z` up out of the table): the table plane
//! `z = 0` over the workspace `[0, 512]²`; the T block's two boxes ([`crate::geometry::BAR`],
//! [`crate::geometry::STEM`], posed by `(block_x, block_y, block_angle)`) extruded over
//! `z ∈ [0, BLOCK_HEIGHT = 30]`; the agent a vertical cylinder of radius
//! [`crate::geometry::AGENT_RADIUS`] (15) over `z ∈ [0, AGENT_HEIGHT = 40]`.
//!
//! **Camera** ([`camera::DepthCamera`]). A pinhole at `c = target + distance·(cos e·h, sin e)`
//! looking at `target`, `h = (−sin ψ, cos ψ)`: yaw `ψ = 0` puts the camera on the `+y` side
//! (below the top-down render's bottom edge) looking towards `−y`, image right = `+x`. Defaults:
//! target `[256, 256, 0]`, distance 700, elevation 60°, yaw 0°, vertical fov 55°, 320×240.
//! The default view holds the whole workspace (with a margin) at yaws that are multiples of 90°;
//! at other yaws its corners can leave the image (from `distance ≥ 800` the whole workspace is
//! in view at every yaw).
//!
//! **Pipeline**, per frame (as a real RGB-D camera pipeline, not by returning hit points):
//!
//! 1. depth image: for each pixel centre `(u, v) = (j+½, i+½)` the ray
//!    `c + Z·R·K⁻¹(u, v, 1)ᵀ` is cast analytically against table, boxes and cylinder; the pixel
//!    keeps the nearest hit's optical-axis depth `Z` ([`f32::INFINITY`] where nothing is hit:
//!    outside the workspace's table), stored as `f32` ([`depth_image`], [`render_rgbd`]);
//! 2. back-projection of every finite pixel: `X = R·(Z·(u−c_x)/f_x, Z·(v−c_y)/f_y, Z) + c`;
//! 3. crop (DP3's `use_point_crop`): keep `0 ≤ x ≤ 512`, `0 ≤ y ≤ 512`, `z > CROP_MIN_Z = 0.5`,
//!    which removes the table ([`cropped_points`]);
//! 4. farthest-point sampling to `num_points` (default 512), first pick drawn with
//!    `ChaCha8Rng::seed_from_u64(seed)`, squared Euclidean distance on xyz, output in pick order,
//!    repeated cyclically when fewer points survive ([`fps`]).
//!
//! **Colour** (`color: true`: XYZRGB, 6 values per point). RGB in `[0, 1]`: block LightSlateGray
//! (119, 136, 153)/255, agent RoyalBlue (65, 105, 225)/255 (the reference renderer's colours),
//! times the Lambert-like term `0.5 + 0.5·|n·l|` with `l ∝` [`scene::LIGHT_DIR`] `= (0.25, 0.5, 1)`
//! (`n` the outward normal of the hit face), so top faces and the differently oriented sides
//! get distinct shades.
//!
//! **Sizes and cost** (default camera). Pixels surviving the crop: 876–1,318, mean 1,060, over
//! every 97th frame of `pusht_expert_v0.zarr` (185 frames); over 400 varied states the block
//! gives 680–1,100 of them and the agent 80–190 (mean 145); the top face of an upright T at the
//! workspace centre alone is 688 pixels. `point_cloud` takes 0.8–1.1 ms per call (xyz or xyzrgb
//! alike), of which the depth image ≈ 0.4 ms, back-projection + crop ≈ 0.15 ms and the FPS
//! ≈ 0.3 ms, in release on one core of a 2-core machine whose other core was busy:
//! `cargo test --release -p diffpolicy-pusht --test point_cloud -- --ignored --nocapture
//! bench_point_cloud`. 25,000 dataset frames thus take ≈ 20–25 s.
//!
//! [`attach::attach_point_clouds`] adds `data/point_cloud` (`(N, num_points, 3 or 6)` float32,
//! DP3's layout) to a copy of a diffusion_policy zarr replay buffer.
pub mod attach;
pub mod camera;
pub mod fps;
pub mod scene;

use serde::{Deserialize, Serialize};

pub use attach::{attach_point_clouds, AttachSummary};
pub use camera::{CameraModel, DepthCamera};
pub use fps::farthest_point_sample;
pub use scene::{AGENT_HEIGHT, BLOCK_HEIGHT};

use crate::error::PushTError;
use crate::geometry::WORKSPACE;

/// Points at or below this height are the table and are cropped away.
pub const CROP_MIN_Z: f64 = 0.5;

/// What [`point_cloud`] produces.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PointCloudConfig {
    /// Points per cloud after farthest-point sampling (default 512, DP3's Push-T-sized setting).
    pub num_points: usize,
    /// XYZRGB (6 channels, RGB in `[0, 1]`) instead of XYZ (default false).
    pub color: bool,
    /// The virtual depth camera.
    pub camera: DepthCamera,
}

impl Default for PointCloudConfig {
    fn default() -> Self {
        PointCloudConfig { num_points: 512, color: false, camera: DepthCamera::default() }
    }
}

impl PointCloudConfig {
    /// Values per point: 3 (xyz) or 6 (xyz rgb).
    pub fn channels(&self) -> usize {
        if self.color {
            6
        } else {
            3
        }
    }

    /// Checks the camera and `num_points > 0`.
    pub fn validate(&self) -> Result<(), PushTError> {
        if self.num_points == 0 {
            return Err(PushTError::InvalidPointCloudConfig { message: "num_points must be positive".into() });
        }
        self.camera.validate()
    }
}

/// A rendered RGB-D frame and the camera that took it.
#[derive(Clone, Debug)]
pub struct RgbdImage {
    /// The pinhole model of the camera.
    pub model: CameraModel,
    /// Optical-axis depth, row-major `height × width`, [`f32::INFINITY`] where nothing was hit.
    pub depth: Vec<f32>,
    /// Shaded RGB in `[0, 1]`, row-major `height × width × 3` (white table, 0 where nothing was
    /// hit); `None` when rendered without colour.
    pub rgb: Option<Vec<f32>>,
}

impl RgbdImage {
    /// Back-projects every finite depth pixel and keeps those inside the workspace crop
    /// (`0 ≤ x, y ≤ 512`, `z > CROP_MIN_Z`): flat `(n, 3)` xyz, or `(n, 6)` xyz rgb when the
    /// image has colour. Points are in pixel (row-major) order.
    pub fn to_points(&self) -> Vec<f32> {
        let w = self.model.width;
        let mut out = Vec::new();
        for (k, &z) in self.depth.iter().enumerate() {
            if !z.is_finite() {
                continue;
            }
            let p = self.model.back_project(k / w, k % w, z as f64);
            if !((0.0..=WORKSPACE).contains(&p[0]) && (0.0..=WORKSPACE).contains(&p[1]) && p[2] > CROP_MIN_Z) {
                continue;
            }
            out.extend(p.map(|v| v as f32));
            if let Some(rgb) = &self.rgb {
                out.extend_from_slice(&rgb[3 * k..3 * k + 3]);
            }
        }
        out
    }
}

fn check_state(state: &[f64; 5]) -> Result<(), PushTError> {
    if state.iter().all(|v| v.is_finite()) {
        Ok(())
    } else {
        Err(PushTError::NonFiniteState { state: *state })
    }
}

/// Renders the RGB-D frame of raw state `[agent_x, agent_y, block_x, block_y, block_angle]`
/// (colour only when `color`).
pub fn render_rgbd(state: &[f64; 5], camera: &DepthCamera, color: bool) -> Result<RgbdImage, PushTError> {
    check_state(state)?;
    let model = camera.model()?;
    let frame = scene::render(state, &model, color);
    Ok(RgbdImage { model, depth: frame.depth, rgb: frame.rgb })
}

/// Depth image (row-major, `height × width`, optical-axis depth, [`f32::INFINITY`] where no
/// hit) of the raw state. A camera that fails [`DepthCamera::validate`] gives an empty vector;
/// a non-finite state an image without any hit.
pub fn depth_image(state: &[f64; 5], camera: &DepthCamera) -> Vec<f32> {
    let Ok(model) = camera.model() else {
        return Vec::new();
    };
    if check_state(state).is_err() {
        return vec![f32::INFINITY; model.width * model.height];
    }
    scene::render(state, &model, false).depth
}

/// The whole cropped cloud of the raw state before sampling: flat `(n, 3)` or `(n, 6)` (with
/// `color`), in pixel order.
pub fn cropped_points(state: &[f64; 5], camera: &DepthCamera, color: bool) -> Result<Vec<f32>, PushTError> {
    Ok(render_rgbd(state, camera, color)?.to_points())
}

/// Flattened `(num_points, channels)` f32 point cloud of the raw state
/// `[agent_x, agent_y, block_x, block_y, block_angle]`: depth image → back-projection → crop →
/// farthest-point sampling with its first pick drawn from `seed` (module docs).
///
/// ```
/// use diffpolicy_pusht::point_cloud::{point_cloud, PointCloudConfig};
/// let cfg = PointCloudConfig::default();
/// let pc = point_cloud(&[100.0, 400.0, 256.0, 256.0, 0.7], &cfg, 0).unwrap();
/// assert_eq!(pc.len(), cfg.num_points * cfg.channels());
/// assert_eq!(pc.len(), 512 * 3);
/// ```
pub fn point_cloud(state: &[f64; 5], cfg: &PointCloudConfig, seed: u64) -> Result<Vec<f32>, PushTError> {
    cfg.validate()?;
    let points = cropped_points(state, &cfg.camera, cfg.color)?;
    farthest_point_sample(&points, cfg.channels(), cfg.num_points, seed)
}
