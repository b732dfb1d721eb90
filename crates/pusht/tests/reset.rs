//! `reset(seed)` reproduces the reference initial states, and the numpy RNG ports are bit-exact.
//!
//! Expected values were produced with numpy 2.4.6 (`np.random.default_rng(s)`,
//! `np.random.RandomState(s)`) and are checked here exactly.
#![allow(clippy::needless_range_loop)]
mod common;
use common::*;
use diffpolicy_pusht::numpy_rng::{Generator, Pcg64, RandomState, SeedSequence};
use diffpolicy_pusht::reset::{draw_initial_state, ResetDistribution};
use diffpolicy_pusht::{EnvConfig, PushTEnv};

#[test]
fn reset_matches_fixture_first_states() {
    let walks = load_walks();
    let mut env = PushTEnv::default();
    let mut worst: f64 = 0.0;
    for (seed, ep) in walks.iter().enumerate() {
        let s = env.reset(seed as u64);
        for k in 0..5 {
            let d = (s[k] - ep.states[0][k]).abs();
            worst = worst.max(d);
            assert!(d <= 1e-9, "seed {seed}: component {k}: {} vs {}", s[k], ep.states[0][k]);
        }
    }
    println!("RESET worst abs diff over 20 seeds: {worst:.3e}");
}

#[test]
fn seed_sequence_and_pcg64_match_numpy() {
    assert_eq!(SeedSequence::new(7).generate_state_u32(4), vec![2083679832, 3939563265, 4185785210, 142198000]);
    let mut g = Pcg64::from_seed(7);
    assert_eq!([g.next_u64(), g.next_u64(), g.next_u64()], [11530976094092348043, 16550673365885938325, 14308875409591826786]);
}

#[test]
fn generator_draws_match_numpy() {
    let cases: [(u64, [i64; 4], f64); 5] = [
        (0, [390, 304, 253, 180], -2.8841484100105235),
        (1, [239, 254, 326, 385], -2.2358110930610913),
        (42, [85, 359, 296, 231], 2.2531371815723604),
        (12345, [329, 140, 336, 195], 1.8684022723757732),
        (4294967301, [102, 359, 333, 241], 1.2307525015356537),
    ];
    for (seed, ints, ang) in cases {
        let mut g = Generator::new(seed);
        let got = [g.integers(50, 450), g.integers(50, 450), g.integers(100, 400), g.integers(100, 400)];
        assert_eq!(got, ints, "seed {seed}");
        assert_eq!(g.uniform(-std::f64::consts::PI, std::f64::consts::PI), ang, "seed {seed}");
        let d = draw_initial_state(ResetDistribution::GymPushT, seed);
        assert_eq!(d, [ints[0] as f64, ints[1] as f64, ints[2] as f64, ints[3] as f64, ang]);
    }
}

#[test]
fn legacy_random_state_draws_match_numpy() {
    let cases: [(u32, [i64; 4], f64, f64, f64); 4] = [
        (0, [222, 97, 217, 292], 3.0079994677219553, 2.240893199201458, 1.8675579901499675),
        (1, [87, 285, 172, 355], -6.595749753457083, -1.4028727151691185, 1.582752300825677),
        (42, [152, 398, 370, 206], -0.16423722535645258, 1.368450123265755, -0.9168268438183719),
        (12345, [335, 179, 134, 129], -3.451497110461592, 0.5911299145889855, -0.20009922025819843),
    ];
    for (seed, ints, ang, n2, n3) in cases {
        let d = draw_initial_state(ResetDistribution::DiffusionPolicyLegacy, seed as u64);
        assert_eq!(d, [ints[0] as f64, ints[1] as f64, ints[2] as f64, ints[3] as f64, ang], "seed {seed}");
        let mut rs = RandomState::new(seed);
        let got = [rs.randint(50, 450), rs.randint(50, 450), rs.randint(100, 400), rs.randint(100, 400)];
        assert_eq!(got, ints);
        assert_eq!(rs.randn() * 2.0 * std::f64::consts::PI - std::f64::consts::PI, ang);
        // The second and third Gaussian: cached value, then a fresh pair.
        assert_eq!(rs.randn(), n2);
        assert_eq!(rs.randn(), n3);
    }
}

#[test]
fn legacy_reset_runs() {
    let mut env = PushTEnv::new(EnvConfig { reset_distribution: ResetDistribution::DiffusionPolicyLegacy, ..Default::default() });
    let s = env.reset(0);
    assert_eq!([s[0], s[1]], [222.0, 97.0]);
}
