//! The Push-T scene as extruded 3-D geometry, and analytic ray casting against it.
//!
//! * table: the plane `z = 0`, limited to the workspace `[0, 512]²`;
//! * T block: the boxes [`BAR`] and [`STEM`] (block-local, axis-aligned) extruded over
//!   `z ∈ [0, BLOCK_HEIGHT]`, placed by the block pose `(x, y, θ)`: a world ray
//!   `o + t·d` is taken into the block frame (`o' = R(θ)ᵀ(o_xy − b)`, `d' = R(θ)ᵀ d_xy`, z
//!   unchanged) and met with the slab test; the entry `t` of either box is the entry of their
//!   union;
//! * agent: the vertical cylinder `|xy − a| ≤ AGENT_RADIUS`, `z ∈ [0, AGENT_HEIGHT]`: lateral
//!   surface from `|q + t·d_xy|² = r²` (`q = o_xy − a`, smaller root, `z(t)` within the
//!   height) and top disc from `t = (AGENT_HEIGHT − o_z)/d_z`.
//!
//! Each pixel keeps the nearest hit with `t > 0` (z-buffer over the objects). Objects are only
//! tested inside the pixel rectangle that bounds the projection of their 3-D bounding box (the
//! projection of a convex body lies in the convex hull of its projected box corners), which
//! keeps the cost near one plane intersection per pixel.
use crate::geometry::{to_world, AGENT_RADIUS, BAR, STEM, WORKSPACE};

use super::camera::CameraModel;

/// Height of the extruded T block, in pixels.
pub const BLOCK_HEIGHT: f64 = 30.0;
/// Height of the agent's cylinder, in pixels.
pub const AGENT_HEIGHT: f64 = 40.0;
/// Colour of the block (pygame's LightSlateGray, as the reference renderer), RGB in `[0, 1]`.
pub const BLOCK_COLOR: [f32; 3] = [119.0 / 255.0, 136.0 / 255.0, 153.0 / 255.0];
/// Colour of the agent (pygame's RoyalBlue, as the reference renderer), RGB in `[0, 1]`.
pub const AGENT_COLOR: [f32; 3] = [65.0 / 255.0, 105.0 / 255.0, 225.0 / 255.0];
/// Colour of the table (white, the reference renderer's background); cropped away in point
/// clouds.
pub const TABLE_COLOR: [f32; 3] = [1.0, 1.0, 1.0];
/// Direction towards the light of the Lambert term `0.5 + 0.5·|n·l|` (unnormalised; from above,
/// slightly towards `+x` and `+y`).
pub const LIGHT_DIR: [f64; 3] = [0.25, 0.5, 1.0];

/// The boxes of the T, block-local: `(x_min, x_max, y_min, y_max)`.
fn local_boxes() -> [[f64; 4]; 2] {
    [BAR, STEM].map(|p| {
        let xs = p.map(|v| v[0]);
        let ys = p.map(|v| v[1]);
        [
            xs.iter().copied().fold(f64::INFINITY, f64::min),
            xs.iter().copied().fold(f64::NEG_INFINITY, f64::max),
            ys.iter().copied().fold(f64::INFINITY, f64::min),
            ys.iter().copied().fold(f64::NEG_INFINITY, f64::max),
        ]
    })
}

/// A rendered RGB-D frame.
pub(crate) struct Frame {
    /// Optical-axis depth per pixel, row-major; `INFINITY` where nothing was hit.
    pub depth: Vec<f32>,
    /// Shaded RGB per pixel, row-major `(H, W, 3)` (0 where nothing was hit), when colour was
    /// requested.
    pub rgb: Option<Vec<f32>>,
}

/// Inclusive pixel rectangle `(row0, row1, col0, col1)`.
type Rect = (usize, usize, usize, usize);

/// The pixel rectangle that contains every pixel centre whose ray can hit the convex hull of
/// `corners`; `None` when that hull projects outside the image. Corners behind the camera give
/// the whole image.
fn bounding_rect(model: &CameraModel, corners: &[[f64; 3]]) -> Option<Rect> {
    let full = (0, model.height - 1, 0, model.width - 1);
    let (mut u0, mut u1, mut v0, mut v1) = (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
    for &c in corners {
        let Some((u, v, _)) = model.project(c) else {
            return Some(full);
        };
        u0 = u0.min(u);
        u1 = u1.max(u);
        v0 = v0.min(v);
        v1 = v1.max(v);
    }
    // Pixel centres are at j + ½; keep one pixel of margin for rounding.
    let range = |lo: f64, hi: f64, n: usize| -> Option<(usize, usize)> {
        let a = (lo - 0.5).floor() - 1.0;
        let b = (hi - 0.5).ceil() + 1.0;
        if !(a.is_finite() && b.is_finite()) || b < 0.0 || a > (n - 1) as f64 {
            return None;
        }
        Some((a.max(0.0) as usize, b.min((n - 1) as f64) as usize))
    };
    let (r0, r1) = range(v0, v1, model.height)?;
    let (c0, c1) = range(u0, u1, model.width)?;
    Some((r0, r1, c0, c1))
}

#[inline]
fn shade(color: [f32; 3], n: [f64; 3]) -> [f32; 3] {
    let l = LIGHT_DIR;
    let norm = (l[0] * l[0] + l[1] * l[1] + l[2] * l[2]).sqrt();
    let s = (0.5 + 0.5 * ((n[0] * l[0] + n[1] * l[1] + n[2] * l[2]) / norm).abs()) as f32;
    color.map(|c| c * s)
}

/// Slab test of the ray `o + t·d` against the box `[lo, hi]`: the entry `t > 0` and the outward
/// normal of the entry face (axis, sign).
#[inline]
fn ray_box(o: [f64; 3], d: [f64; 3], lo: [f64; 3], hi: [f64; 3]) -> Option<(f64, usize, f64)> {
    let (mut tn, mut tf) = (f64::NEG_INFINITY, f64::INFINITY);
    let (mut axis, mut sign) = (2, 1.0);
    for k in 0..3 {
        if d[k].abs() < 1e-12 {
            if o[k] < lo[k] || o[k] > hi[k] {
                return None;
            }
            continue;
        }
        let inv = 1.0 / d[k];
        let (mut t0, mut t1) = ((lo[k] - o[k]) * inv, (hi[k] - o[k]) * inv);
        let mut s = -1.0;
        if t0 > t1 {
            std::mem::swap(&mut t0, &mut t1);
            s = 1.0;
        }
        if t0 > tn {
            tn = t0;
            axis = k;
            sign = s;
        }
        tf = tf.min(t1);
    }
    if tn > tf || tn <= 0.0 || !tn.is_finite() {
        return None;
    }
    Some((tn, axis, sign))
}

/// Nearest hit `t > 0` of the ray `o + t·d` with the agent's cylinder (lateral surface or top
/// disc) centred at `a`, and the outward normal there.
#[inline]
fn ray_cylinder(o: [f64; 3], d: [f64; 3], a: [f64; 2]) -> Option<(f64, [f64; 3])> {
    let r = AGENT_RADIUS;
    let q = [o[0] - a[0], o[1] - a[1]];
    let mut best: Option<(f64, [f64; 3])> = None;
    let aa = d[0] * d[0] + d[1] * d[1];
    if aa > 1e-18 {
        let b = q[0] * d[0] + q[1] * d[1];
        let c = q[0] * q[0] + q[1] * q[1] - r * r;
        let disc = b * b - aa * c;
        if disc >= 0.0 {
            let t = (-b - disc.sqrt()) / aa;
            let z = o[2] + t * d[2];
            if t > 0.0 && (0.0..=AGENT_HEIGHT).contains(&z) {
                let n = [(q[0] + t * d[0]) / r, (q[1] + t * d[1]) / r, 0.0];
                best = Some((t, n));
            }
        }
    }
    if d[2].abs() > 1e-18 {
        let t = (AGENT_HEIGHT - o[2]) / d[2];
        let x = q[0] + t * d[0];
        let y = q[1] + t * d[1];
        if t > 0.0 && x * x + y * y <= r * r && best.is_none_or(|(tb, _)| t < tb) {
            best = Some((t, [0.0, 0.0, 1.0]));
        }
    }
    best
}

/// Renders the optical-axis depth (and, with `color`, the shaded RGB) of the scene of raw state
/// `state` seen by `model`.
pub(crate) fn render(state: &[f64; 5], model: &CameraModel, color: bool) -> Frame {
    let (w, h) = (model.width, model.height);
    let mut depth = vec![f32::INFINITY; w * h];
    let mut rgb = color.then(|| vec![0.0f32; 3 * w * h]);
    let o = model.position;

    // Table: z = 0 over the workspace.
    for i in 0..h {
        for j in 0..w {
            let d = model.pixel_ray(i, j);
            if d[2] >= 0.0 {
                continue;
            }
            let t = -o[2] / d[2];
            let (x, y) = (o[0] + t * d[0], o[1] + t * d[1]);
            if t > 0.0 && (0.0..=WORKSPACE).contains(&x) && (0.0..=WORKSPACE).contains(&y) {
                depth[i * w + j] = t as f32;
                if let Some(rgb) = rgb.as_mut() {
                    rgb[3 * (i * w + j)..3 * (i * w + j) + 3].copy_from_slice(&TABLE_COLOR);
                }
            }
        }
    }

    // The two boxes of the T, in the block frame.
    let pose = [state[2], state[3], state[4]];
    let (s, c) = pose[2].sin_cos();
    let to_local = |v: [f64; 2]| [c * v[0] + s * v[1], -s * v[0] + c * v[1]];
    let ol = {
        let p = to_local([o[0] - pose[0], o[1] - pose[1]]);
        [p[0], p[1], o[2]]
    };
    for b in local_boxes() {
        let corners: Vec<[f64; 3]> = [[b[0], b[2]], [b[1], b[2]], [b[1], b[3]], [b[0], b[3]]]
            .iter()
            .flat_map(|&p| {
                let q = to_world(pose, p);
                [[q[0], q[1], 0.0], [q[0], q[1], BLOCK_HEIGHT]]
            })
            .collect();
        let Some((r0, r1, c0, c1)) = bounding_rect(model, &corners) else {
            continue;
        };
        let (lo, hi) = ([b[0], b[2], 0.0], [b[1], b[3], BLOCK_HEIGHT]);
        for i in r0..=r1 {
            for j in c0..=c1 {
                let d = model.pixel_ray(i, j);
                let dl = to_local([d[0], d[1]]);
                let Some((t, axis, sign)) = ray_box(ol, [dl[0], dl[1], d[2]], lo, hi) else {
                    continue;
                };
                let k = i * w + j;
                if (t as f32) < depth[k] {
                    depth[k] = t as f32;
                    if let Some(rgb) = rgb.as_mut() {
                        let n = match axis {
                            0 => [c * sign, s * sign, 0.0],
                            1 => [-s * sign, c * sign, 0.0],
                            _ => [0.0, 0.0, sign],
                        };
                        rgb[3 * k..3 * k + 3].copy_from_slice(&shade(BLOCK_COLOR, n));
                    }
                }
            }
        }
    }

    // The agent's cylinder.
    let a = [state[0], state[1]];
    let r = AGENT_RADIUS;
    let corners: Vec<[f64; 3]> = [[-r, -r], [r, -r], [r, r], [-r, r]]
        .iter()
        .flat_map(|p| [[a[0] + p[0], a[1] + p[1], 0.0], [a[0] + p[0], a[1] + p[1], AGENT_HEIGHT]])
        .collect();
    if let Some((r0, r1, c0, c1)) = bounding_rect(model, &corners) {
        for i in r0..=r1 {
            for j in c0..=c1 {
                let d = model.pixel_ray(i, j);
                let Some((t, n)) = ray_cylinder(o, d, a) else {
                    continue;
                };
                let k = i * w + j;
                if (t as f32) < depth[k] {
                    depth[k] = t as f32;
                    if let Some(rgb) = rgb.as_mut() {
                        rgb[3 * k..3 * k + 3].copy_from_slice(&shade(AGENT_COLOR, n));
                    }
                }
            }
        }
    }
    Frame { depth, rgb }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn slab_test_enters_through_the_near_face() {
        let hit = ray_box([0.0, 0.0, 10.0], [0.0, 0.0, -1.0], [-1.0, -1.0, 0.0], [1.0, 1.0, 2.0]);
        assert_eq!(hit, Some((8.0, 2, 1.0)));
        let hit = ray_box([-5.0, 0.0, 1.0], [1.0, 0.0, 0.0], [-1.0, -1.0, 0.0], [1.0, 1.0, 2.0]);
        assert_eq!(hit, Some((4.0, 0, -1.0)));
        assert_eq!(ray_box([-5.0, 3.0, 1.0], [1.0, 0.0, 0.0], [-1.0, -1.0, 0.0], [1.0, 1.0, 2.0]), None);
        // Box behind the origin.
        assert_eq!(ray_box([5.0, 0.0, 1.0], [1.0, 0.0, 0.0], [-1.0, -1.0, 0.0], [1.0, 1.0, 2.0]), None);
    }

    #[test]
    fn cylinder_top_and_side() {
        let (t, n) = ray_cylinder([100.0, 100.0, 100.0], [0.0, 0.0, -1.0], [100.0, 100.0]).unwrap_or_default();
        assert!((t - 60.0).abs() < 1e-12 && n == [0.0, 0.0, 1.0]);
        let (t, n) = ray_cylinder([0.0, 100.0, 20.0], [1.0, 0.0, 0.0], [100.0, 100.0]).unwrap_or_default();
        assert!((t - 85.0).abs() < 1e-12 && (n[0] + 1.0).abs() < 1e-12, "{t} {n:?}");
        assert!(ray_cylinder([0.0, 100.0, 50.0], [1.0, 0.0, 0.0], [100.0, 100.0]).is_none());
    }
}
