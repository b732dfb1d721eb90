//! Goal coverage, exactly: `area(goal ∩ block) / area(goal)`.
//!
//! Both the goal region and the block are the union of two disjoint convex boxes (bar and stem),
//! so the intersection area is the sum over the 4 box pairs of the area of their convex
//! intersection, computed by Sutherland–Hodgman clipping of one box by the other's 4 edges and
//! the shoelace formula. The reference (gym-pusht `_get_coverage`) computes the same quantity with
//! shapely MultiPolygons; the goal area is 3600 + 2700 = 6300.
use crate::geometry::{block_polygons, GOAL_POSE};

/// Total area of the T (bar 3600 + stem 2700).
pub const T_AREA: f64 = 6300.0;
/// Success threshold on coverage.
pub const SUCCESS_THRESHOLD: f64 = 0.95;

/// Signed shoelace area (positive for counter-clockwise in a y-up frame).
fn signed_area(poly: &[[f64; 2]]) -> f64 {
    let n = poly.len();
    let mut s = 0.0;
    for i in 0..n {
        let a = poly[i];
        let b = poly[(i + 1) % n];
        s += a[0] * b[1] - a[1] * b[0];
    }
    0.5 * s
}

/// Area of the intersection of two convex quadrilaterals (Sutherland–Hodgman).
pub fn convex_intersection_area(subject: &[[f64; 2]; 4], clip: &[[f64; 2]; 4]) -> f64 {
    // Orientation of the clip polygon decides which side of each edge is inside.
    let orient = if signed_area(clip) >= 0.0 { 1.0 } else { -1.0 };
    let mut buf_a = [[0.0f64; 2]; 16];
    let mut buf_b = [[0.0f64; 2]; 16];
    buf_a[..4].copy_from_slice(subject);
    let mut n = 4usize;
    for i in 0..4 {
        let e0 = clip[i];
        let e1 = clip[(i + 1) % 4];
        let side = |p: [f64; 2]| orient * ((e1[0] - e0[0]) * (p[1] - e0[1]) - (e1[1] - e0[1]) * (p[0] - e0[0]));
        let mut m = 0usize;
        for j in 0..n {
            let p = buf_a[j];
            let q = buf_a[(j + 1) % n];
            let sp = side(p);
            let sq = side(q);
            if sp >= 0.0 {
                if m < 16 {
                    buf_b[m] = p;
                    m += 1;
                }
                if sq < 0.0 {
                    let t = sp / (sp - sq);
                    if m < 16 {
                        buf_b[m] = [p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1])];
                        m += 1;
                    }
                }
            } else if sq >= 0.0 {
                let t = sp / (sp - sq);
                if m < 16 {
                    buf_b[m] = [p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1])];
                    m += 1;
                }
            }
        }
        n = m;
        if n < 3 {
            return 0.0;
        }
        buf_a[..n].copy_from_slice(&buf_b[..n]);
    }
    signed_area(&buf_a[..n]).abs()
}

/// Fraction of the goal T covered by the block at `pose = (x, y, angle)` (origin pose).
pub fn coverage(pose: [f64; 3]) -> f64 {
    let goal = block_polygons(GOAL_POSE);
    let block = block_polygons(pose);
    let mut inter = 0.0;
    for g in &goal {
        for b in &block {
            inter += convex_intersection_area(b, g);
        }
    }
    inter / T_AREA
}

/// `reward = clip(coverage / 0.95, 0, 1)`.
pub fn reward(coverage: f64) -> f64 {
    (coverage / SUCCESS_THRESHOLD).clamp(0.0, 1.0)
}
