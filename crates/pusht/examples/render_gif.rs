//! Writes a demo rollout GIF: episode 0 of the expert dataset (states, action targets) with the
//! coverage computed from the block pose by convex clipping (a local helper, so this example does
//! not depend on the env).
//!
//! `cargo run --release -p diffpolicy-pusht --example render_gif [out.gif] [episode] [size]`
use diffpolicy_pusht::geometry::{block_polygons, GOAL_POSE};
use diffpolicy_pusht::render::{write_rollout_gif_opts, FrameInfo, GifOptions};
use diffpolicy_replay_buffer::ReplayBuffer;

const SHARED: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../../shared");

fn area(p: &[[f64; 2]]) -> f64 {
    let n = p.len();
    (0..n)
        .map(|i| p[i][0] * p[(i + 1) % n][1] - p[(i + 1) % n][0] * p[i][1])
        .sum::<f64>()
        .abs()
        / 2.0
}

/// Sutherland–Hodgman clip of `subject` by convex `clip` (either orientation).
fn clip(subject: &[[f64; 2]], clip: &[[f64; 2]; 4]) -> Vec<[f64; 2]> {
    let orient = {
        let (a, b, c) = (clip[0], clip[1], clip[2]);
        ((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])).signum()
    };
    let mut out = subject.to_vec();
    for i in 0..4 {
        let (a, b) = (clip[i], clip[(i + 1) % 4]);
        let side =
            |p: [f64; 2]| orient * ((b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0]));
        let input = std::mem::take(&mut out);
        for j in 0..input.len() {
            let (p, q) = (input[j], input[(j + 1) % input.len()]);
            let (sp, sq) = (side(p), side(q));
            if sp >= 0.0 {
                out.push(p);
            }
            if (sp >= 0.0) != (sq >= 0.0) {
                let t = sp / (sp - sq);
                out.push([p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1])]);
            }
        }
        if out.is_empty() {
            break;
        }
    }
    out
}

fn coverage(pose: [f64; 3]) -> f64 {
    let goal = block_polygons(GOAL_POSE);
    let block = block_polygons(pose);
    let mut inter = 0.0;
    for g in &goal {
        for b in &block {
            let c = clip(b, g);
            if c.len() >= 3 {
                inter += area(&c);
            }
        }
    }
    inter / 6300.0
}

fn main() {
    let mut args = std::env::args().skip(1);
    let out = args.next().unwrap_or_else(|| "rollout.gif".into());
    let ep: usize = args.next().and_then(|s| s.parse().ok()).unwrap_or(0);
    let size: usize = args.next().and_then(|s| s.parse().ok()).unwrap_or(256);
    let rb = ReplayBuffer::open(format!("{SHARED}/data/pusht_expert_v0.zarr")).expect("dataset");
    let states: Vec<f32> = rb.read_episode("state", ep).expect("state");
    let actions: Vec<f32> = rb.read_episode("action", ep).expect("action");
    let frames: Vec<FrameInfo> = states
        .chunks_exact(5)
        .zip(actions.chunks_exact(2))
        .enumerate()
        .map(|(t, (s, a))| {
            let state = [
                s[0] as f64,
                s[1] as f64,
                s[2] as f64,
                s[3] as f64,
                s[4] as f64,
            ];
            FrameInfo {
                state,
                action: Some([a[0] as f64, a[1] as f64]),
                coverage: Some(coverage([state[2], state[3], state[4]])),
                label: Some(format!("t {t}")),
            }
        })
        .collect();
    let t0 = std::time::Instant::now();
    write_rollout_gif_opts(
        &out,
        &frames,
        GifOptions {
            fps: 10.0,
            size,
            repeat: true,
        },
    )
    .expect("gif");
    let bytes = std::fs::metadata(&out).map(|m| m.len()).unwrap_or(0);
    println!(
        "wrote {out}: {} frames, {size} px, {bytes} bytes, {:.2} s, final coverage {:.3}",
        frames.len(),
        t0.elapsed().as_secs_f64(),
        frames.last().and_then(|f| f.coverage).unwrap_or(0.0)
    );
}
