//! DP3's point-cloud encoder against PyTorch: `tests/data/dp3_encoder.{safetensors,json}`,
//! written by `python/make_dp3_encoder_fixture.py` (DP3's `DP3Encoder` with the xyz and xyzrgb
//! PointNets, restated layer for layer with DP3's state-dict names). The weights load by name,
//! with nothing missing or left over, and the outputs match.
use std::collections::BTreeMap;

use diffpolicy::fixtures::{check_close, tol};
use diffpolicy::nn::{load_into, read_safetensors, Dp3Encoder, PointNetConfig};
use tch::{nn::VarStore, Device};

#[derive(serde::Deserialize)]
struct Fixture {
    state_dim: i64,
    configs: BTreeMap<String, PointNetConfig>,
}

#[test]
fn dp3_encoder_matches_pytorch() {
    let dir = std::path::PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").unwrap_or_else(|_| env!("CARGO_MANIFEST_DIR").to_string())).join("tests/data");
    let t = read_safetensors(&dir.join("dp3_encoder.safetensors")).expect("tests/data/dp3_encoder.safetensors");
    let meta: Fixture = serde_json::from_str(&std::fs::read_to_string(dir.join("dp3_encoder.json")).expect("tests/data/dp3_encoder.json")).expect("fixture JSON");
    assert_eq!(meta.configs.len(), 2);
    for (name, cfg) in &meta.configs {
        let mut vs = VarStore::new(Device::Cpu);
        let enc = Dp3Encoder::new(&(vs.root() / "obs_encoder"), cfg, meta.state_dim).unwrap();
        let params: BTreeMap<String, tch::Tensor> = t.iter().filter_map(|(k, v)| k.strip_prefix(&format!("{name}.params.")).map(|s| (s.to_string(), v.shallow_clone()))).collect();
        let report = load_into(&mut vs, &params, "").unwrap_or_else(|e| panic!("{name}: {e}"));
        assert_eq!(report.loaded, params.len(), "{name}");
        let y = enc.forward(&t[&format!("{name}.io.points")], &t[&format!("{name}.io.state")]).unwrap();
        let want = &t[&format!("{name}.io.output")];
        check_close(&format!("dp3 encoder {name}"), &y, want, tol::FORWARD).unwrap();
    }
}
