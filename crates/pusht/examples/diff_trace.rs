//! Our side of `python/pusht_diff_record.py --trace SEED:FROM:TO`: the state and the solver's
//! arbiters after each substep FROM..=TO of a recorded episode, as JSON lines in the same layout.
//!
//!     cargo run --release -p diffpolicy-pusht --example diff_trace -- RECORDING.safetensors SEED FROM TO
use diffpolicy_pusht::differential::read_recording;
use diffpolicy_pusht::{EnvConfig, PushTEnv};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let [_, path, seed, lo, hi] = &args[..] else { return Err("usage: diff_trace RECORDING SEED FROM TO".into()) };
    let (seed, lo, hi): (u64, usize, usize) = (seed.parse()?, lo.parse()?, hi.parse()?);
    let rec = read_recording(path.as_ref())?.into_iter().find(|r| r.seed == seed).ok_or("seed not in the recording")?;
    let mut env = PushTEnv::new(EnvConfig { max_episode_steps: usize::MAX, ..Default::default() });
    env.reset(seed);
    let mut k = 0;
    'outer: for a in &rec.actions {
        for _ in 0..10 {
            env.substep(*a);
            k += 1;
            if (lo..=hi).contains(&k) {
                let s = env.raw_state();
                let v = env.space().block_velocity();
                let av = env.agent_velocity();
                let arbs: Vec<serde_json::Value> = env
                    .space()
                    .arbiters()
                    .iter()
                    .map(|r| {
                        let arb = &r.arbiter;
                        let contacts: Vec<serde_json::Value> = arb.contacts[..arb.count]
                            .iter()
                            .map(|c| serde_json::json!({"hash": c.hash, "jnAcc": c.jn_acc, "jBias": c.j_bias, "bias": c.bias, "nMass": c.n_mass, "r1": [c.r1.x, c.r1.y], "r2": [c.r2.x, c.r2.y]}))
                            .collect();
                        serde_json::json!({"pair": r.pair, "state": format!("{:?}", arb.state), "stamp": arb.stamp, "n": r.n, "contacts": contacts})
                    })
                    .collect();
                let (calls, reinserted) = env.space().broad_phase_trace();
                println!("{}", serde_json::json!({"substep": k, "tree": env.space().broad_phase_tree(), "calls": calls, "reinserted": reinserted, "state": [s[0], s[1], av[0], av[1], s[2], s[3], s[4], v[0], v[1], v[2]], "arbiters": arbs}));
            }
            if k >= hi {
                break 'outer;
            }
        }
        env.finish_step(0);
    }
    Ok(())
}
