//! Debug tool: per-substep trace of a random-walk fixture episode (JSON lines on stdout), to
//! diff against a pymunk trace. Usage: `trace_walk <episode> [n_steps]`.
use diffpolicy_pusht::env::{K_P, K_V, SUBSTEPS};
use diffpolicy_pusht::physics::{Space, DT};
use safetensors::SafeTensors;

fn f64s(st: &SafeTensors, key: &str) -> Vec<f64> {
    match st.tensor(key) {
        Ok(t) => t.data().chunks_exact(8).map(|c| f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]])).collect(),
        Err(e) => panic!("{key}: {e}"),
    }
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let ep: usize = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(0);
    let n: usize = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(usize::MAX);
    let path = std::env::var("DIFFPOLICY_SHARED").unwrap_or_else(|_| "../shared".into()) + "/fixtures/pusht_random_walks.safetensors";
    let bytes = std::fs::read(&path).unwrap_or_else(|e| panic!("{path}: {e}"));
    let st = SafeTensors::deserialize(&bytes).unwrap_or_else(|e| panic!("{e}"));
    let s = f64s(&st, &format!("ep{ep}.states"));
    let a = f64s(&st, &format!("ep{ep}.actions"));
    let mut sp = Space::new();
    sp.clear_dynamics();
    sp.set_agent_position([s[0], s[1]]);
    sp.set_block_pose([s[2], s[3]], s[4]);
    for (t, act) in a.chunks_exact(2).enumerate().take(n) {
        for k in 0..SUBSTEPS {
            let p = sp.agent_position();
            let v = sp.agent_velocity();
            let ax = K_P * (act[0] - p[0]) + K_V * (0.0 - v[0]);
            let ay = K_P * (act[1] - p[1]) + K_V * (0.0 - v[1]);
            sp.set_agent_velocity([v[0] + ax * DT, v[1] + ay * DT]);
            sp.step(DT);
            let b = sp.block_pose();
            let bv = sp.block_velocity();
            let arbs: Vec<String> = sp
                .arbiters()
                .iter()
                .map(|r| format!("{{\"pair\":{},\"n\":[{:e},{:e}],\"count\":{},\"jn\":[{:e},{:e}]}}", r.pair, r.n[0], r.n[1], r.count, r.jn[0], r.jn[1]))
                .collect();
            println!(
                "{{\"t\":{t},\"k\":{k},\"p\":[{:e},{:e}],\"a\":{:e},\"v\":[{:e},{:e}],\"w\":{:e},\"arbs\":[{}]}}",
                b[0], b[1], b[2], bv[0], bv[1], bv[2], arbs.join(",")
            );
        }
    }
}
