//! Contact arbiters and the sequential-impulse solver, ported from Chipmunk 7.0.3's
//! `cpArbiter.c` (`cpArbiterUpdate`, `cpArbiterPreStep`, `cpArbiterApplyCachedImpulse`,
//! `cpArbiterApplyImpulse`) and the helpers of `chipmunk_private.h`.
//!
//! Per contact, with `r1`, `r2` the offsets from each body's centre of gravity:
//! * effective mass `nMass = 1 / Σ (m⁻¹ + I⁻¹ (r×n)²)`;
//! * position bias `bias = −β · min(0, dist + slop) / dt`, `β = 1 − collision_bias^dt`;
//! * each iteration: the bias impulse `jBias = max(jBias + (bias − vb·n)·nMass, 0)` acts on the
//!   pseudo-velocities (`v_bias`, `w_bias`, used once by the next position update), and the normal
//!   impulse `jnAcc = max(jnAcc − (vr·n)·nMass, 0)` (restitution 0) on the velocities.
//!
//! Friction is 0 in Push-T (`u = 0·0`), so the tangent impulse is clamped to exactly 0 and is
//! left out. Warm starting re-applies last step's `jnAcc` for contacts whose feature hash
//! persists (`dt_coef = dt/prev_dt`), but only for arbiters that were touching last step
//! (a re-touching cached arbiter is in its "first collision" state and skips it).
//!
//! Body A of every Push-T arbiter is kinematic (the agent) or static (a wall), so only body B, the
//! block, ever receives impulses; A's velocity still enters the relative velocity.
use super::collision::CollisionInfo;
use super::vec2::{fmax, fmin, V};

/// Arbiter lifecycle (`cpArbiterState`, the states Push-T reaches).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ArbState {
    FirstCollision,
    Normal,
    Cached,
}

/// One solver contact (`struct cpContact`).
#[derive(Clone, Copy, Debug, Default)]
pub struct Contact {
    pub r1: V,
    pub r2: V,
    pub n_mass: f64,
    pub jn_acc: f64,
    pub j_bias: f64,
    pub bias: f64,
    pub hash: u64,
}

/// A persistent contact set between two shapes (`cpArbiter`).
#[derive(Clone, Copy, Debug)]
pub struct Arbiter {
    pub contacts: [Contact; 2],
    pub count: usize,
    pub n: V,
    pub state: ArbState,
    pub stamp: u64,
}

/// The state of a body as the solver sees it.
#[derive(Clone, Copy, Debug, Default)]
pub struct BodyState {
    /// Centre of gravity (`body->p`).
    pub p: V,
    pub v: V,
    pub w: f64,
    pub v_bias: V,
    pub w_bias: f64,
    pub m_inv: f64,
    pub i_inv: f64,
}

impl Arbiter {
    /// A fresh arbiter (`cpArbiterInit`).
    pub fn new() -> Arbiter {
        Arbiter { contacts: [Contact::default(); 2], count: 0, n: V::ZERO, state: ArbState::FirstCollision, stamp: 0 }
    }

    /// `cpArbiterUpdate`: take the new contacts, making offsets relative to the bodies' centres of
    /// gravity and copying accumulated impulses from old contacts with the same feature hash.
    pub fn update(&mut self, info: &CollisionInfo, pa: V, pb: V) {
        let mut fresh = [Contact::default(); 2];
        for (i, con) in fresh.iter_mut().enumerate().take(info.count) {
            let raw = info.arr[i];
            con.r1 = raw.p1.sub(pa);
            con.r2 = raw.p2.sub(pb);
            con.hash = raw.hash;
            con.jn_acc = 0.0;
            for old in &self.contacts[..self.count] {
                if con.hash == old.hash {
                    con.jn_acc = old.jn_acc;
                }
            }
        }
        self.contacts = fresh;
        self.count = info.count;
        self.n = info.n;
        if self.state == ArbState::Cached {
            self.state = ArbState::FirstCollision;
        }
    }
}

impl Default for Arbiter {
    fn default() -> Self {
        Arbiter::new()
    }
}

#[inline]
fn k_scalar_body(m_inv: f64, i_inv: f64, r: V, n: V) -> f64 {
    let rcn = r.cross(n);
    m_inv + i_inv * rcn * rcn
}

#[inline]
fn relative_velocity(a: &BodyState, b: &BodyState, r1: V, r2: V) -> V {
    let v1 = a.v.add(r1.perp().mult(a.w));
    let v2 = b.v.add(r2.perp().mult(b.w));
    v2.sub(v1)
}

/// `cpArbiterPreStep`.
pub fn pre_step(arb: &mut Arbiter, a: &BodyState, b: &BodyState, dt: f64, slop: f64, bias: f64) {
    let n = arb.n;
    let body_delta = b.p.sub(a.p);
    for con in arb.contacts[..arb.count].iter_mut() {
        let k = k_scalar_body(a.m_inv, a.i_inv, con.r1, n) + k_scalar_body(b.m_inv, b.i_inv, con.r2, n);
        con.n_mass = 1.0 / k;
        let dist = con.r2.sub(con.r1).add(body_delta).dot(n);
        con.bias = -bias * fmin(0.0, dist + slop) / dt;
        con.j_bias = 0.0;
        // bounce = vrn · e with e = 0 contributes nothing.
    }
}

/// `apply_impulse` on body B (A has infinite mass in every Push-T pair).
#[inline]
fn apply_impulse_b(b: &mut BodyState, j: V, r2: V) {
    b.v = b.v.add(j.mult(b.m_inv));
    b.w += b.i_inv * r2.cross(j);
}

#[inline]
fn apply_bias_impulse_b(b: &mut BodyState, j: V, r2: V) {
    b.v_bias = b.v_bias.add(j.mult(b.m_inv));
    b.w_bias += b.i_inv * r2.cross(j);
}

/// `cpArbiterApplyCachedImpulse` (skipped for first-collision arbiters).
pub fn apply_cached_impulse(arb: &Arbiter, b: &mut BodyState, dt_coef: f64) {
    if arb.state == ArbState::FirstCollision {
        return;
    }
    let n = arb.n;
    for con in &arb.contacts[..arb.count] {
        // cpvrotate(n, (jnAcc, jtAcc = 0)) = n·jnAcc
        let j = n.mult(con.jn_acc);
        apply_impulse_b(b, j.mult(dt_coef), con.r2);
    }
}

/// `cpArbiterApplyImpulse` (frictionless, inelastic).
pub fn apply_impulse(arb: &mut Arbiter, a: &BodyState, b: &mut BodyState) {
    let n = arb.n;
    for con in arb.contacts[..arb.count].iter_mut() {
        let n_mass = con.n_mass;
        let r1 = con.r1;
        let r2 = con.r2;
        let vb1 = a.v_bias.add(r1.perp().mult(a.w_bias));
        let vb2 = b.v_bias.add(r2.perp().mult(b.w_bias));
        let vr = relative_velocity(a, b, r1, r2);
        let vbn = vb2.sub(vb1).dot(n);
        let vrn = vr.dot(n);

        let jbn = (con.bias - vbn) * n_mass;
        let jbn_old = con.j_bias;
        con.j_bias = fmax(jbn_old + jbn, 0.0);

        let jn = -(0.0 + vrn) * n_mass;
        let jn_old = con.jn_acc;
        con.jn_acc = fmax(jn_old + jn, 0.0);

        apply_bias_impulse_b(b, n.mult(con.j_bias - jbn_old), r2);
        apply_impulse_b(b, n.mult(con.jn_acc - jn_old), r2);
    }
}
