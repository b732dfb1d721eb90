//! Throughput of `VecPushT` on one core with `state` or `pixels` observations.
//!
//! Mirrors the reference measurement of docs/PUSHT.md §5 (random target actions, reset on success or
//! after 300 steps):
//! `cargo run --release -p diffpolicy-pusht --example bench_vec_env [n_envs] [steps] [state|pixels]`.
use diffpolicy_pusht::{EnvConfig, ObsType, VecPushT};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::time::Instant;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let n: usize = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(50);
    let steps: usize = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(2000);
    let pixels = args.get(3).is_some_and(|s| s == "pixels");
    let mut venv = VecPushT::new(n, EnvConfig::default());
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut next_seed = 0u64;
    let seeds: Vec<u64> = (0..n as u64).collect();
    next_seed += n as u64;
    if let Err(e) = venv.reset(&seeds) {
        eprintln!("{e}");
        return;
    }
    let mut env_steps = 0usize;
    let mut checksum = 0.0;
    let t0 = Instant::now();
    for _ in 0..steps {
        let obs = venv.state_obs();
        checksum += obs[0][2];
        if pixels {
            // The 96x96 frame of every env, as a pixel-observation policy would read it.
            match venv.observe(ObsType::Pixels) {
                Ok(frames) => checksum += frames.len() as f64,
                Err(e) => {
                    eprintln!("{e}");
                    return;
                }
            }
        }
        let actions: Vec<[f64; 2]> = (0..n).map(|_| [rng.gen_range(0.0..512.0), rng.gen_range(0.0..512.0)]).collect();
        match venv.step(&actions) {
            Ok(infos) => env_steps += infos.iter().filter(|i| i.is_some()).count(),
            Err(e) => {
                eprintln!("{e}");
                return;
            }
        }
        // Reset finished envs individually (single-env resets through the batch API).
        if venv.done().iter().any(|&d| d) {
            let mut reset_seeds = venv.seeds().to_vec();
            let done: Vec<bool> = venv.done().to_vec();
            for (i, d) in done.iter().enumerate() {
                if *d {
                    next_seed += 1;
                    reset_seeds[i] = next_seed;
                }
            }
            if let Err(e) = venv.reset_some(&done, &reset_seeds) {
                eprintln!("{e}");
                return;
            }
        }
    }
    let dt = t0.elapsed().as_secs_f64();
    let kind = if pixels { "pixels" } else { "state" };
    println!(
        "VecPushT n_envs={n} env_steps={env_steps} time={dt:.3}s -> {:.0} env steps/s ({kind} obs, 1 thread) [checksum {checksum:.3}]",
        env_steps as f64 / dt
    );
}
