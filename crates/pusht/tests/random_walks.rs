//! Fidelity against the 20 reference random-walk episodes (pymunk 6.11 float64 states).
//!
//! Each episode is replayed from `states[0]` with all velocities zero. Target (issue #3): at least
//! 95% of steps within 0.5 px (block position) and 0.01 rad (block angle), and every final block
//! pose within 5 px. Also: coverage and reward after each step match the fixture to 1e-6 when
//! computed from the fixture's own states.
#![allow(clippy::needless_range_loop)]
mod common;
use common::*;
use diffpolicy_pusht::coverage::{coverage, reward};
use diffpolicy_pusht::replay::replay_actions;

#[test]
fn random_walks_match_pymunk() {
    let eps = load_walks();
    let mut pos_err = Vec::new();
    let mut ang_err = Vec::new();
    let mut within = 0usize;
    let mut total = 0usize;
    let mut worst_final: f64 = 0.0;
    for (e, ep) in eps.iter().enumerate() {
        let (states, _cov) = replay_actions(ep.states[0], &ep.actions);
        let mut ep_max: f64 = 0.0;
        for (t, (ours, refs)) in states.iter().zip(&ep.states).enumerate().skip(1) {
            let dp = ((ours[2] - refs[2]).powi(2) + (ours[3] - refs[3]).powi(2)).sqrt();
            let da = angle_diff(ours[4], refs[4]).abs();
            let dagent = ((ours[0] - refs[0]).powi(2) + (ours[1] - refs[1]).powi(2)).sqrt();
            assert!(dagent < 1e-6, "ep{e} step {t}: agent differs by {dagent}");
            pos_err.push(dp);
            ang_err.push(da);
            total += 1;
            if dp <= 0.5 && da <= 0.01 {
                within += 1;
            }
            ep_max = ep_max.max(dp);
        }
        let last = states.len() - 1;
        let fdp = ((states[last][2] - ep.states[last][2]).powi(2) + (states[last][3] - ep.states[last][3]).powi(2)).sqrt();
        worst_final = worst_final.max(fdp);
        println!("ep{e}: max block err {ep_max:.3e} px, final {fdp:.3e} px");
    }
    let frac = within as f64 / total as f64;
    let pmax = pos_err.iter().copied().fold(0.0, f64::max);
    let amax = ang_err.iter().copied().fold(0.0, f64::max);
    println!(
        "RANDOM-WALKS steps={total} within(0.5px,0.01rad)={within} ({:.2}%) pos median={:.3e} max={:.3e} px; angle median={:.3e} max={:.3e} rad; worst final={:.3e} px",
        100.0 * frac,
        median(&pos_err),
        pmax,
        median(&ang_err),
        amax,
        worst_final
    );
    assert!(frac >= 0.95, "only {:.2}% of steps within tolerance", 100.0 * frac);
    assert!(worst_final <= 5.0, "a final block pose is {worst_final} px off");
}

#[test]
fn coverage_matches_fixture() {
    let eps = load_walks();
    let mut worst: f64 = 0.0;
    for ep in &eps {
        for (t, &c) in ep.coverage.iter().enumerate() {
            let s = ep.states[t + 1];
            let ours = coverage([s[2], s[3], s[4]]);
            worst = worst.max((ours - c).abs());
            assert!((ours - c).abs() < 1e-6, "coverage {ours} vs {c}");
            assert!((reward(ours) - ep.reward[t]).abs() < 1e-6);
        }
    }
    println!("COVERAGE worst abs diff {worst:.3e}");
}

/// Stronger than the protocol: starting from `reset(seed)` itself (so the reset step's
/// contact history and block velocity are reproduced too), every fixture state is matched.
#[test]
fn random_walks_from_reset_match_exactly() {
    let eps = load_walks();
    let mut env = diffpolicy_pusht::PushTEnv::default();
    let mut worst: f64 = 0.0;
    let mut worst_cov: f64 = 0.0;
    for (seed, ep) in eps.iter().enumerate() {
        env.reset(seed as u64);
        for (t, a) in ep.actions.iter().enumerate() {
            let info = env.step(*a);
            let s = env.raw_state();
            for k in 0..5 {
                worst = worst.max((s[k] - ep.states[t + 1][k]).abs());
            }
            worst_cov = worst_cov.max((info.coverage - ep.coverage[t]).abs());
        }
    }
    println!("RANDOM-WALKS-FROM-RESET worst state abs diff {worst:.3e}, worst coverage diff {worst_cov:.3e}");
    assert!(worst < 1e-6, "{worst}");
    assert!(worst_cov < 1e-6, "{worst_cov}");
}
