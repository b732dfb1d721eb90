//! Fidelity study: compares renders with the reference frames for each shape order and vertical
//! rounding variant (the defaults are `BlockAgentWalls` + `Simd`, the only bit-exact pair).
//!
//! `cargo run --release -p diffpolicy-pusht --example render_compare`
use diffpolicy_pusht::render::{pixel_diff, PixelDiff};
use diffpolicy_pusht::render::{DrawOrder, Renderer, VerticalRounding, OBS_BYTES};
use safetensors::SafeTensors;

const SHARED: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../../shared");

fn load_png(name: &str) -> Vec<u8> {
    let p = format!("{SHARED}/data/{name}");
    image::open(&p)
        .unwrap_or_else(|e| panic!("{p}: {e}"))
        .to_rgb8()
        .into_raw()
}


fn f64s(t: &safetensors::tensor::TensorView<'_>) -> Vec<f64> {
    t.data()
        .chunks_exact(8)
        .map(|b| f64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]))
        .collect()
}

fn main() {
    let path = format!("{SHARED}/fixtures/pusht_random_walks.safetensors");
    let bytes = std::fs::read(&path).unwrap_or_else(|e| panic!("{path}: {e}"));
    let st = SafeTensors::deserialize(&bytes).expect("fixture is not safetensors");
    let s3 = f64s(&st.tensor("ep3.states").expect("ep3.states"));
    let seed3 = [s3[0], s3[1], s3[2], s3[3], s3[4]];
    println!("seed-3 state {seed3:?}");
    let ref512 = load_png("sample_frame_512.png");
    let ref96 = load_png("sample_frame_96.png");
    for order in [DrawOrder::BlockAgentWalls, DrawOrder::WallsAgentBlock] {
        for rounding in [VerticalRounding::Simd, VerticalRounding::Scalar] {
            let mut r = Renderer::with_options(order, rounding);
            let PixelDiff { mad: m, max: mx, pixels: n } = pixel_diff(r.render_512(&seed3).data(), &ref512);
            let mut o96 = vec![0u8; OBS_BYTES];
            r.resize_512_to_96(&ref512, &mut o96);
            let PixelDiff { mad: rm, max: rmx, pixels: rn } = pixel_diff(&o96, &ref96);
            let PixelDiff { mad: om, max: omx, pixels: on } = pixel_diff(&r.render_obs_96(&seed3), &ref96);
            println!(
                "{order:?}/{rounding:?}: sample512 MAD {m:.5} max {mx} px {n} | resize(ref512) MAD {rm:.5} max {rmx} px {rn} | sample96 MAD {om:.5} max {omx} px {on}"
            );
            let (mut tot, mut mxall, mut nexact, mut nfr) = (0.0, 0u8, 0, 0);
            for ep in 0..20 {
                let sv = f64s(&st.tensor(&format!("ep{ep}.states")).expect("states"));
                let fi = st
                    .tensor(&format!("ep{ep}.frame_index"))
                    .expect("frame_index");
                let frames = st.tensor(&format!("ep{ep}.frames")).expect("frames");
                for (j, k) in fi.data().chunks_exact(8).enumerate() {
                    let k = i64::from_le_bytes([k[0], k[1], k[2], k[3], k[4], k[5], k[6], k[7]])
                        as usize;
                    let s = [
                        sv[5 * k],
                        sv[5 * k + 1],
                        sv[5 * k + 2],
                        sv[5 * k + 3],
                        sv[5 * k + 4],
                    ];
                    let PixelDiff { mad: m, max: mx, .. } = pixel_diff(
                        &r.render_obs_96(&s),
                        &frames.data()[j * OBS_BYTES..(j + 1) * OBS_BYTES],
                    );
                    tot += m;
                    mxall = mxall.max(mx);
                    nexact += (mx == 0) as usize;
                    nfr += 1;
                }
            }
            println!(
                "    fixture: {nfr} frames, mean MAD {:.5}, max {mxall}, bit-exact {nexact}",
                tot / nfr as f64
            );
        }
    }
}
