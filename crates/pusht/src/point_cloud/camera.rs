//! The virtual depth camera: an orbit parametrisation (target, distance, elevation, yaw) turned
//! into a pinhole model with intrinsics `K` and camera-to-world extrinsics `(R, c)`.
//!
//! World frame: the env's pixels, `x` right, `y` down (pymunk/pygame), `z` up out of the table.
//! With the yaw `ψ` applied as the block angle is ([`crate::geometry::to_world`]),
//! `h = R(ψ)·(0, 1) = (−sin ψ, cos ψ)` is the horizontal direction from the target to the camera
//! and `s = R(ψ)·(1, 0) = (cos ψ, sin ψ)` the camera's right. With elevation `e`:
//!
//! ```text
//! c        = target + distance · (cos e · h, sin e)        camera centre
//! z_cam    = (−cos e · h, −sin e)                          optical axis (towards the target)
//! x_cam    = (s, 0)                                        image right
//! y_cam    = (sin e · h, −cos e)                           image down
//! R        = [x_cam | y_cam | z_cam]                       camera-to-world rotation (columns)
//! ```
//!
//! so yaw 0 puts the camera on the `+y` side of the target (below the bottom edge of the
//! top-down render), looking towards `−y`, and the image is the top-down render tilted away
//! from the viewer, not mirrored (image right = world `+x`). Increasing yaw moves the camera
//! clockwise on the top-down render (yaw 90°: on the `−x` side, looking towards `+x`).
//!
//! Pinhole with square pixels, vertical field of view `fov`: `f_y = f_x = (H/2)/tan(fov/2)`,
//! principal point `(c_x, c_y) = (W/2, H/2)`; pixel `(row i, col j)` has its centre at
//! `(u, v) = (j + ½, i + ½)`. Back-projection of a depth `Z` (along the optical axis, as depth
//! cameras report it): `X_cam = ((u − c_x)/f_x · Z, (v − c_y)/f_y · Z, Z)`,
//! `X_world = R · X_cam + c`.
use serde::{Deserialize, Serialize};

use crate::error::PushTError;

/// The largest resolution `width × height` a camera may have (4096 × 4096).
pub const MAX_PIXELS: usize = 1 << 24;

/// A virtual pinhole depth camera orbiting a target point. See the module docs for the exact
/// conventions; all lengths are env pixels.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DepthCamera {
    /// The point the optical axis passes through (default `[256, 256, 0]`, the workspace centre
    /// on the table).
    pub target: [f64; 3],
    /// Distance from the camera centre to the target (default 700).
    pub distance: f64,
    /// Angle of the camera above the table plane, in degrees, in `(0, 90]` (default 60: from
    /// above at an angle; 90 looks straight down).
    pub elevation_deg: f64,
    /// Rotation of the camera about the vertical axis through the target, in degrees (default
    /// 0: the camera is on the `+y` side, looking towards `−y`; positive yaw turns it the way a
    /// positive block angle turns the block, i.e. clockwise on the top-down render).
    pub yaw_deg: f64,
    /// Vertical field of view in degrees, in `(0, 180)` (default 55).
    pub fov_deg: f64,
    /// Image width in pixels (default 320).
    pub width: usize,
    /// Image height in pixels (default 240).
    pub height: usize,
}

impl Default for DepthCamera {
    fn default() -> Self {
        DepthCamera {
            target: [256.0, 256.0, 0.0],
            distance: 700.0,
            elevation_deg: 60.0,
            yaw_deg: 0.0,
            fov_deg: 55.0,
            width: 320,
            height: 240,
        }
    }
}

impl DepthCamera {
    /// Checks that the parameters describe a camera that can render.
    pub fn validate(&self) -> Result<(), PushTError> {
        let bad = |message: String| Err(PushTError::InvalidPointCloudConfig { message });
        if self.width == 0 || self.height == 0 {
            return bad(format!("camera resolution {}×{} is empty", self.width, self.height));
        }
        if self.width.checked_mul(self.height).is_none_or(|n| n > MAX_PIXELS) {
            return bad(format!("camera resolution {}×{} is too large", self.width, self.height));
        }
        if !self.target.iter().all(|v| v.is_finite()) {
            return bad(format!("camera target {:?} is not finite", self.target));
        }
        if !(self.distance.is_finite() && self.distance > 0.0) {
            return bad(format!("camera distance {} must be positive", self.distance));
        }
        if !(self.elevation_deg > 0.0 && self.elevation_deg <= 90.0) {
            return bad(format!("camera elevation {}° must be in (0, 90]", self.elevation_deg));
        }
        if !self.yaw_deg.is_finite() {
            return bad(format!("camera yaw {}° is not finite", self.yaw_deg));
        }
        if !(self.fov_deg > 0.0 && self.fov_deg < 180.0) {
            return bad(format!("camera field of view {}° must be in (0, 180)", self.fov_deg));
        }
        Ok(())
    }

    /// The pinhole model (intrinsics and extrinsics) of this camera, after [`validate`](Self::validate).
    pub fn model(&self) -> Result<CameraModel, PushTError> {
        self.validate()?;
        let (e, psi) = (self.elevation_deg.to_radians(), self.yaw_deg.to_radians());
        let (se, ce) = e.sin_cos();
        let (sp, cp) = psi.sin_cos();
        let h = [-sp, cp];
        let t = self.target;
        let position = [
            t[0] + self.distance * ce * h[0],
            t[1] + self.distance * ce * h[1],
            t[2] + self.distance * se,
        ];
        let x_cam = [cp, sp, 0.0];
        let y_cam = [se * h[0], se * h[1], -ce];
        let z_cam = [-ce * h[0], -ce * h[1], -se];
        let f = (self.height as f64 / 2.0) / (self.fov_deg.to_radians() / 2.0).tan();
        Ok(CameraModel {
            position,
            rotation: [
                [x_cam[0], y_cam[0], z_cam[0]],
                [x_cam[1], y_cam[1], z_cam[1]],
                [x_cam[2], y_cam[2], z_cam[2]],
            ],
            fx: f,
            fy: f,
            cx: self.width as f64 / 2.0,
            cy: self.height as f64 / 2.0,
            width: self.width,
            height: self.height,
        })
    }
}

/// A pinhole camera: intrinsics `(f_x, f_y, c_x, c_y)` and the camera-to-world pose
/// (`X_world = rotation · X_cam + position`, camera axes x right, y down, z forward).
#[derive(Clone, Debug, PartialEq)]
pub struct CameraModel {
    /// Camera centre in world coordinates.
    pub position: [f64; 3],
    /// Camera-to-world rotation, row-major; its columns are the camera axes in world coordinates.
    pub rotation: [[f64; 3]; 3],
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub width: usize,
    pub height: usize,
}

impl CameraModel {
    /// The world direction of the ray through image point `(u, v)`, scaled so that its
    /// component along the optical axis is 1 (so `position + Z · ray` has depth `Z`).
    #[inline]
    pub fn ray(&self, u: f64, v: f64) -> [f64; 3] {
        self.cam_to_world_dir([(u - self.cx) / self.fx, (v - self.cy) / self.fy, 1.0])
    }

    /// The ray through the centre of pixel `(row, col)`.
    #[inline]
    pub fn pixel_ray(&self, row: usize, col: usize) -> [f64; 3] {
        self.ray(col as f64 + 0.5, row as f64 + 0.5)
    }

    #[inline]
    fn cam_to_world_dir(&self, d: [f64; 3]) -> [f64; 3] {
        let r = &self.rotation;
        [
            r[0][0] * d[0] + r[0][1] * d[1] + r[0][2] * d[2],
            r[1][0] * d[0] + r[1][1] * d[1] + r[1][2] * d[2],
            r[2][0] * d[0] + r[2][1] * d[1] + r[2][2] * d[2],
        ]
    }

    /// Back-projects the centre of pixel `(row, col)` at optical-axis depth `depth` to world
    /// coordinates: `R · K⁻¹ · (u, v, 1) · Z + c`.
    #[inline]
    pub fn back_project(&self, row: usize, col: usize, depth: f64) -> [f64; 3] {
        let (u, v) = (col as f64 + 0.5, row as f64 + 0.5);
        let x_cam = [(u - self.cx) / self.fx * depth, (v - self.cy) / self.fy * depth, depth];
        let w = self.cam_to_world_dir(x_cam);
        [w[0] + self.position[0], w[1] + self.position[1], w[2] + self.position[2]]
    }

    /// Projects a world point to `(u, v, depth)` (image coordinates in pixels, depth along the
    /// optical axis); `None` for points not in front of the camera.
    #[inline]
    pub fn project(&self, p: [f64; 3]) -> Option<(f64, f64, f64)> {
        let d = [p[0] - self.position[0], p[1] - self.position[1], p[2] - self.position[2]];
        let r = &self.rotation;
        // X_cam = Rᵀ · (p − c).
        let xc = r[0][0] * d[0] + r[1][0] * d[1] + r[2][0] * d[2];
        let yc = r[0][1] * d[0] + r[1][1] * d[1] + r[2][1] * d[2];
        let zc = r[0][2] * d[0] + r[1][2] * d[1] + r[2][2] * d[2];
        if zc <= 1e-9 {
            return None;
        }
        Some((self.fx * xc / zc + self.cx, self.fy * yc / zc + self.cy, zc))
    }
}
