//! Initial-state distributions of the reference environments.
//!
//! * [`ResetDistribution::GymPushT`] (gym-pusht 0.1.8 `PushTEnv.reset(seed)`): gymnasium's
//!   `np_random(seed)` = `Generator(PCG64(SeedSequence(seed)))`, drawing in order
//!   `integers(50,450)`, `integers(50,450)`, `integers(100,400)`, `integers(100,400)`,
//!   `uniform(−π, π)`.
//! * [`ResetDistribution::DiffusionPolicyLegacy`] (real-stanford/diffusion_policy `PushTEnv`):
//!   `np.random.RandomState(seed)`, `randint(50,450)` ×2, `randint(100,400)` ×2, then the angle
//!   `randn()·2π − π` (a Gaussian, not uniform).
//!
//! Either draw `[agent_x, agent_y, block_x, block_y, angle]` is then applied by `_set_state` in
//! the legacy order (block position first, then the angle, which rotates about the centre of
//! gravity) followed by one 0.01 s physics step; see [`crate::env::PushTEnv::reset`].
use crate::numpy_rng::{Generator, RandomState};
use std::f64::consts::PI;

/// Which reference reset distribution to reproduce.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum ResetDistribution {
    /// gym-pusht 0.1.8 (uniform angle, numpy Generator). The default.
    #[default]
    GymPushT,
    /// diffusion_policy's original env (Gaussian angle, legacy RandomState).
    DiffusionPolicyLegacy,
}

/// The 5 values drawn for `seed`, before `_set_state` is applied.
pub fn draw_initial_state(dist: ResetDistribution, seed: u64) -> [f64; 5] {
    match dist {
        ResetDistribution::GymPushT => {
            let mut g = Generator::new(seed);
            let ax = g.integers(50, 450) as f64;
            let ay = g.integers(50, 450) as f64;
            let bx = g.integers(100, 400) as f64;
            let by = g.integers(100, 400) as f64;
            let th = g.uniform(-PI, PI);
            [ax, ay, bx, by, th]
        }
        ResetDistribution::DiffusionPolicyLegacy => {
            // RandomState accepts 0 ≤ seed < 2³²; larger seeds are folded to 32 bits.
            let mut rs = RandomState::new((seed & 0xFFFF_FFFF) as u32);
            let ax = rs.randint(50, 450) as f64;
            let ay = rs.randint(50, 450) as f64;
            let bx = rs.randint(100, 400) as f64;
            let by = rs.randint(100, 400) as f64;
            let th = rs.randn() * 2.0 * PI - PI;
            [ax, ay, bx, by, th]
        }
    }
}
