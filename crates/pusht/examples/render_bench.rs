//! Renders/s of the Push-T pixel observation on one core (docs/PUSHT.md §5: the Python reference does
//! 246 env steps/s with pixels, of which the 512-px render + resize is 2.9 ms).
//!
//! `cargo run --release -p diffpolicy-pusht --example render_bench [seconds]`
//!
//! States: the 80 random-walk fixture states that have reference frames, cycled.
use std::time::Instant;

use diffpolicy_pusht::render::{render_obs_96, Renderer, OBS_BYTES};
use safetensors::SafeTensors;

const SHARED: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../../shared");

fn states() -> Vec<[f64; 5]> {
    let path = format!("{SHARED}/fixtures/pusht_random_walks.safetensors");
    let bytes = std::fs::read(&path).unwrap_or_else(|e| panic!("{path}: {e}"));
    let st = SafeTensors::deserialize(&bytes).expect("safetensors");
    let mut out = Vec::new();
    for ep in 0..20 {
        let t = st.tensor(&format!("ep{ep}.states")).expect("states");
        let v: Vec<f64> = t
            .data()
            .chunks_exact(8)
            .map(|b| f64::from_le_bytes(b.try_into().unwrap()))
            .collect();
        for s in v.chunks_exact(5) {
            out.push([s[0], s[1], s[2], s[3], s[4]]);
        }
    }
    out
}

fn bench(name: &str, secs: f64, mut f: impl FnMut(usize)) {
    // Warm up.
    for i in 0..200 {
        f(i);
    }
    let t0 = Instant::now();
    let mut n = 0usize;
    while t0.elapsed().as_secs_f64() < secs {
        for _ in 0..100 {
            f(n);
            n += 1;
        }
    }
    let dt = t0.elapsed().as_secs_f64();
    println!(
        "{name:<28} {:>9.0} /s   ({:.1} µs each, {n} in {dt:.2} s)",
        n as f64 / dt,
        dt / n as f64 * 1e6
    );
}

fn main() {
    let secs: f64 = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(3.0);
    let states = states();
    let mut r = Renderer::new();
    let mut obs = vec![0u8; OBS_BYTES];
    let mut checksum = 0u64;
    bench("render_obs_96 (512 + resize)", secs, |i| {
        r.render_obs_96_into(&states[i % states.len()], &mut obs);
        checksum = checksum.wrapping_add(obs[i % OBS_BYTES] as u64);
    });
    bench("render_obs_96 one-shot fn", secs, |i| {
        let o = render_obs_96(&states[i % states.len()]);
        checksum = checksum.wrapping_add(o[i % OBS_BYTES] as u64);
    });
    bench("render_512 only", secs, |i| {
        let c = r.render_512(&states[i % states.len()]);
        checksum = checksum.wrapping_add(c.data()[i % 1000] as u64);
    });
    let img = r.render_512(&states[0]).data().to_vec();
    let mut r2 = Renderer::new();
    bench("resize 512->96 only", secs, |i| {
        r2.resize_512_to_96(&img, &mut obs);
        checksum = checksum.wrapping_add(obs[i % OBS_BYTES] as u64);
    });
    println!("(checksum {checksum})");
}
