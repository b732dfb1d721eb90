//! A small, exact 2-D rigid-body simulator for the Push-T scene, in f64.
//!
//! Why hand-written: rapier2d's TGS-soft solver (contact softness, prediction distance, substep
//! semantics) does not reproduce pymunk trajectories; trajectories drift by pixels within an
//! episode and recorded demonstrations stop replaying to the same success labels. The reference
//! is pymunk 6.11 / Chipmunk 7.0.3, so this module ports the parts of Chipmunk the scene uses, in
//! the same order and with the same floating-point expressions (see docs/PUSHT.md §4):
//!
//! `cpSpaceStep(dt)`:
//! 1. reset last step's arbiters to "normal";
//! 2. integrate positions of the non-static bodies: `p += (v + v_bias)·dt`, `a += (w + w_bias)·dt`,
//!    then clear the bias velocities ([`Body::update_position`]);
//! 3. collide every shape pair whose bounding boxes overlap ([`collision::collide`]), updating its
//!    persistent arbiter (warm-start impulses copied by contact feature hash);
//! 4. drop arbiters unused for `collision_persistence` (3) steps, mark the unused ones cached;
//! 5. pre-step arbiters: effective mass and `bias = −(1 − collision_bias^dt)·min(0, dist+slop)/dt`;
//! 6. integrate velocities with damping `0^dt = 0`: the block's velocity is wiped every substep;
//!    the kinematic agent's is left alone;
//! 7. apply cached impulses (`dt/prev_dt`), then 10 iterations of normal impulses.
//!
//! The scene: a kinematic circle (agent, radius 15), a dynamic T made of two boxes (mass 1,
//! moment 3000, centre of gravity (0,45) local), and four static radius-2 wall segments.
//! Kinematic–static pairs are not solved (two infinite masses), so the walls stop only the block.
pub mod bbtree;
pub mod collision;
pub mod solver;
pub mod vec2;

use crate::geometry::{AGENT_RADIUS, BAR, BLOCK_COG, BLOCK_MASS, BLOCK_MOMENT, STEM, WALLS, WALL_RADIUS};
use collision::{CollisionInfo, Plane, Poly, ShapeA};
use solver::{ArbState, Arbiter, BodyState};
use vec2::{fmax, fmin, v, Transform, V, BB};

/// pymunk's default `collision_slop`: the C float `0.1f` widened to double.
pub const COLLISION_SLOP: f64 = 0.10000000149011612;
/// pymunk's default `collision_bias`: `powf(1 − 0.1f, 60)` = 0.0017970074436457143.
pub const COLLISION_BIAS: f64 = 0.0017970074436457143;
/// Chipmunk's default `collision_persistence`.
pub const COLLISION_PERSISTENCE: u64 = 3;
/// Solver iterations (pymunk default).
pub const ITERATIONS: usize = 10;
/// Simulation time step of the env (100 Hz).
pub const DT: f64 = 0.01;

/// A rigid body: Chipmunk keeps the centre of gravity `p`, the angle `a` and the derived transform
/// (`SetTransform`); the user-visible position is the transform of the local origin.
#[derive(Clone, Copy, Debug)]
pub struct Body {
    pub s: BodyState,
    pub a: f64,
    pub cog: V,
    pub transform: Transform,
}

impl Body {
    fn new(m_inv: f64, i_inv: f64, cog: V) -> Body {
        let mut b = Body { s: BodyState { m_inv, i_inv, ..Default::default() }, a: 0.0, cog, transform: Transform::IDENTITY };
        b.set_transform();
        b
    }

    /// `SetTransform(body, p, a)`.
    fn set_transform(&mut self) {
        let (sin, cos) = self.a.sin_cos();
        let rot = v(cos, sin);
        let c = self.cog;
        let p = self.s.p;
        self.transform = Transform {
            a: rot.x,
            b: rot.y,
            c: -rot.y,
            d: rot.x,
            tx: p.x - (c.x * rot.x - c.y * rot.y),
            ty: p.y - (c.x * rot.y + c.y * rot.x),
        };
    }

    /// `cpBodyGetPosition`: the world position of the local origin.
    pub fn position(&self) -> V {
        self.transform.point(V::ZERO)
    }

    /// `cpBodySetPosition`: moves the body so its origin is at `pos`, keeping the angle.
    pub fn set_position(&mut self, pos: V) {
        self.s.p = self.transform.vect(self.cog).add(pos);
        self.set_transform();
    }

    /// `cpBodySetAngle`: rotates about the centre of gravity.
    pub fn set_angle(&mut self, angle: f64) {
        self.a = angle;
        self.set_transform();
    }

    /// `cpBodyUpdatePosition`.
    fn update_position(&mut self, dt: f64) {
        self.s.p = self.s.p.add(self.s.v.add(self.s.v_bias).mult(dt));
        self.a += (self.s.w + self.s.w_bias) * dt;
        self.set_transform();
        self.s.v_bias = V::ZERO;
        self.s.w_bias = 0.0;
    }
}

/// Local geometry of a polygon (`cpPolyShapeInitRaw`): plane `i` holds vertex `i` and the unit
/// normal `rperp(v_i − v_{i−1})` of the edge that ends there.
fn local_planes(verts: &[[f64; 2]; 4]) -> [Plane; 4] {
    let mut planes = [Plane::default(); 4];
    for i in 0..4 {
        let a = v(verts[(i + 3) % 4][0], verts[(i + 3) % 4][1]);
        let b = v(verts[i][0], verts[i][1]);
        planes[i] = Plane { v0: b, n: b.sub(a).rperp().normalize() };
    }
    planes
}

/// `cpPolyShapeCacheData`: world planes and bounding box.
fn cache_poly(local: &[Plane; 4], t: &Transform, out: &mut Poly) {
    let (mut l, mut r, mut b, mut tp) = (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
    for (dst, src) in out.planes.iter_mut().zip(local) {
        let vv = t.point(src.v0);
        let n = t.vect(src.n);
        *dst = Plane { v0: vv, n };
        l = fmin(l, vv.x);
        r = fmax(r, vv.x);
        b = fmin(b, vv.y);
        tp = fmax(tp, vv.y);
    }
    out.bb = BB { l, b, r, t: tp };
}

/// One shape pair's persistent arbiter, if any (`space->cachedArbiters`).
#[derive(Clone, Copy, Debug, Default)]
struct PairState {
    arb: Option<Arbiter>,
}

/// Pair indices: 0 agent–bar, 1 agent–stem, 2 + 2w + k wall `w` – box `k` (k = 0 bar, 1 stem).
const N_PAIRS: usize = 10;

/// The Push-T physics space.
#[derive(Clone, Debug)]
pub struct Space {
    /// The kinematic agent (centre of gravity = origin).
    pub agent: Body,
    /// The dynamic T block.
    pub block: Body,
    local_bar: [Plane; 4],
    local_stem: [Plane; 4],
    polys: [Poly; 2],
    walls: [ShapeA; 4],
    pairs: [PairState; N_PAIRS],
    active: [u8; N_PAIRS],
    n_active: usize,
    stamp: u64,
    curr_dt: f64,
    prev_dt: f64,
    trees: bbtree::BBTrees,
    calls: Vec<bbtree::Call>,
    /// Contact points solved in the last step (`post_solve` count, for `n_contacts`).
    pub last_contact_points: usize,
}

/// A solved arbiter, for debugging and contact reporting.
#[derive(Clone, Copy, Debug)]
pub struct ArbiterReport {
    /// Pair index: 0 agent–bar, 1 agent–stem, 2 + 2·wall + box.
    pub pair: usize,
    /// Normal (A → B).
    pub n: [f64; 2],
    /// Number of contacts.
    pub count: usize,
    /// Accumulated normal impulse per contact.
    pub jn: [f64; 2],
    /// World contact points on shape A (the agent or the wall).
    pub points: [[f64; 2]; 2],
    /// Signed distance per contact along the normal, as pymunk's `ContactPoint.distance`
    /// (negative: penetration).
    pub depth: [f64; 2],
    /// The solver's whole record (contact hashes, impulses, biases, effective masses).
    pub arbiter: Arbiter,
}

impl Default for Space {
    fn default() -> Self {
        Space::new()
    }
}

impl Space {
    /// A fresh space as gym-pusht's `_setup` builds it: agent at (256,400), block at (256,300),
    /// angle 0, all velocities zero, no contact history.
    pub fn new() -> Space {
        let agent = Body::new(0.0, 0.0, V::ZERO);
        let mut block = Body::new(1.0 / BLOCK_MASS, 1.0 / BLOCK_MOMENT, v(BLOCK_COG[0], BLOCK_COG[1]));
        let mut agent = agent;
        agent.set_position(v(256.0, 400.0));
        block.set_position(v(256.0, 300.0));
        block.set_angle(0.0);
        // Shape hash ids as Chipmunk numbers them (`space->shapeIDCounter` from 0, in gym-pusht's
        // creation order): walls 0-3, agent 4, bar 5, stem 6. Contact feature hashes are built from
        // them, so ours equal pymunk's (checked by the differential traces).
        let walls = [0, 1, 2, 3].map(|i| {
            let w = WALLS[i];
            collision::segment(v(w[0][0], w[0][1]), v(w[1][0], w[1][1]), WALL_RADIUS, i as u64)
        });
        let mut sp = Space {
            agent,
            block,
            local_bar: local_planes(&BAR),
            local_stem: local_planes(&STEM),
            polys: [Poly { hashid: 5, ..Default::default() }, Poly { hashid: 6, ..Default::default() }],
            walls,
            pairs: [PairState::default(); N_PAIRS],
            active: [0; N_PAIRS],
            n_active: 0,
            stamp: 0,
            curr_dt: 0.0,
            prev_dt: 0.0,
            trees: bbtree::BBTrees::new(&[BB::default(); bbtree::N_SHAPES]),
            calls: Vec::with_capacity(16),
            last_contact_points: 0,
        };
        sp.update_shapes();
        sp.trees = bbtree::BBTrees::new(&sp.shape_bbs());
        sp
    }

    /// Sets the agent position (origin = centre).
    pub fn set_agent_position(&mut self, p: [f64; 2]) {
        self.agent.set_position(v(p[0], p[1]));
        self.update_shapes();
    }

    /// Sets the agent velocity.
    pub fn set_agent_velocity(&mut self, vel: [f64; 2]) {
        self.agent.s.v = v(vel[0], vel[1]);
    }

    /// Places the block with its origin at `pos` and angle `angle` exactly (rotation first, then
    /// position: the non-legacy order, which reproduces a recorded (origin, angle) pose).
    pub fn set_block_pose(&mut self, pos: [f64; 2], angle: f64) {
        self.block.set_angle(angle);
        self.block.set_position(v(pos[0], pos[1]));
        self.update_shapes();
    }

    /// gym-pusht's legacy order: set the position (with the current angle), then rotate about
    /// the centre of gravity. The resulting origin is generally not `pos`.
    pub fn set_block_pose_legacy(&mut self, pos: [f64; 2], angle: f64) {
        self.block.set_position(v(pos[0], pos[1]));
        self.block.set_angle(angle);
        self.update_shapes();
    }

    /// Zeroes all velocities and forgets the contact history (as a freshly built space).
    pub fn clear_dynamics(&mut self) {
        self.agent.s.v = V::ZERO;
        self.agent.s.w = 0.0;
        self.block.s.v = V::ZERO;
        self.block.s.w = 0.0;
        self.block.s.v_bias = V::ZERO;
        self.block.s.w_bias = 0.0;
        self.pairs = [PairState::default(); N_PAIRS];
        self.n_active = 0;
        self.stamp = 0;
        self.curr_dt = 0.0;
        self.prev_dt = 0.0;
    }

    /// Agent position.
    pub fn agent_position(&self) -> [f64; 2] {
        let p = self.agent.position();
        [p.x, p.y]
    }

    /// Agent velocity.
    pub fn agent_velocity(&self) -> [f64; 2] {
        [self.agent.s.v.x, self.agent.s.v.y]
    }

    /// Block pose `(origin x, origin y, raw angle)`.
    pub fn block_pose(&self) -> [f64; 3] {
        let p = self.block.position();
        [p.x, p.y, self.block.a]
    }

    /// The arbiters solved in the last step, in solver order.
    pub fn arbiters(&self) -> Vec<ArbiterReport> {
        let mut out = Vec::new();
        for k in 0..self.n_active {
            let pair = self.active[k] as usize;
            if let Some(arb) = self.pairs[pair].arb.as_ref() {
                let a_p = if pair < 2 { self.agent.s.p } else { V::ZERO };
                let world = |k: usize| (a_p.add(arb.contacts[k].r1), self.block.s.p.add(arb.contacts[k].r2));
                let depth = |k: usize| if k < arb.count { let (p1, p2) = world(k); p2.sub(p1).dot(arb.n) } else { 0.0 };
                let point = |k: usize| if k < arb.count { let p1 = world(k).0; [p1.x, p1.y] } else { [0.0; 2] };
                out.push(ArbiterReport {
                    pair,
                    n: [arb.n.x, arb.n.y],
                    count: arb.count,
                    jn: [arb.contacts[0].jn_acc, arb.contacts[1].jn_acc],
                    points: [point(0), point(1)],
                    depth: [depth(0), depth(1)],
                    arbiter: *arb,
                });
            }
        }
        out
    }

    /// The broad phase's collision calls of the last step, in order, and the shapes whose leaves
    /// it re-inserted (diagnostics for the differential tests).
    pub fn broad_phase_trace(&self) -> (Vec<(usize, usize, bool)>, Vec<usize>) {
        (self.calls.iter().map(|c| (c.a, c.b, c.pair.is_some())).collect(), self.trees.reinserted())
    }

    /// The dynamic broad-phase tree ([`bbtree::BBTrees::dump`]), leaf stamps included.
    pub fn broad_phase_tree(&self) -> String {
        self.trees.dump()
    }

    /// Block velocity `(vx, vy, w)`.
    pub fn block_velocity(&self) -> [f64; 3] {
        [self.block.s.v.x, self.block.s.v.y, self.block.s.w]
    }

    fn update_shapes(&mut self) {
        cache_poly(&self.local_bar, &self.block.transform, &mut self.polys[0]);
        cache_poly(&self.local_stem, &self.block.transform, &mut self.polys[1]);
    }

    /// Tight boxes of the 7 shapes (walls 0–3, agent 4, bar 5, stem 6).
    fn shape_bbs(&self) -> [BB; bbtree::N_SHAPES] {
        let mut out = [BB::default(); bbtree::N_SHAPES];
        for (o, w) in out.iter_mut().zip(&self.walls) {
            *o = collision::bb_of(w);
        }
        out[4] = collision::bb_of(&self.agent_shape());
        out[5] = self.polys[0].bb;
        out[6] = self.polys[1].bb;
        out
    }

    fn agent_shape(&self) -> ShapeA {
        collision::circle(self.agent.transform.point(V::ZERO), AGENT_RADIUS)
    }

    /// One `cpSpaceStep(dt)`.
    pub fn step(&mut self, dt: f64) {
        if dt == 0.0 {
            return;
        }
        self.stamp += 1;
        self.prev_dt = self.curr_dt;
        self.curr_dt = dt;

        // Reset last step's arbiters.
        for k in 0..self.n_active {
            if let Some(arb) = self.pairs[self.active[k] as usize].arb.as_mut() {
                arb.state = ArbState::Normal;
            }
        }
        self.n_active = 0;

        // Integrate positions.
        self.agent.update_position(dt);
        self.block.update_position(dt);
        self.update_shapes();

        // Collide, in the broad phase's order.
        let circle = self.agent_shape();
        let bbs = self.shape_bbs();
        let vels = [V::ZERO, V::ZERO, V::ZERO, V::ZERO, self.agent.s.v, self.block.s.v, self.block.s.v];
        let mut calls = std::mem::take(&mut self.calls);
        calls.clear();
        self.trees.reindex_query(&bbs, &vels, &mut calls);
        let block_p = self.block.s.p;
        for call in &calls {
            // Normalise to (circle or wall, box); bar–stem share a body and agent–wall pairs are
            // two infinite masses (Chipmunk collides them but never solves them).
            let (other, boxi) = match (call.a >= 5, call.b >= 5) {
                (false, true) => (call.a, call.b - 5),
                (true, false) => (call.b, call.a - 5),
                _ => continue,
            };
            let (a, a_p, pair) = if other == 4 {
                (circle, self.agent.s.p, boxi)
            } else {
                (self.walls[other], V::ZERO, 2 + 2 * other + boxi)
            };
            let poly = &self.polys[boxi];
            if !bbs[other].intersects(&poly.bb) {
                continue;
            }
            let mut id = call.pair.map(|p| self.trees.pair_id(p)).unwrap_or(0);
            let info: CollisionInfo = collision::collide(&a, poly, &mut id);
            if let Some(p) = call.pair {
                self.trees.set_pair_id(p, id);
            }
            if info.count == 0 {
                continue;
            }
            let ps = &mut self.pairs[pair];
            let arb = ps.arb.get_or_insert_with(Arbiter::new);
            arb.update(&info, a_p, block_p);
            arb.stamp = self.stamp;
            if self.n_active < N_PAIRS {
                self.active[self.n_active] = pair as u8;
                self.n_active += 1;
            }
        }
        self.calls = calls;

        // Filter cached arbiters.
        for ps in self.pairs.iter_mut() {
            if let Some(arb) = ps.arb.as_mut() {
                let ticks = self.stamp - arb.stamp;
                if ticks >= 1 && arb.state != ArbState::Cached {
                    arb.state = ArbState::Cached;
                }
                if ticks >= COLLISION_PERSISTENCE {
                    ps.arb = None;
                }
            }
        }

        // Pre-step.
        let bias_coef = 1.0 - COLLISION_BIAS.powf(dt);
        let static_body = BodyState::default();
        for k in 0..self.n_active {
            let pair = self.active[k] as usize;
            let a = if pair < 2 { self.agent.s } else { static_body };
            if let Some(arb) = self.pairs[pair].arb.as_mut() {
                solver::pre_step(arb, &a, &self.block.s, dt, COLLISION_SLOP, bias_coef);
            }
        }

        // Integrate velocities: damping 0^dt = 0 and no forces, so the block stops dead.
        let damping = 0.0f64.powf(dt);
        let b = &mut self.block.s;
        b.v = b.v.mult(damping).add(V::ZERO.mult(b.m_inv * dt));
        b.w = b.w * damping + 0.0 * b.i_inv * dt;

        // Warm start.
        let dt_coef = if self.prev_dt == 0.0 { 0.0 } else { dt / self.prev_dt };
        for k in 0..self.n_active {
            let pair = self.active[k] as usize;
            if let Some(arb) = self.pairs[pair].arb.as_ref() {
                solver::apply_cached_impulse(arb, &mut self.block.s, dt_coef);
            }
        }

        // Impulse iterations.
        for _ in 0..ITERATIONS {
            for k in 0..self.n_active {
                let pair = self.active[k] as usize;
                let a = if pair < 2 { self.agent.s } else { static_body };
                if let Some(arb) = self.pairs[pair].arb.as_mut() {
                    solver::apply_impulse(arb, &a, &mut self.block.s);
                }
            }
        }

        let mut n = 0;
        for k in 0..self.n_active {
            if let Some(arb) = self.pairs[self.active[k] as usize].arb.as_ref() {
                n += arb.count;
            }
        }
        self.last_contact_points = n;
    }
}
