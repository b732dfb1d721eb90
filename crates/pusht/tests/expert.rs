//! The scripted expert succeeds in our environment. Target (issue #3): ≥ 95% over 100 seeds.
mod common;
use diffpolicy_pusht::env::PushTEnv;
use diffpolicy_pusht::expert::{run_episode, PushTExpert};

#[test]
fn expert_success_rate_over_100_seeds() {
    let mut env = PushTEnv::default();
    let mut ex = PushTExpert::new(12345);
    assert_eq!(ex.n_candidates(), 76, "the reference samples 76 candidate contacts");
    let t0 = std::time::Instant::now();
    let mut ok = 0;
    let mut steps = 0;
    let mut cov = 0.0;
    let mut failed = Vec::new();
    for seed in 0..100u64 {
        let r = run_episode(&mut env, &mut ex, seed, 300);
        if r.success {
            ok += 1;
            steps += r.steps;
        } else {
            failed.push(seed);
        }
        cov += r.final_coverage;
    }
    println!(
        "EXPERT success {ok}/100, mean final coverage {:.3}, mean steps (successes) {:.1}, failed seeds {failed:?}, {:.2} s",
        cov / 100.0,
        steps as f64 / ok.max(1) as f64,
        t0.elapsed().as_secs_f64()
    );
    assert!(ok >= 95, "expert succeeded on only {ok}/100 seeds");
}

#[test]
fn expert_is_multimodal_and_deterministic() {
    let mut env = PushTEnv::default();
    let mut a = PushTExpert::new(1);
    let mut b = PushTExpert::new(1);
    let ra = run_episode(&mut env, &mut a, 3, 300);
    let rb = run_episode(&mut env, &mut b, 3, 300);
    assert_eq!(ra, rb, "same expert seed, same env seed: same episode");
    // Different expert seeds give different trajectories on at least one of a few env seeds.
    let mut differ = false;
    for s in 0..5 {
        let mut x = PushTExpert::new(10);
        let mut y = PushTExpert::new(11);
        if run_episode(&mut env, &mut x, s, 300) != run_episode(&mut env, &mut y, s, 300) {
            differ = true;
        }
    }
    assert!(differ, "expert noise has no effect");
}
