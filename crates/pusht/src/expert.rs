//! The scripted multimodal Push-T expert, a port of the reference expert script (docs/PUSHT.md §2).
//!
//! Model: with frictionless contacts and the block's velocity wiped every substep, pushing at a
//! boundary point `p` with outward normal `n` moves the block along a fixed twist
//! `dcog = −j n`, `dθ = −j (r×n)/I`, `j = d/(1/m + (r×n)²/I)`, `r = p − cog`.
//!
//! Each 10 Hz step:
//! * pose error `e = (goal_cog − cog, 50·wrap(θ_goal − θ))`;
//! * ~100 candidate contacts every 5 px along the T outline (none within 3 px of a corner or
//!   within 17 px of the two concave corners) are scored by the error reduction their twist
//!   achieves, `<e,t>/|t|`, divided by `1 + travel/150` (travel: straight line, or an arc around
//!   the centre of gravity when the contact is on the other side); touching contacts (< 8 px) have
//!   no travel cost; pre-contact points outside [12, 500]² score 0;
//! * the current contact is kept while its score is ≥ 0.75 of the best (hysteresis); a new
//!   decision multiplies the scores by U(0.85, 1.15) noise (first source of multimodality);
//! * touching the chosen contact: push to `p + n·(15 − d)`, `d = clip(optimal push, 0, 22)`;
//! * otherwise go to the pre-contact point 5 px off the surface: straight when the segment clears
//!   the T by more than 16.5 px, else along the convex hull inflated by 27 px, greedily
//!   shortcut by line of sight; the side (CW/CCW) is random when both path lengths are within 35%
//!   (second source of multimodality), and a path leaving the workspace costs 10⁴;
//! * stall recovery: not in contact and not moved (< 1 px) for 6 steps bans the contact (±3
//!   neighbours) for 25 steps.
//!
//! Randomness comes from a seeded ChaCha8 generator, so a given seed gives a given episode.
use crate::env::py_mod;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::f64::consts::PI;

const AGENT_R: f64 = 15.0;
const I_BLOCK: f64 = 3000.0;
const M_BLOCK: f64 = 1.0;
const COG_LOCAL: [f64; 2] = [0.0, 45.0];
const GOAL: [f64; 3] = [256.0, 256.0, PI / 4.0];
const L_ANG: f64 = 50.0;

const OUTLINE: [[f64; 2]; 8] =
    [[-60.0, 0.0], [60.0, 0.0], [60.0, 30.0], [15.0, 30.0], [15.0, 120.0], [-15.0, 120.0], [-15.0, 30.0], [-60.0, 30.0]];
const HULL: [[f64; 2]; 6] = [[-60.0, 0.0], [60.0, 0.0], [60.0, 30.0], [15.0, 120.0], [-15.0, 120.0], [-60.0, 30.0]];
const CONCAVE: [[f64; 2]; 2] = [[15.0, 30.0], [-15.0, 30.0]];

type P2 = [f64; 2];

#[inline]
fn sub(a: P2, b: P2) -> P2 {
    [a[0] - b[0], a[1] - b[1]]
}
#[inline]
fn add(a: P2, b: P2) -> P2 {
    [a[0] + b[0], a[1] + b[1]]
}
#[inline]
fn scale(a: P2, s: f64) -> P2 {
    [a[0] * s, a[1] * s]
}
#[inline]
fn dot(a: P2, b: P2) -> f64 {
    a[0] * b[0] + a[1] * b[1]
}
#[inline]
fn norm(a: P2) -> f64 {
    a[0].hypot(a[1])
}
#[inline]
fn rot(th: f64, p: P2) -> P2 {
    let (s, c) = th.sin_cos();
    [c * p[0] - s * p[1], s * p[0] + c * p[1]]
}
/// `(a + π) % 2π − π` with Python/numpy floor-mod semantics.
fn wrap(a: f64) -> f64 {
    py_mod(a + PI, 2.0 * PI) - PI
}

/// Even-odd point-in-polygon test.
fn point_in_polygon(p: P2, poly: &[P2]) -> bool {
    let mut inside = false;
    let n = poly.len();
    let mut j = n - 1;
    for i in 0..n {
        let (a, b) = (poly[i], poly[j]);
        if (a[1] > p[1]) != (b[1] > p[1]) && p[0] < (b[0] - a[0]) * (p[1] - a[1]) / (b[1] - a[1]) + a[0] {
            inside = !inside;
        }
        j = i;
    }
    inside
}

fn edge_normal(a: P2, b: P2) -> P2 {
    let d = sub(b, a);
    let l = norm(d);
    let mut n = [d[1] / l, -d[0] / l];
    let mid = add(scale(add(a, b), 0.5), scale(n, 0.5));
    if point_in_polygon(mid, &OUTLINE) {
        n = [-n[0], -n[1]];
    }
    n
}

fn edge_normal_h(a: P2, b: P2) -> P2 {
    let d = sub(b, a);
    let l = norm(d);
    let mut n = [d[1] / l, -d[0] / l];
    let mut c = [0.0, 0.0];
    for h in HULL {
        c = add(c, h);
    }
    c = scale(c, 1.0 / HULL.len() as f64);
    if dot(n, sub(scale(add(a, b), 0.5), c)) < 0.0 {
        n = [-n[0], -n[1]];
    }
    n
}

fn make_candidates(spacing: f64) -> (Vec<P2>, Vec<P2>) {
    let (mut pts, mut nrm) = (Vec::new(), Vec::new());
    let k = OUTLINE.len();
    for i in 0..k {
        let (a, b) = (OUTLINE[i], OUTLINE[(i + 1) % k]);
        let n = edge_normal(a, b);
        let length = norm(sub(b, a));
        let m = (length / spacing).floor() as usize;
        let step = 1.0 / m as f64;
        for s in 0..=m {
            let t = if s == m { 1.0 } else { s as f64 * step };
            let p = add(a, scale(sub(b, a), t));
            if norm(sub(p, a)).min(norm(sub(p, b))) < 3.0 {
                continue;
            }
            if CONCAVE.iter().map(|&c| norm(sub(c, p))).fold(f64::INFINITY, f64::min) < AGENT_R + 2.0 {
                continue;
            }
            pts.push(p);
            nrm.push(n);
        }
    }
    (pts, nrm)
}

fn hull_waypoints(r: f64) -> [P2; 6] {
    let k = HULL.len();
    let normals: Vec<P2> = (0..k).map(|i| edge_normal_h(HULL[i], HULL[(i + 1) % k])).collect();
    let mut out = [[0.0; 2]; 6];
    for i in 0..k {
        let n1 = normals[(i + k - 1) % k];
        let n2 = normals[i];
        out[i] = add(HULL[i], scale(add(n1, n2), r / (1.0 + dot(n1, n2))));
    }
    out
}

/// Distance from point `p` to segment `ab`.
fn point_segment_distance(p: P2, a: P2, b: P2) -> f64 {
    let ab = sub(b, a);
    let l2 = dot(ab, ab);
    let t = if l2 > 0.0 { (dot(sub(p, a), ab) / l2).clamp(0.0, 1.0) } else { 0.0 };
    norm(sub(p, add(a, scale(ab, t))))
}

fn orient(a: P2, b: P2, c: P2) -> f64 {
    (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
}

fn segments_intersect(p1: P2, p2: P2, q1: P2, q2: P2) -> bool {
    let d1 = orient(q1, q2, p1);
    let d2 = orient(q1, q2, p2);
    let d3 = orient(p1, p2, q1);
    let d4 = orient(p1, p2, q2);
    ((d1 > 0.0 && d2 < 0.0) || (d1 < 0.0 && d2 > 0.0)) && ((d3 > 0.0 && d4 < 0.0) || (d3 < 0.0 && d4 > 0.0))
}

/// Distance from segment `ab` (or point when `a == b`) to a convex polygon (0 when they meet),
/// as shapely's `distance`.
fn segment_polygon_distance(a: P2, b: P2, poly: &[P2; 4]) -> f64 {
    if point_in_polygon(a, poly) || point_in_polygon(b, poly) {
        return 0.0;
    }
    let mut best = f64::INFINITY;
    for i in 0..4 {
        let (q1, q2) = (poly[i], poly[(i + 1) % 4]);
        if segments_intersect(a, b, q1, q2) {
            return 0.0;
        }
        best = best
            .min(point_segment_distance(a, q1, q2))
            .min(point_segment_distance(b, q1, q2))
            .min(point_segment_distance(q1, a, b))
            .min(point_segment_distance(q2, a, b));
    }
    best
}

fn allclose(a: P2, b: P2) -> bool {
    (0..2).all(|k| (a[k] - b[k]).abs() <= 1e-8 + 1e-5 * b[k].abs())
}

fn clip512(p: P2) -> P2 {
    [p[0].clamp(0.0, 512.0), p[1].clamp(0.0, 512.0)]
}

/// Parameters of the expert (defaults as in the reference).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ExpertParams {
    pub gap: f64,
    pub max_push: f64,
    pub push_gain: f64,
    pub travel_scale: f64,
    pub hysteresis: f64,
    pub lo: f64,
    pub hi: f64,
}

impl Default for ExpertParams {
    fn default() -> Self {
        ExpertParams { gap: 5.0, max_push: 22.0, push_gain: 1.0, travel_scale: 150.0, hysteresis: 0.75, lo: 12.0, hi: 500.0 }
    }
}

/// The scripted expert. Call [`PushTExpert::reset`] at the start of each episode and
/// [`PushTExpert::act`] with the raw 5-d state each step.
#[derive(Clone, Debug)]
pub struct PushTExpert {
    params: ExpertParams,
    rng: ChaCha8Rng,
    cand_p: Vec<P2>,
    cand_n: Vec<P2>,
    hull_wp: [P2; 6],
    cur: Option<usize>,
    direction: Option<i32>,
    ban: Vec<(usize, i32)>,
    hist: Vec<P2>,
    /// Number of times the walk-around logic produced the target (diagnostics).
    pub walkarounds: usize,
}

impl PushTExpert {
    /// An expert with default parameters whose random choices come from `seed`.
    pub fn new(seed: u64) -> PushTExpert {
        PushTExpert::with_params(seed, ExpertParams::default())
    }

    /// An expert with explicit parameters.
    pub fn with_params(seed: u64, params: ExpertParams) -> PushTExpert {
        let (cand_p, cand_n) = make_candidates(5.0);
        PushTExpert {
            params,
            rng: ChaCha8Rng::seed_from_u64(seed),
            cand_p,
            cand_n,
            hull_wp: hull_waypoints(AGENT_R + 12.0),
            cur: None,
            direction: None,
            ban: Vec::new(),
            hist: Vec::new(),
            walkarounds: 0,
        }
    }

    /// Number of candidate contacts.
    pub fn n_candidates(&self) -> usize {
        self.cand_p.len()
    }

    /// Forgets the per-episode memory (current contact, direction, bans, history). The random
    /// generator keeps running, as in the reference.
    pub fn reset(&mut self) {
        self.cur = None;
        self.direction = None;
        self.ban.clear();
        self.hist.clear();
    }

    /// The action (target position, in [0,512]²) for the raw state
    /// `[agent_x, agent_y, block_x, block_y, block_angle]`.
    pub fn act(&mut self, state: &[f64; 5]) -> [f64; 2] {
        let prm = self.params;
        let agent = [state[0], state[1]];
        let origin = [state[2], state[3]];
        let th = state[4];
        let cog = add(origin, rot(th, COG_LOCAL));
        let goal_cog = add([GOAL[0], GOAL[1]], rot(GOAL[2], COG_LOCAL));
        let e = [goal_cog[0] - cog[0], goal_cog[1] - cog[1], L_ANG * wrap(GOAL[2] - th)];

        let nc = self.cand_p.len();
        let mut pw = Vec::with_capacity(nc);
        let mut nw = Vec::with_capacity(nc);
        let mut gain = vec![0.0; nc];
        let mut delta = vec![0.0; nc];
        let mut value = vec![0.0; nc];
        let mut pre = Vec::with_capacity(nc);
        let mut d_contact = vec![0.0; nc];
        let mut in_contact = vec![false; nc];
        let va = sub(agent, cog);
        let phi_a = va[1].atan2(va[0]);
        let ra = norm(va);
        for i in 0..nc {
            let p = add(origin, rot(th, self.cand_p[i]));
            let n = rot(th, self.cand_n[i]);
            let r = sub(p, cog);
            let rxn = r[0] * n[1] - r[1] * n[0];
            let j = 1.0 / (1.0 / M_BLOCK + rxn * rxn / I_BLOCK);
            let t = [-j * n[0] / M_BLOCK, -j * n[1] / M_BLOCK, -L_ANG * j * rxn / I_BLOCK];
            let tt = t[0] * t[0] + t[1] * t[1] + t[2] * t[2];
            let et = t[0] * e[0] + t[1] * e[1] + t[2] * e[2];
            let mut g = if et > 0.0 { et / tt.sqrt() } else { 0.0 };
            delta[i] = if et > 0.0 { et / tt } else { 0.0 };
            let q = add(p, scale(n, AGENT_R + prm.gap));
            let valid = q[0] >= prm.lo && q[1] >= prm.lo && q[0] <= prm.hi && q[1] <= prm.hi;
            if !valid {
                g = 0.0;
            }
            gain[i] = g;
            let vp = sub(q, cog);
            let dphi = wrap(vp[1].atan2(vp[0]) - phi_a).abs();
            let rp = norm(vp);
            let eu = norm(sub(q, agent));
            let travel = if dphi > PI / 3.0 { 0.5 * (ra + rp) * dphi + (ra - rp).abs() } else { eu };
            let cpos = add(p, scale(n, AGENT_R));
            d_contact[i] = norm(sub(cpos, agent));
            in_contact[i] = d_contact[i] < 8.0;
            value[i] = if in_contact[i] { g } else { g / (1.0 + travel / prm.travel_scale) };
            pw.push(p);
            nw.push(n);
            pre.push(q);
        }

        // Stall recovery.
        self.hist.push(agent);
        if let Some(c) = self.cur {
            let h = self.hist.len();
            if h > 6 && !in_contact[c] && norm(sub(self.hist[h - 1], self.hist[h - 7])) < 1.0 {
                if let Some(b) = self.ban.iter_mut().find(|b| b.0 == c) {
                    b.1 = 25;
                } else {
                    self.ban.push((c, 25));
                }
                self.cur = None;
                self.direction = None;
                self.hist.clear();
            }
        }
        for b in self.ban.iter_mut() {
            let lo = b.0.saturating_sub(3);
            let hi = (b.0 + 4).min(nc);
            for x in value[lo..hi].iter_mut() {
                *x = 0.0;
            }
            b.1 -= 1;
        }
        self.ban.retain(|b| b.1 > 0);

        let argmax = |v: &[f64]| {
            let mut bi = 0;
            for (i, &x) in v.iter().enumerate() {
                if x > v[bi] {
                    bi = i;
                }
            }
            bi
        };
        let best = argmax(&value);
        let need_new = match self.cur {
            None => true,
            Some(c) => value[c] < prm.hysteresis * value[best] || gain[c] <= 0.0,
        };
        if need_new {
            let noisy: Vec<f64> = value.iter().map(|&x| x * self.rng.gen_range(0.85..1.15)).collect();
            let new = argmax(&noisy);
            if Some(new) != self.cur {
                self.direction = None;
            }
            self.cur = Some(new);
        }
        let c = self.cur.unwrap_or(best);

        let polys = crate::geometry::block_polygons([origin[0], origin[1], th]);
        let clear = |a: P2, b: P2, margin: f64| -> bool {
            let d = if allclose(a, b) {
                polys.iter().map(|p| segment_polygon_distance(a, a, p)).fold(f64::INFINITY, f64::min)
            } else {
                polys.iter().map(|p| segment_polygon_distance(a, b, p)).fold(f64::INFINITY, f64::min)
            };
            d > margin
        };

        if d_contact[c] < 8.0 && gain[c] > 0.0 {
            let d = (prm.push_gain * delta[c]).clamp(0.0, prm.max_push);
            self.direction = None;
            return clip512(add(pw[c], scale(nw[c], AGENT_R - d)));
        }
        let goal_pt = pre[c];
        if clear(agent, goal_pt, AGENT_R + 1.5) {
            self.direction = None;
            return clip512(goal_pt);
        }
        self.walkarounds += 1;
        let wp: Vec<P2> = self.hull_wp.iter().map(|&h| add(origin, rot(th, h))).collect();
        let path = self.around(agent, goal_pt, &wp, cog);
        let mut target = path[0];
        for &q in &path {
            if clear(agent, q, AGENT_R + 1.0) {
                target = q;
            } else {
                break;
            }
        }
        if norm(sub(target, agent)) < 3.0 && path.len() > 1 {
            target = path[1];
        }
        clip512(target)
    }

    fn around(&mut self, a: P2, p: P2, wp: &[P2], cog: P2) -> Vec<P2> {
        let ang = |v: P2| (v[1] - cog[1]).atan2(v[0] - cog[0]);
        let (pa, pp) = (ang(a), ang(p));
        let pwa: Vec<f64> = wp.iter().map(|&w| ang(w)).collect();
        let (lo, hi) = (self.params.lo, self.params.hi);
        let path_dir = |s: f64| -> (Vec<P2>, f64) {
            let span = py_mod(s * (pp - pa), 2.0 * PI);
            let rel: Vec<f64> = pwa.iter().map(|&w| py_mod(s * (w - pa), 2.0 * PI)).collect();
            let mut order: Vec<usize> = (0..wp.len()).collect();
            order.sort_by(|&i, &j| rel[i].total_cmp(&rel[j]));
            let mut pts: Vec<P2> = order.into_iter().filter(|&i| 0.0 < rel[i] && rel[i] < span).map(|i| wp[i]).collect();
            pts.push(p);
            let mut length = norm(sub(pts[0], a));
            for w in pts.windows(2) {
                length += norm(sub(w[1], w[0]));
            }
            if pts.iter().any(|q| q[0] < lo - 8.0 || q[1] < lo - 8.0 || q[0] > hi + 8.0 || q[1] > hi + 8.0) {
                length += 1e4;
            }
            (pts, length)
        };
        let (p1, l1) = path_dir(1.0);
        let (p2, l2) = path_dir(-1.0);
        if self.direction.is_none() {
            self.direction = Some(if l1.max(l2) < 1.35 * l1.min(l2) {
                if self.rng.gen_bool(0.5) {
                    1
                } else {
                    -1
                }
            } else if l1 < l2 {
                1
            } else {
                -1
            });
        }
        if self.direction == Some(1) {
            p1
        } else {
            p2
        }
    }
}

/// Result of one expert episode.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ExpertEpisode {
    pub success: bool,
    pub steps: usize,
    pub final_coverage: f64,
}

/// Runs the expert on `env` from `reset(seed)` for at most `max_steps` steps (stops on success),
/// like the reference's `run_episode`.
pub fn run_episode(env: &mut crate::env::PushTEnv, expert: &mut PushTExpert, seed: u64, max_steps: usize) -> ExpertEpisode {
    let mut state = env.reset(seed);
    expert.reset();
    let mut cov = 0.0;
    for t in 0..max_steps {
        let a = expert.act(&state);
        let info = env.step(a);
        state = env.raw_state();
        cov = info.coverage;
        if info.terminated {
            return ExpertEpisode { success: true, steps: t + 1, final_coverage: cov };
        }
    }
    ExpertEpisode { success: false, steps: max_steps, final_coverage: cov }
}

/// A recorded expert episode: the states before each action (plus the final one), the actions,
/// and the coverage after each action.
#[derive(Clone, Debug)]
pub struct RecordedEpisode {
    pub seed: u64,
    pub states: Vec<[f64; 5]>,
    pub actions: Vec<[f64; 2]>,
    pub coverage: Vec<f64>,
    pub success: bool,
}

impl RecordedEpisode {
    /// The episode's score under diffusion_policy's protocol: the maximum reward reached.
    pub fn max_reward(&self) -> f64 {
        self.coverage.iter().map(|&c| crate::coverage::reward(c)).fold(0.0, f64::max)
    }
}

/// Like [`run_episode`], recording everything (for videos and reports).
pub fn record_episode(env: &mut crate::env::PushTEnv, expert: &mut PushTExpert, seed: u64, max_steps: usize) -> RecordedEpisode {
    let mut state = env.reset(seed);
    expert.reset();
    let mut ep = RecordedEpisode { seed, states: vec![state], actions: Vec::new(), coverage: Vec::new(), success: false };
    for _ in 0..max_steps {
        let a = expert.act(&state);
        let info = env.step(a);
        state = env.raw_state();
        ep.states.push(state);
        ep.actions.push(a);
        ep.coverage.push(info.coverage);
        if info.terminated {
            ep.success = true;
            break;
        }
    }
    ep
}
