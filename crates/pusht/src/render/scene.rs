//! The Push-T scene at 512 px, drawn as gym-pusht 0.1.8 draws it (docs/PUSHT.md §1 "Rendering").
//!
//! Reference: `gym_pusht/envs/pusht.py::_draw` and `gym_pusht/envs/pymunk_override.py::DrawOptions`
//! (the same code as diffusion_policy's `pymunk_override.py`):
//!
//! 1. `screen.fill((255,255,255))`;
//! 2. goal: for each T box, `pygame.draw.polygon(LightGreen, [to_pygame(R(π/4)·v + (256,256))] + [first])`;
//! 3. `space.debug_draw`, i.e. for each shape, in Chipmunk's order (block, agent, walls; see
//!    [`DrawOrder`]):
//!    - wall `Segment` (radius 2) → `draw_fat_segment(a, b, 2, LightGray)`;
//!    - agent `Circle` (r 15) → `draw.circle(RoyalBlue, p, 15)` then `draw.circle(light, p, round(15-4))`;
//!    - block `Poly` → `draw.polygon(light(LightSlateGray), ps + [ps[0]])` then a fat segment of
//!      radius 2 (hard-coded in the override) along every edge, in LightSlateGray.
//!
//!    `draw_fat_segment(a, b, r, c)`: `p = to_pygame(·)`; `draw.lines(c, [p1, p2], width=round(2r))`;
//!    then (width > 2) the quad `p1 ± o, p2 ± o` with `o = round(|Δy|·r/|Δ|), round(|Δx|·r/|Δ|)`
//!    (absolute values: the reference's quad is not always perpendicular, reproduced as is), and
//!    discs of radius `round(r)` at both ends.
//!
//! `to_pygame` is Python's `round`, i.e. round-half-to-even, on each coordinate.
//! `light_color(c) = min(1.2·c, 255)` in float32, rounded (the reference pixels show 143, not 142).
//!
//! Draw order within `debug_draw` follows Chipmunk's shape iteration; [`DrawOrder`] selects it
//! (see its docs). The collision points that Chipmunk's debug draw also adds (short red
//! anti-aliased segments at active contacts, `DRAW_COLLISION_POINTS` is on by default) are NOT
//! drawn: they depend on the solver's contact state, not on the 5-d state. They are the remaining
//! difference on frames with contacts: one 96-px pixel per contact, measured on the reference
//! frames (see `tests/render_fidelity.rs`).

use super::raster::{Canvas, Rgb};
use crate::geometry::{block_polygons, to_world, BAR, GOAL_POSE, STEM, WALLS, WALL_RADIUS};

/// Side of the reference canvas, in pixels.
pub const RENDER_SIZE: usize = 512;

/// pygame `Color("white")`.
pub const WHITE: Rgb = [255, 255, 255];
/// pygame `Color("LightGreen")`: the goal.
pub const LIGHT_GREEN: Rgb = [144, 238, 144];
/// pygame `Color("LightGray")`: the walls.
pub const LIGHT_GRAY: Rgb = [211, 211, 211];
/// pygame `Color("RoyalBlue")`: the agent's outer disc.
pub const ROYAL_BLUE: Rgb = [65, 105, 225];
/// pygame `Color("LightSlateGray")`: the block's edges.
pub const LIGHT_SLATE_GRAY: Rgb = [119, 136, 153];
/// `light_color(RoyalBlue)`: the agent's inner disc.
pub const AGENT_LIGHT: Rgb = light_color(ROYAL_BLUE);
/// `light_color(LightSlateGray)`: the block's fill.
pub const BLOCK_LIGHT: Rgb = light_color(LIGHT_SLATE_GRAY);

/// gym-pusht's `light_color`: `min(float32(1.2)·c, 255)` in float32, rounded to the nearest
/// integer. The reference frames show (143, 163, 184) for LightSlateGray·1.2 = (142.8, 163.2,
/// 183.6), i.e. rounding, not truncation.
pub const fn light_color(c: Rgb) -> Rgb {
    let mut out = [0u8; 3];
    let mut i = 0;
    while i < 3 {
        let v = 1.2f32 * c[i] as f32;
        out[i] = if v >= 255.0 { 255 } else { (v + 0.5) as u8 };
        i += 1;
    }
    out
}

/// Coordinates are clamped to ±`COORD_LIMIT` px after rounding so that absurd states (far off
/// the 512-px canvas, infinite, NaN → 0) stay cheap and overflow-free. Pixels are unaffected for
/// states whose coordinates are within that range.
pub const COORD_LIMIT: i32 = 100_000;

/// Python's `round(x)` for a float: round half to even, as an `i32` clamped to ±[`COORD_LIMIT`].
#[inline]
pub fn py_round(x: f64) -> i32 {
    (x.round_ties_even() as i32).clamp(-COORD_LIMIT, COORD_LIMIT)
}

/// `pymunk.pygame_util.to_pygame` with `positive_y_is_up = False`.
#[inline]
fn to_pygame(p: [f64; 2]) -> [i32; 2] {
    [py_round(p[0]), py_round(p[1])]
}

/// Order in which `space.debug_draw` visits the shapes.
///
/// Chipmunk's `cpSpaceEachShape` walks the dynamic spatial index first, then the static one.
/// The dynamic index is a hash set keyed by shape id mod 5 (its initial size): agent id 4 →
/// bucket 4, bar id 5 → 0, stem id 6 → 1, so the order is bar, stem, agent; the static walls
/// come last. So the agent is drawn over the block, and the walls over both. The reference
/// frames confirm this (random-walk fixture: 69 of 80 frames bit-exact with this order against
/// 40 of 80 with the order docs/PUSHT.md §1 states).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum DrawOrder {
    /// Block (bar then stem), agent, walls: Chipmunk's order, the default.
    #[default]
    BlockAgentWalls,
    /// Walls, agent, block, as docs/PUSHT.md §1 states; kept for comparison.
    WallsAgentBlock,
}

/// Draws the full 512-px scene for `state = [agent_x, agent_y, block_x, block_y, block_angle]`
/// into `canvas` (which must be 512×512).
pub fn draw_scene(canvas: &mut Canvas, state: &[f64; 5], order: DrawOrder) {
    canvas.fill(WHITE);
    draw_goal(canvas);
    match order {
        DrawOrder::WallsAgentBlock => {
            draw_walls(canvas);
            draw_agent(canvas, [state[0], state[1]]);
            draw_block(canvas, [state[2], state[3], state[4]]);
        }
        DrawOrder::BlockAgentWalls => {
            draw_block(canvas, [state[2], state[3], state[4]]);
            draw_agent(canvas, [state[0], state[1]]);
            draw_walls(canvas);
        }
    }
}

/// The goal region: both T boxes at [`GOAL_POSE`], LightGreen, fill only.
pub fn draw_goal(canvas: &mut Canvas) {
    for shape in [BAR, STEM] {
        let mut pts = [[0i32; 2]; 5];
        for (p, v) in pts.iter_mut().zip(shape) {
            *p = to_pygame(to_world(GOAL_POSE, v));
        }
        pts[4] = pts[0];
        canvas.fill_polygon(&pts, LIGHT_GREEN);
    }
}

/// The four static walls as fat segments.
pub fn draw_walls(canvas: &mut Canvas) {
    for [a, b] in WALLS {
        fat_segment(canvas, a, b, WALL_RADIUS, LIGHT_GRAY);
    }
}

/// The agent disc at `pos` (centre rounded as `to_pygame`).
pub fn draw_agent(canvas: &mut Canvas, pos: [f64; 2]) {
    let p = to_pygame(pos);
    let r = crate::geometry::AGENT_RADIUS;
    canvas.fill_circle(p[0], p[1], py_round(r), ROYAL_BLUE);
    canvas.fill_circle(p[0], p[1], py_round(r - 4.0), AGENT_LIGHT);
}

/// The T block at `pose = (x, y, angle)`: bar then stem, each filled then outlined.
pub fn draw_block(canvas: &mut Canvas, pose: [f64; 3]) {
    for verts in block_polygons(pose) {
        draw_polygon(canvas, &verts, LIGHT_SLATE_GRAY);
    }
}

/// `DrawOptions.draw_polygon` with the override's hard-coded outline radius 2.
fn draw_polygon(canvas: &mut Canvas, verts: &[[f64; 2]; 4], color: Rgb) {
    let mut ps = [[0i32; 2]; 5];
    for (p, v) in ps.iter_mut().zip(verts) {
        *p = to_pygame(*v);
    }
    ps[4] = ps[0];
    canvas.fill_polygon(&ps, light_color(color));
    for i in 0..4 {
        fat_segment(canvas, verts[i], verts[(i + 1) % 4], 2.0, color);
    }
}

/// `DrawOptions.draw_fat_segment`.
pub fn fat_segment(canvas: &mut Canvas, a: [f64; 2], b: [f64; 2], radius: f64, color: Rgb) {
    let p1 = to_pygame(a);
    let p2 = to_pygame(b);
    let r = py_round((radius * 2.0).max(1.0));
    canvas.line_width(p1[0], p1[1], p2[0], p2[1], r, color);
    if r > 2 {
        let o0 = (p2[1] - p1[1]).abs();
        let o1 = (p2[0] - p1[0]).abs();
        if o0 == 0 && o1 == 0 {
            return;
        }
        let scale = radius / ((o0 as i64 * o0 as i64 + o1 as i64 * o1 as i64) as f64).powf(0.5);
        let o0 = py_round(o0 as f64 * scale);
        let o1 = py_round(o1 as f64 * scale);
        let quad = [
            [p1[0] - o0, p1[1] - o1],
            [p1[0] + o0, p1[1] + o1],
            [p2[0] + o0, p2[1] + o1],
            [p2[0] - o0, p2[1] - o1],
        ];
        canvas.fill_polygon(&quad, color);
        let rr = py_round(radius);
        canvas.fill_circle(p1[0], p1[1], rr, color);
        canvas.fill_circle(p2[0], p2[1], rr, color);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn light_colours_match_gym_pusht() {
        assert_eq!(AGENT_LIGHT, [78, 126, 255]);
        assert_eq!(BLOCK_LIGHT, [143, 163, 184]);
        assert_eq!(light_color([0, 0, 0]), [0, 0, 0]);
    }

    #[test]
    fn python_round_is_half_even() {
        assert_eq!(py_round(2.5), 2);
        assert_eq!(py_round(3.5), 4);
        assert_eq!(py_round(-0.5), 0);
        assert_eq!(py_round(255.49), 255);
    }
}
