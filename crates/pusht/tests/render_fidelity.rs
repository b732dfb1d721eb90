//! Fidelity of the Push-T renderer against reference frames (docs/PUSHT.md §4 "Rendering" targets):
//! mean absolute difference (MAD, over all 96·96·3 values) under 2 intensity levels, with the
//! hope of under 1.
//!
//! - `sample_frame_{512,96}.png`: reference renders of the seed-3 reset state;
//! - the random-walk fixture's 80 frames, rendered from float64 states;
//! - the expert dataset's `data/img`, rendered from its float32 `data/state`.
//!
//! Besides the targets, each test asserts a regression guard near the measured level (the sample
//! frames are bit-exact; the remaining differences elsewhere are single 96-px pixels where the
//! reference also draws Chipmunk's collision points, which a 5-d state cannot reproduce).
use diffpolicy_pusht::render::{pixel_diff, PixelDiff};
use diffpolicy_pusht::render::{Renderer, OBS_BYTES};
use diffpolicy_replay_buffer::ReplayBuffer;
use safetensors::SafeTensors;

mod common;
/// The brief's target.
const TARGET_MAD: f64 = 2.0;
/// docs/PUSHT.md §4's hope.
const HOPED_MAD: f64 = 1.0;

fn load_png(name: &str) -> Vec<u8> {
    let p = common::shared_dir().join("data").join(name);
    image::open(&p)
        .unwrap_or_else(|e| panic!("{}: {e}", p.display()))
        .to_rgb8()
        .into_raw()
}


fn f64s(t: &safetensors::tensor::TensorView<'_>) -> Vec<f64> {
    t.data()
        .chunks_exact(8)
        .map(|b| f64::from_le_bytes(b.try_into().unwrap()))
        .collect()
}

fn fixture() -> Vec<u8> {
    std::fs::read(common::fixture_path()).expect("fixture")
}

fn seed3_state() -> [f64; 5] {
    let bytes = fixture();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let s = f64s(&st.tensor("ep3.states").unwrap());
    [s[0], s[1], s[2], s[3], s[4]]
}

#[test]
fn seed3_state_is_the_datasets_episode_3_start() {
    let s = seed3_state();
    let rb = ReplayBuffer::open(common::dataset_path()).unwrap();
    let r = rb.episode_range(3).unwrap();
    let z: Vec<f32> = rb.read_rows("data/state", r.start..r.start + 1).unwrap();
    for k in 0..5 {
        assert!(
            (z[k] as f64 - s[k]).abs() < 1e-4,
            "{k}: {} vs {}",
            z[k],
            s[k]
        );
    }
}

#[test]
fn sample_frame_512_matches() {
    let mut r = Renderer::new();
    let img = r.render_512(&seed3_state()).data().to_vec();
    let PixelDiff { mad, max: mx, pixels: n } = pixel_diff(&img, &load_png("sample_frame_512.png"));
    println!("sample_frame_512: MAD {mad:.6} max {mx} differing pixels {n}");
    assert!(mad < TARGET_MAD, "MAD {mad}");
    assert!(mad < HOPED_MAD, "MAD {mad}");
    assert_eq!(n, 0, "regression guard: the 512-px sample is bit-exact");
}

#[test]
fn sample_frame_96_matches() {
    let mut r = Renderer::new();
    // The resize alone, on the reference 512-px frame.
    let mut out = vec![0u8; OBS_BYTES];
    r.resize_512_to_96(&load_png("sample_frame_512.png"), &mut out);
    let ref96 = load_png("sample_frame_96.png");
    let PixelDiff { mad: rmad, max: rmx, pixels: rn } = pixel_diff(&out, &ref96);
    println!("resize(sample_512) vs sample_96: MAD {rmad:.6} max {rmx} differing pixels {rn}");
    let obs = r.render_obs_96(&seed3_state());
    let PixelDiff { mad, max: mx, pixels: n } = pixel_diff(&obs, &ref96);
    println!("render_obs_96(seed 3) vs sample_96: MAD {mad:.6} max {mx} differing pixels {n}");
    assert!(rmad < HOPED_MAD && mad < HOPED_MAD);
    assert_eq!(
        (rn, n),
        (0, 0),
        "regression guard: cv2's resize and the 96-px sample are bit-exact"
    );
}

#[test]
fn fixture_frames_match() {
    let bytes = fixture();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let mut r = Renderer::new();
    let (mut total, mut worst, mut exact, mut n_frames) = (0.0, 0.0f64, 0, 0);
    for ep in 0..20 {
        let states = f64s(&st.tensor(&format!("ep{ep}.states")).unwrap());
        let idx: Vec<i64> = st
            .tensor(&format!("ep{ep}.frame_index"))
            .unwrap()
            .data()
            .chunks_exact(8)
            .map(|b| i64::from_le_bytes(b.try_into().unwrap()))
            .collect();
        let frames = st.tensor(&format!("ep{ep}.frames")).unwrap();
        for (j, &k) in idx.iter().enumerate() {
            let k = k as usize;
            let s = [
                states[5 * k],
                states[5 * k + 1],
                states[5 * k + 2],
                states[5 * k + 3],
                states[5 * k + 4],
            ];
            let obs = r.render_obs_96(&s);
            let PixelDiff { mad, max: mx, .. } = pixel_diff(&obs, &frames.data()[j * OBS_BYTES..(j + 1) * OBS_BYTES]);
            total += mad;
            worst = worst.max(mad);
            exact += (mx == 0) as usize;
            n_frames += 1;
        }
    }
    let mean = total / n_frames as f64;
    println!("fixture: {n_frames} frames, mean MAD {mean:.6}, worst frame MAD {worst:.6}, bit-exact frames {exact}");
    assert!(
        mean < TARGET_MAD && worst < TARGET_MAD,
        "mean {mean} worst {worst}"
    );
    assert!(mean < HOPED_MAD, "mean {mean}");
    // Regression guard (measured: mean 0.00069, 69/80 bit-exact).
    assert!(mean < 0.005 && exact >= 60, "mean {mean}, exact {exact}");
}

#[test]
fn dataset_frames_match() {
    let rb = ReplayBuffer::open(common::dataset_path()).unwrap();
    let states: Vec<f32> = rb.read("data/state").unwrap();
    let imgs: Vec<u8> = rb.read("data/img").unwrap();
    let n = rb.n_steps();
    let mut r = Renderer::new();
    let mut obs = vec![0u8; OBS_BYTES];
    let (mut total, mut worst, mut exact) = (0.0, (0.0f64, 0usize), 0);
    for i in 0..n {
        let s: [f64; 5] = std::array::from_fn(|k| states[5 * i + k] as f64);
        r.render_obs_96_into(&s, &mut obs);
        let PixelDiff { mad, max: mx, .. } = pixel_diff(&obs, &imgs[i * OBS_BYTES..(i + 1) * OBS_BYTES]);
        total += mad;
        if mad > worst.0 {
            worst = (mad, i);
        }
        exact += (mx == 0) as usize;
    }
    let mean = total / n as f64;
    println!(
        "dataset: {n} frames, mean MAD {mean:.6}, worst frame MAD {:.6} (step {}), bit-exact frames {exact}",
        worst.0, worst.1
    );
    assert!(mean < TARGET_MAD, "mean {mean}");
    assert!(mean < HOPED_MAD, "mean {mean}");
    assert!(worst.0 < TARGET_MAD, "worst {worst:?}");
    // Regression guard (measured: mean 0.00069, 14583/17913 bit-exact, worst 0.0195).
    assert!(
        mean < 0.005 && exact >= 14000 && worst.0 < 0.1,
        "mean {mean}, exact {exact}, worst {worst:?}"
    );
}
