//! DP3's point-cloud encoder on the runtime against PyTorch's output
//! (`crates/core/tests/data/dp3_encoder.{safetensors,json}`, written by
//! `python/make_dp3_encoder_fixture.py` from DP3's `DP3Encoder`, xyz and xyzrgb), configs read
//! from the JSON, in f32 to 1e-5 on every kernel path.
mod common;

use std::path::PathBuf;

use common::{kernel_paths, rel};
use diffpolicy_runtime::layers::PackOptions;
use diffpolicy_runtime::point_cloud::{PointCloudConfig, PointCloudEncoder, PointNetConfig};
use diffpolicy_runtime::weights::Weights;
use diffpolicy_runtime::{Backend, Exec, Precision};

#[test]
fn dp3_encoder_matches_pytorch_on_every_path() {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../core/tests/data");
    let json: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dir.join("dp3_encoder.json")).unwrap()).unwrap();
    let path = dir.join("dp3_encoder.safetensors");
    let bytes = std::fs::read(&path).unwrap();
    let (all, _) = Weights::from_safetensors(&bytes, &path).unwrap();
    let ds = json["state_dim"].as_u64().unwrap() as usize;
    let configs = json["configs"].as_object().unwrap();
    assert!(configs.len() >= 2);
    for (name, c) in configs {
        let encoder: PointNetConfig = serde_json::from_value(c.clone()).unwrap();
        let io = |k: &str| (all.shape(&format!("{name}.io.{k}")).unwrap().to_vec(), all.values(&format!("{name}.io.{k}")).unwrap());
        let ((ps, points), (_, state), (_, want)) = (io("points"), io("state"), io("output"));
        let (b, n, ch) = (ps[0], ps[1], ps[2]);
        let cfg = PointCloudConfig { num_points: n, encoder };
        // One observation step per batch item: [state ‖ points].
        let obs: Vec<f32> = (0..b).flat_map(|bi| state[bi * ds..(bi + 1) * ds].iter().chain(&points[bi * n * ch..(bi + 1) * n * ch]).copied().collect::<Vec<_>>()).collect();
        for (precision, tol) in [(Precision::F32, 1e-5), (Precision::Bf16, 3e-2), (Precision::Int8, 5e-2)] {
            let mut ws = all.subset(&format!("{name}.params.obs_encoder"));
            let enc = PointCloudEncoder::load(&mut ws, &cfg, ds + n * ch, PackOptions { precision, keep_plain: false }).unwrap();
            ws.finish().expect("every fixture weight is used");
            assert_eq!(enc.feature_dim() * b, want.len());
            for &kp in &kernel_paths() {
                for threads in [1, 2] {
                    let got = enc.condition(&obs, b, 1, &Exec::new(threads, Backend::Native).with_path(kp)).unwrap();
                    let e = rel(&got, &want);
                    println!("{name} {precision:?} {kp:?} threads {threads}: {e:.3e}");
                    assert!(e < tol, "{name} {precision:?} {kp:?} threads {threads}: {e:.3e}");
                }
            }
            // The points' order does not matter (max-pool); a wrong width is refused.
            let mut rev = obs.clone();
            for bi in 0..b {
                let pts = &mut rev[bi * (ds + n * ch) + ds..(bi + 1) * (ds + n * ch)];
                let flipped: Vec<f32> = pts.chunks_exact(ch).rev().flatten().copied().collect();
                pts.copy_from_slice(&flipped);
            }
            let exec = Exec::new(1, Backend::Native);
            assert!(rel(&enc.condition(&rev, b, 1, &exec).unwrap(), &enc.condition(&obs, b, 1, &exec).unwrap()) < 1e-6);
            assert!(enc.condition(&obs[1..], b, 1, &exec).unwrap_err().to_string().contains("point-cloud"));
        }
    }
}
