//! Narrow-phase collision, ported from Chipmunk 7.0.3's `cpCollision.c` (the version inside
//! pymunk 6.11).
//!
//! Only the two pairs Push-T needs exist: circle–polygon (agent vs. a box of the T) and
//! segment–polygon (a wall vs. a box of the T). Both run Chipmunk's GJK on the Minkowski
//! difference `B − A` (with EPA when the cores overlap), then:
//! * circle–poly: one contact at the closest points, hash 0;
//! * segment–poly: `ContactPoints` projects the two support edges onto each other along the
//!   separating axis and keeps up to 2 contact pairs, hashed by the edge end-point features
//!   (`CP_HASH_PAIR`), which is what contact persistence (warm starting) keys on.
//!
//! The normal `n` always points from shape A (circle or segment) to shape B (the polygon), and a
//! contact stores absolute points `p1` on A and `p2` on B; `p2 − p1` along `n` is the signed
//! distance (negative = penetration). GJK's cached starting simplex (`cpCollisionID`) is kept by
//! the caller per shape pair, as Chipmunk's spatial index keeps it per pair.
use super::vec2::{fclamp, fclamp01, fmax, V, BB, CPFLOAT_MIN};

/// `CP_HASH_COEF`.
const HASH_COEF: u64 = 3_344_921_057;
/// `CP_HASH_PAIR(a, b) = a·C ^ b·C` (wrapping, as `uintptr_t`).
#[inline]
pub fn hash_pair(a: u64, b: u64) -> u64 {
    a.wrapping_mul(HASH_COEF) ^ b.wrapping_mul(HASH_COEF)
}

const MAX_GJK_ITERATIONS: u32 = 30;
const MAX_EPA_ITERATIONS: u32 = 30;

/// One splitting plane of a polygon: vertex `v0` and the outward normal of the edge ending at it.
#[derive(Clone, Copy, Debug, Default)]
pub struct Plane {
    pub v0: V,
    pub n: V,
}

/// A convex polygon with radius 0, in world coordinates (`cpPolyShape` planes after
/// `cpPolyShapeCacheData`).
#[derive(Clone, Copy, Debug, Default)]
pub struct Poly {
    pub planes: [Plane; 4],
    pub hashid: u64,
    pub bb: BB,
}

/// Shape A of a pair: the agent's circle core (its centre) or a wall segment.
#[derive(Clone, Copy, Debug)]
pub enum ShapeA {
    /// Circle: world centre `tc`, radius `r`.
    Circle { tc: V, r: f64, bb: BB },
    /// Segment: world end points, normal `tn`, radius `r`.
    Segment { ta: V, tb: V, tn: V, r: f64, hashid: u64, bb: BB },
}

impl ShapeA {
    #[inline]
    fn bb(&self) -> BB {
        match *self {
            ShapeA::Circle { bb, .. } | ShapeA::Segment { bb, .. } => bb,
        }
    }
    #[inline]
    fn support(&self, n: V) -> SupportPoint {
        match *self {
            ShapeA::Circle { tc, .. } => SupportPoint { p: tc, index: 0 },
            ShapeA::Segment { ta, tb, .. } => {
                if ta.dot(n) > tb.dot(n) {
                    SupportPoint { p: ta, index: 0 }
                } else {
                    SupportPoint { p: tb, index: 1 }
                }
            }
        }
    }
    #[inline]
    fn point(&self, i: u32) -> SupportPoint {
        match *self {
            ShapeA::Circle { tc, .. } => SupportPoint { p: tc, index: 0 },
            ShapeA::Segment { ta, tb, .. } => SupportPoint { p: if i == 0 { ta } else { tb }, index: i },
        }
    }
}

/// A contact as `cpCollisionInfoPushContact` stores it: absolute points, feature hash.
#[derive(Clone, Copy, Debug, Default)]
pub struct RawContact {
    pub p1: V,
    pub p2: V,
    pub hash: u64,
}

/// `cpCollisionInfo`: normal and up to 2 contacts.
#[derive(Clone, Copy, Debug, Default)]
pub struct CollisionInfo {
    pub n: V,
    pub count: usize,
    pub arr: [RawContact; 2],
}

impl CollisionInfo {
    #[inline]
    fn push(&mut self, p1: V, p2: V, hash: u64) {
        if self.count < 2 {
            self.arr[self.count] = RawContact { p1, p2, hash };
            self.count += 1;
        }
    }
}

#[derive(Clone, Copy, Debug)]
struct SupportPoint {
    p: V,
    index: u32,
}

#[derive(Clone, Copy, Debug, Default)]
struct MinkowskiPoint {
    a: V,
    b: V,
    ab: V,
    id: u32,
}

#[inline]
fn mink(a: SupportPoint, b: SupportPoint) -> MinkowskiPoint {
    MinkowskiPoint { a: a.p, b: b.p, ab: b.p.sub(a.p), id: ((a.index & 0xFF) << 8) | (b.index & 0xFF) }
}

#[inline]
fn poly_support_index(poly: &Poly, n: V) -> usize {
    let mut max = f64::NEG_INFINITY;
    let mut index = 0;
    for (i, pl) in poly.planes.iter().enumerate() {
        let d = pl.v0.dot(n);
        if d > max {
            max = d;
            index = i;
        }
    }
    index
}

#[inline]
fn poly_support(poly: &Poly, n: V) -> SupportPoint {
    let i = poly_support_index(poly, n);
    SupportPoint { p: poly.planes[i].v0, index: i as u32 }
}

#[inline]
fn poly_point(poly: &Poly, i: u32) -> SupportPoint {
    let index = if (i as usize) < 4 { i as usize } else { 0 };
    SupportPoint { p: poly.planes[index].v0, index: index as u32 }
}

struct Ctx<'a> {
    a: &'a ShapeA,
    b: &'a Poly,
}

impl Ctx<'_> {
    #[inline]
    fn support(&self, n: V) -> MinkowskiPoint {
        mink(self.a.support(n.neg()), poly_support(self.b, n))
    }
}

/// `cpCheckPointGreater` (cpRobust.c): is `c` to the left of segment (a, b)?
#[inline]
fn check_point_greater(a: V, b: V, c: V) -> bool {
    (b.y - a.y) * (a.x + b.x - 2.0 * c.x) > (b.x - a.x) * (a.y + b.y - 2.0 * c.y)
}

/// `cpCheckAxis` (cpRobust.c).
#[inline]
fn check_axis(v0: V, v1: V, p: V, n: V) -> bool {
    p.dot(n) <= fmax(v0.dot(n), v1.dot(n))
}

/// `ClosestT`: parameter in [−1, 1] of the point of segment (a, b) closest to the origin.
#[inline]
fn closest_t(a: V, b: V) -> f64 {
    let delta = b.sub(a);
    -fclamp(delta.dot(a.add(b)) / (delta.lengthsq() + CPFLOAT_MIN), -1.0, 1.0)
}

/// `LerpT`: `cpvlerp` with t in [−1, 1].
#[inline]
fn lerp_t(a: V, b: V, t: f64) -> V {
    let ht = 0.5 * t;
    a.mult(0.5 - ht).add(b.mult(0.5 + ht))
}

#[inline]
fn closest_dist(v0: V, v1: V) -> f64 {
    lerp_t(v0, v1, closest_t(v0, v1)).lengthsq()
}

/// `ClosestPoints`: surface points, separating axis `n` (A→B), signed distance, GJK id.
#[derive(Clone, Copy, Debug)]
pub struct ClosestPoints {
    pub a: V,
    pub b: V,
    pub n: V,
    pub d: f64,
    pub id: u32,
}

fn closest_points_new(v0: MinkowskiPoint, v1: MinkowskiPoint) -> ClosestPoints {
    let t = closest_t(v0.ab, v1.ab);
    let p = lerp_t(v0.ab, v1.ab, t);
    let pa = lerp_t(v0.a, v1.a, t);
    let pb = lerp_t(v0.b, v1.b, t);
    let id = ((v0.id & 0xFFFF) << 16) | (v1.id & 0xFFFF);
    let delta = v1.ab.sub(v0.ab);
    let n = delta.rperp().normalize();
    let d = n.dot(p);
    if d <= 0.0 || (-1.0 < t && t < 1.0) {
        ClosestPoints { a: pa, b: pb, n, d, id }
    } else {
        let d2 = p.length();
        let n2 = p.mult(1.0 / (d2 + CPFLOAT_MIN));
        ClosestPoints { a: pa, b: pb, n: n2, d: d2, id }
    }
}

/// `EPARecurse`, iteratively (same sequence of hulls).
fn epa(ctx: &Ctx, v0: MinkowskiPoint, v1: MinkowskiPoint, v2: MinkowskiPoint) -> ClosestPoints {
    const CAP: usize = 3 + MAX_EPA_ITERATIONS as usize + 2;
    let mut hull = [MinkowskiPoint::default(); CAP];
    let mut hull2 = [MinkowskiPoint::default(); CAP];
    hull[0] = v0;
    hull[1] = v1;
    hull[2] = v2;
    let mut count = 3usize;
    let mut iteration = 1u32;
    loop {
        let mut mini = 0usize;
        let mut min_dist = f64::INFINITY;
        let mut i = count - 1;
        for j in 0..count {
            let d = closest_dist(hull[i].ab, hull[j].ab);
            if d < min_dist {
                min_dist = d;
                mini = i;
            }
            i = j;
        }
        let v0 = hull[mini];
        let v1 = hull[(mini + 1) % count];
        let p = ctx.support(v1.ab.sub(v0.ab).perp());
        let duplicate = p.id == v0.id || p.id == v1.id;
        if !duplicate && check_point_greater(v0.ab, v1.ab, p.ab) && iteration < MAX_EPA_ITERATIONS && count + 1 < CAP {
            let mut count2 = 1usize;
            hull2[0] = p;
            for i in 0..count {
                let index = (mini + 1 + i) % count;
                let h0 = hull2[count2 - 1].ab;
                let h1 = hull[index].ab;
                let h2 = if i + 1 < count { hull[(index + 1) % count] } else { p }.ab;
                if check_point_greater(h0, h2, h1) {
                    hull2[count2] = hull[index];
                    count2 += 1;
                }
            }
            hull[..count2].copy_from_slice(&hull2[..count2]);
            count = count2;
            iteration += 1;
        } else {
            return closest_points_new(v0, v1);
        }
    }
}

/// `GJKRecurse`, iteratively.
fn gjk_recurse(ctx: &Ctx, mut v0: MinkowskiPoint, mut v1: MinkowskiPoint) -> ClosestPoints {
    let mut iteration = 1u32;
    loop {
        if iteration > MAX_GJK_ITERATIONS {
            return closest_points_new(v0, v1);
        }
        if check_point_greater(v1.ab, v0.ab, V::ZERO) {
            // Origin is behind the axis: flip and try again (same iteration).
            std::mem::swap(&mut v0, &mut v1);
            continue;
        }
        let t = closest_t(v0.ab, v1.ab);
        let n = if -1.0 < t && t < 1.0 { v1.ab.sub(v0.ab).perp() } else { lerp_t(v0.ab, v1.ab, t).neg() };
        let p = ctx.support(n);
        if check_point_greater(p.ab, v0.ab, V::ZERO) && check_point_greater(v1.ab, p.ab, V::ZERO) {
            // The triangle v0, p, v1 contains the origin: EPA finds the MSA.
            return epa(ctx, v0, p, v1);
        }
        if check_axis(v0.ab, v1.ab, p.ab, n) {
            return closest_points_new(v0, v1);
        }
        if closest_dist(v0.ab, p.ab) < closest_dist(p.ab, v1.ab) {
            v1 = p;
        } else {
            v0 = p;
        }
        iteration += 1;
    }
}

/// `GJK`: closest points of A and B, starting from the cached simplex `id` when non-zero.
fn gjk(ctx: &Ctx, id: &mut u32) -> ClosestPoints {
    let (v0, v1) = if *id != 0 {
        (
            mink(ctx.a.point((*id >> 24) & 0xFF), poly_point(ctx.b, (*id >> 16) & 0xFF)),
            mink(ctx.a.point((*id >> 8) & 0xFF), poly_point(ctx.b, *id & 0xFF)),
        )
    } else {
        let axis = ctx.a.bb().center().sub(ctx.b.bb.center()).perp();
        (ctx.support(axis), ctx.support(axis.neg()))
    };
    let points = gjk_recurse(ctx, v0, v1);
    *id = points.id;
    points
}

#[derive(Clone, Copy)]
struct EdgePoint {
    p: V,
    hash: u64,
}

#[derive(Clone, Copy)]
struct Edge {
    a: EdgePoint,
    b: EdgePoint,
    r: f64,
}

fn support_edge_for_poly(poly: &Poly, n: V) -> Edge {
    let i1 = poly_support_index(poly, n);
    let i0 = (i1 + 3) % 4;
    let i2 = (i1 + 1) % 4;
    let pl = &poly.planes;
    let h = poly.hashid;
    if n.dot(pl[i1].n) > n.dot(pl[i2].n) {
        Edge {
            a: EdgePoint { p: pl[i0].v0, hash: hash_pair(h, i0 as u64) },
            b: EdgePoint { p: pl[i1].v0, hash: hash_pair(h, i1 as u64) },
            r: 0.0,
        }
    } else {
        Edge {
            a: EdgePoint { p: pl[i1].v0, hash: hash_pair(h, i1 as u64) },
            b: EdgePoint { p: pl[i2].v0, hash: hash_pair(h, i2 as u64) },
            r: 0.0,
        }
    }
}

fn support_edge_for_segment(ta: V, tb: V, tn: V, r: f64, h: u64, n: V) -> Edge {
    if tn.dot(n) > 0.0 {
        Edge { a: EdgePoint { p: ta, hash: hash_pair(h, 0) }, b: EdgePoint { p: tb, hash: hash_pair(h, 1) }, r }
    } else {
        Edge { a: EdgePoint { p: tb, hash: hash_pair(h, 1) }, b: EdgePoint { p: ta, hash: hash_pair(h, 0) }, r }
    }
}

/// `ContactPoints`: clip the two support edges against each other along `points.n`.
fn contact_points(e1: Edge, e2: Edge, points: &ClosestPoints, info: &mut CollisionInfo) {
    let mindist = e1.r + e2.r;
    if points.d <= mindist {
        let n = points.n;
        info.n = n;
        let d_e1_a = e1.a.p.cross(n);
        let d_e1_b = e1.b.p.cross(n);
        let d_e2_a = e2.a.p.cross(n);
        let d_e2_b = e2.b.p.cross(n);
        let e1_denom = 1.0 / (d_e1_b - d_e1_a + CPFLOAT_MIN);
        let e2_denom = 1.0 / (d_e2_b - d_e2_a + CPFLOAT_MIN);
        {
            let p1 = n.mult(e1.r).add(e1.a.p.lerp(e1.b.p, fclamp01((d_e2_b - d_e1_a) * e1_denom)));
            let p2 = n.mult(-e2.r).add(e2.a.p.lerp(e2.b.p, fclamp01((d_e1_a - d_e2_a) * e2_denom)));
            let dist = p2.sub(p1).dot(n);
            if dist <= 0.0 {
                info.push(p1, p2, hash_pair(e1.a.hash, e2.b.hash));
            }
        }
        {
            let p1 = n.mult(e1.r).add(e1.a.p.lerp(e1.b.p, fclamp01((d_e2_a - d_e1_a) * e1_denom)));
            let p2 = n.mult(-e2.r).add(e2.a.p.lerp(e2.b.p, fclamp01((d_e1_b - d_e2_a) * e2_denom)));
            let dist = p2.sub(p1).dot(n);
            if dist <= 0.0 {
                info.push(p1, p2, hash_pair(e1.b.hash, e2.a.hash));
            }
        }
    }
}

/// `cpCollide` for our two pair kinds; `id` is the pair's cached GJK simplex. Returns the
/// collision info (count 0 when the shapes do not touch). The caller does the BB early-out.
pub fn collide(a: &ShapeA, b: &Poly, id: &mut u32) -> CollisionInfo {
    let mut info = CollisionInfo::default();
    let ctx = Ctx { a, b };
    let points = gjk(&ctx, id);
    match *a {
        ShapeA::Circle { r, .. } => {
            // CircleToPoly
            if points.d <= r + 0.0 {
                let n = points.n;
                info.n = n;
                info.push(points.a.add(n.mult(r)), points.b.add(n.mult(0.0)), 0);
            }
        }
        ShapeA::Segment { ta, tb, tn, r, hashid, .. } => {
            // SegmentToPoly (no neighbour tangents: the end-cap rejection never fires).
            let n = points.n;
            if points.d - r - 0.0 <= 0.0 {
                let e1 = support_edge_for_segment(ta, tb, tn, r, hashid, n);
                let e2 = support_edge_for_poly(b, n.neg());
                contact_points(e1, e2, &points, &mut info);
            }
        }
    }
    info
}

/// Shape A's bounding box (for the broad-phase early-out).
#[inline]
pub fn bb_of(a: &ShapeA) -> BB {
    a.bb()
}

/// Convenience for building a circle shape A.
pub fn circle(tc: V, r: f64) -> ShapeA {
    ShapeA::Circle { tc, r, bb: BB { l: tc.x - r, b: tc.y - r, r: tc.x + r, t: tc.y + r } }
}

/// Convenience for building a static segment shape A (`cpSegmentShapeNew` on the static body).
pub fn segment(a: V, b: V, r: f64, hashid: u64) -> ShapeA {
    // cpSegmentShapeInit: n = cpvrperp(cpvnormalize(b − a)); the static body's transform is the
    // identity, so ta/tb/tn are the local values.
    let tn = b.sub(a).normalize().rperp();
    let bb = BB {
        l: super::vec2::fmin(a.x, b.x) - r,
        b: super::vec2::fmin(a.y, b.y) - r,
        r: fmax(a.x, b.x) + r,
        t: fmax(a.y, b.y) + r,
    };
    ShapeA::Segment { ta: a, tb: b, tn, r, hashid, bb }
}

