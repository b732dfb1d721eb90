//! Fixed geometry of the Push-T scene, in pixels (y down), as in gym-pusht 0.1.8.
//!
//! The T block is one body made of two boxes, given here in body-local coordinates. The body's
//! position is the local origin (the middle of the bar's top edge), not its centre of gravity.

/// Workspace side, in pixels.
pub const WORKSPACE: f64 = 512.0;
/// The bar of the T: (-60,0),(60,0),(60,30),(-60,30), in pymunk's vertex order.
pub const BAR: [[f64; 2]; 4] = [[-60.0, 0.0], [60.0, 0.0], [60.0, 30.0], [-60.0, 30.0]];
/// The stem of the T: (-15,30),(15,30),(15,120),(-15,120).
pub const STEM: [[f64; 2]; 4] = [[-15.0, 30.0], [15.0, 30.0], [15.0, 120.0], [-15.0, 120.0]];
/// Centre of gravity in body-local coordinates (the plain mean of the two box centroids).
pub const BLOCK_COG: [f64; 2] = [0.0, 45.0];
/// Block mass and moment of inertia (the reference counts the bar's moment twice).
pub const BLOCK_MASS: f64 = 1.0;
pub const BLOCK_MOMENT: f64 = 3000.0;
/// Agent circle radius.
pub const AGENT_RADIUS: f64 = 15.0;
/// Goal pose (x, y, angle) of the block.
pub const GOAL_POSE: [f64; 3] = [256.0, 256.0, std::f64::consts::FRAC_PI_4];
/// The four static wall segments (radius [`WALL_RADIUS`]).
pub const WALLS: [[[f64; 2]; 2]; 4] = [
    [[5.0, 506.0], [5.0, 5.0]],
    [[5.0, 5.0], [506.0, 5.0]],
    [[506.0, 5.0], [506.0, 506.0]],
    [[5.0, 506.0], [506.0, 506.0]],
];
pub const WALL_RADIUS: f64 = 2.0;

/// Maps a body-local point to world coordinates for a body at `(x, y, angle)`:
/// `R(angle)·p + (x, y)`.
#[inline]
pub fn to_world(pose: [f64; 3], p: [f64; 2]) -> [f64; 2] {
    let (s, c) = pose[2].sin_cos();
    [c * p[0] - s * p[1] + pose[0], s * p[0] + c * p[1] + pose[1]]
}

/// The two boxes of the T at `pose`, in world coordinates, bar first.
pub fn block_polygons(pose: [f64; 3]) -> [[[f64; 2]; 4]; 2] {
    let mut out = [[[0.0; 2]; 4]; 2];
    for (o, shape) in out.iter_mut().zip([BAR, STEM]) {
        for (v, p) in o.iter_mut().zip(shape) {
            *v = to_world(pose, p);
        }
    }
    out
}
