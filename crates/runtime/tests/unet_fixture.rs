//! The native U-Net against the reference's own output on the shared fixture
//! (`unet1d_small.{json,safetensors}`: diffusion_policy's ConditionalUnet1D, weights perturbed
//! away from their init), on every kernel path and backend, and with bf16 / int8 weights to
//! their looser bounds. The config is read from the fixture's JSON.
mod common;

use common::{fixture, kernel_paths, rel};
use diffpolicy_runtime::layers::PackOptions;
use diffpolicy_runtime::tensor::Seq;
use diffpolicy_runtime::unet1d::{ConditionalUnet1D, UnetConfig};
use diffpolicy_runtime::weights::Weights;
use diffpolicy_runtime::{Backend, Exec, Precision};

#[test]
fn unet_matches_the_reference_fixture_on_every_path_and_precision() {
    let json: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(fixture("unet1d_small.json")).unwrap()).unwrap();
    let cfg: UnetConfig = serde_json::from_value(json["config"].clone()).unwrap();
    let path = fixture("unet1d_small.safetensors");
    let bytes = std::fs::read(&path).unwrap();
    let (all, _) = Weights::from_safetensors(&bytes, &path).unwrap();
    let io = |k: &str| (all.shape(&format!("io.{k}")).unwrap().to_vec(), all.values(&format!("io.{k}")).unwrap());
    let ((ss, sample), (_, ts), (_, gc), (_, want)) = (io("sample"), io("timestep"), io("global_cond"), io("output"));
    let (b, t, da) = (ss[0], ss[1], ss[2]);
    let x = Seq::from_btc(&sample, b, t, da);
    let paths = kernel_paths();
    for (precision, tol) in [(Precision::F32, 1e-5), (Precision::Bf16, 3e-2), (Precision::Int8, 3e-2)] {
        for backend in [Backend::Native, Backend::GemmCrate] {
            if backend == Backend::GemmCrate && precision != Precision::F32 {
                continue;
            }
            let mut ws = Weights::from_safetensors(&bytes, &path).unwrap().0.subset("model");
            let net = ConditionalUnet1D::load(&mut ws, &cfg, PackOptions { precision, keep_plain: backend == Backend::GemmCrate }).unwrap();
            ws.finish().expect("every fixture weight is used");
            for &kp in &paths {
                for threads in [1, 2] {
                    let exec = Exec::new(threads, backend).with_path(kp);
                    let got = net.forward(&x, &ts, None, &gc, &exec).unwrap().to_btc();
                    let e = rel(&got, &want);
                    println!("{precision:?} {backend:?} {kp:?} threads {threads}: max|err|/max|ref| = {e:.3e}");
                    assert!(e < tol, "{precision:?} {backend:?} {kp:?} threads {threads}: {e:.3e} >= {tol}");
                }
            }
        }
    }
}

#[test]
fn a_network_with_a_layer_the_runtime_lacks_is_refused_by_name() {
    let json: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(fixture("unet1d_small.json")).unwrap()).unwrap();
    let cfg: UnetConfig = serde_json::from_value(json["config"].clone()).unwrap();
    let path = fixture("unet1d_small.safetensors");
    let bytes = std::fs::read(&path).unwrap();
    // A config with one level fewer leaves the last level's weights unused: refused, naming them.
    let mut short = cfg.clone();
    short.down_dims.pop();
    let mut ws = Weights::from_safetensors(&bytes, &path).unwrap().0.subset("model");
    let err = match ConditionalUnet1D::load(&mut ws, &short, PackOptions::default()) {
        Ok(_) => ws.finish().unwrap_err().to_string(),
        Err(e) => e.to_string(),
    };
    assert!(err.contains("model."), "{err}");
    // An unknown config field is refused rather than ignored.
    let mut v = json["config"].clone();
    v["attention_heads"] = 4.into();
    assert!(serde_json::from_value::<UnetConfig>(v).unwrap_err().to_string().contains("attention_heads"));
    let mut local = cfg;
    local.local_cond_dim = Some(3);
    let mut ws = Weights::from_safetensors(&bytes, &path).unwrap().0.subset("model");
    assert!(ConditionalUnet1D::load(&mut ws, &local, PackOptions::default()).unwrap_err().to_string().contains("local_cond_dim"));
}
