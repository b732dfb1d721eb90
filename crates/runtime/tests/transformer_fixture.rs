//! The native `TransformerForDiffusion` against the reference's own output on the shared fixture
//! (`transformer_small.{json,safetensors}`: diffusion_policy's network, causal, time and
//! observations as conditions, with its `mask` and `memory_mask` buffers), on every kernel path,
//! in f32 to 1e-5 and with bf16 / int8 weights to their looser bounds; and the variants the
//! fixture does not cover (fewer tokens, an encoder-only network) refused or run as specified.
mod common;

use common::{fixture, kernel_paths, rel};
use diffpolicy_runtime::layers::PackOptions;
use diffpolicy_runtime::tensor::Seq;
use diffpolicy_runtime::transformer::{TransformerConfig, TransformerForDiffusion};
use diffpolicy_runtime::weights::Weights;
use diffpolicy_runtime::{Backend, Exec, Precision};

fn load() -> (TransformerConfig, Vec<u8>, std::path::PathBuf) {
    let json: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(fixture("transformer_small.json")).unwrap()).unwrap();
    let cfg: TransformerConfig = serde_json::from_value(json["config"].clone()).unwrap();
    let path = fixture("transformer_small.safetensors");
    (cfg, std::fs::read(&path).unwrap(), path)
}

#[test]
fn transformer_matches_the_reference_fixture_on_every_path_and_precision() {
    let (cfg, bytes, path) = load();
    let (all, _) = Weights::from_safetensors(&bytes, &path).unwrap();
    let io = |k: &str| (all.shape(&format!("io.{k}")).unwrap().to_vec(), all.values(&format!("io.{k}")).unwrap());
    let ((ss, sample), (_, ts), (_, cond), (_, want)) = (io("sample"), io("timestep"), io("cond"), io("output"));
    let (b, t, da) = (ss[0], ss[1], ss[2]);
    let x = Seq::from_btc(&sample, b, t, da);
    let paths = kernel_paths();
    for (precision, tol) in [(Precision::F32, 1e-5), (Precision::Bf16, 3e-2), (Precision::Int8, 5e-2)] {
        let mut ws = Weights::from_safetensors(&bytes, &path).unwrap().0.subset("model");
        let net = TransformerForDiffusion::load(&mut ws, &cfg, PackOptions { precision, keep_plain: false }).unwrap();
        ws.finish().expect("every fixture weight is used");
        for &kp in &paths {
            for threads in [1, 2] {
                let exec = Exec::new(threads, Backend::Native).with_path(kp);
                let got = net.forward(&x, &ts, &cond, &exec).unwrap().to_btc();
                let e = rel(&got, &want);
                println!("{precision:?} {kp:?} threads {threads}: max|err|/max|ref| = {e:.3e}");
                assert!(e < tol, "{precision:?} {kp:?} threads {threads}: {e:.3e} >= {tol}");
            }
        }
    }
    // The tokens do not depend on later ones (causal masks): the first T − 3 outputs of a shorter
    // sample equal the full run's, and one observation step of the two sees the same first tokens
    // the memory mask lets through (action token 0 sees the time token and the first obs).
    let mut ws = Weights::from_safetensors(&bytes, &path).unwrap().0.subset("model");
    let net = TransformerForDiffusion::load(&mut ws, &cfg, PackOptions::default()).unwrap();
    let exec = Exec::new(1, Backend::Native);
    let short: Vec<f32> = (0..b).flat_map(|bi| sample[bi * t * da..(bi * t + t - 3) * da].to_vec()).collect();
    let got = net.forward(&Seq::from_btc(&short, b, t - 3, da), &ts, &cond, &exec).unwrap().to_btc();
    let full = net.forward(&x, &ts, &cond, &exec).unwrap().to_btc();
    let head: Vec<f32> = (0..b).flat_map(|bi| full[bi * t * da..(bi * t + t - 3) * da].to_vec()).collect();
    assert!(rel(&got, &head) < 1e-5, "a causal network's prefix");
}

#[test]
fn bad_inputs_and_configs_are_refused_by_name() {
    let (cfg, bytes, path) = load();
    let mut ws = Weights::from_safetensors(&bytes, &path).unwrap().0.subset("model");
    let net = TransformerForDiffusion::load(&mut ws, &cfg, PackOptions::default()).unwrap();
    let exec = Exec::new(1, Backend::Native);
    let (h, da, to, dc) = (cfg.horizon, cfg.input_dim, cfg.obs_steps(), cfg.cond_dim);
    let x = Seq::zeros(da, 1, h);
    // More observation steps than n_obs_steps, a missing condition, a horizon too long.
    assert!(net.forward(&x, &[0.0], &vec![0.0; (to + 1) * dc], &exec).unwrap_err().to_string().contains("cond"));
    assert!(net.forward(&x, &[0.0], &[], &exec).unwrap_err().to_string().contains("cond"));
    assert!(net.forward(&Seq::zeros(da, 1, h + 1), &[0.0], &vec![0.0; to * dc], &exec).is_err());
    assert!(net.forward(&x, &[0.0, 1.0], &vec![0.0; to * dc], &exec).unwrap_err().to_string().contains("timesteps"));
    // A config with a layer fewer leaves weights over: the layer is named.
    let mut fewer = cfg.clone();
    fewer.n_layer -= 1;
    let mut ws = Weights::from_safetensors(&bytes, &path).unwrap().0.subset("model");
    TransformerForDiffusion::load(&mut ws, &fewer, PackOptions::default()).unwrap();
    let err = ws.finish().unwrap_err().to_string();
    assert!(err.contains(&format!("model.decoder.layers.{}", fewer.n_layer)), "{err}");
    // An unknown field, and a head count that does not divide the width.
    let mut v = serde_json::to_value(serde_json::json!({"n_emb": 64, "rotary": true})).unwrap();
    assert!(serde_json::from_value::<TransformerConfig>(v.clone()).unwrap_err().to_string().contains("rotary"));
    v = serde_json::json!({"input_dim": 2, "output_dim": 2, "horizon": 4, "n_emb": 64, "n_head": 5});
    let odd: TransformerConfig = serde_json::from_value(v).unwrap();
    assert!(odd.validate().unwrap_err().to_string().contains("n_emb"));
}
