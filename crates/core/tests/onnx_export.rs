//! `export --format onnx`: the exported U-Net, run in onnxruntime (the project's venv,
//! `python/run_onnx.py`, after `onnx.checker`) and in tract, gives tch's network output to 1e-5 relative on
//! the stored checkpoints of every kind it exports, and on a three-level network without FiLM
//! scale, and for visuomotor policies with their image encoders in the graph; the sidecar holds
//! the windows, normalizer and scheduler; the transformer (its condition tokens, encoder MLP or
//! layers, causal masks) likewise in onnxruntime; what it cannot export is refused by name.
mod common;

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use diffpolicy::config::RunConfig;
use diffpolicy::fixtures::{check_close_f32, tol};
use diffpolicy::interop::diffusion_policy::python_interpreter;
use diffpolicy::onnx::tract::TractUnet;
use diffpolicy::policy::consistency::ConsistencyPolicy;
use diffpolicy::runtime::checkpoint::Checkpoint;
use diffpolicy::train::saved;
use tch::{Kind, Tensor};

fn data(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data/checkpoints_v1").join(name)
}

fn values(n: usize, seed: usize, amp: f32) -> Vec<f32> {
    (0..n).map(|i| (((i * 37 + seed * 101) % 23) as f32 / 11.0 - 1.0) * amp).collect()
}

/// Runs the graph in onnxruntime on `inputs`, returning its `output`.
fn run_onnxruntime(model: &Path, inputs: &[(&str, Vec<usize>, Vec<f32>)], dir: &Path) -> Vec<f32> {
    let tensors: HashMap<String, Tensor> =
        inputs.iter().map(|(n, shape, v)| (n.to_string(), Tensor::from_slice(v).reshape(shape.iter().map(|&d| d as i64).collect::<Vec<_>>()))).collect();
    let (inp, out) = (dir.join("inputs.safetensors"), dir.join("outputs.safetensors"));
    Tensor::write_safetensors(&tensors.iter().map(|(k, v)| (k.clone(), v.shallow_clone())).collect::<Vec<_>>(), &inp).unwrap();
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../python/run_onnx.py");
    let res = Command::new(python_interpreter()).arg(&script).arg(model).arg(&inp).arg(&out).output().expect("python runs");
    assert!(res.status.success(), "{} failed: {}", script.display(), String::from_utf8_lossy(&res.stderr));
    let outs = Tensor::read_safetensors(&out).unwrap();
    let (_, y) = outs.into_iter().find(|(n, _)| n == "output").expect("an `output` tensor");
    Vec::<f32>::try_from(&y.flatten(0, -1)).unwrap()
}

/// Exports `ckpt`, runs it in onnxruntime and in tch on the same inputs, and compares.
fn check(label: &str, ckpt: &Path) {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("onnx");
    let exported = diffpolicy::onnx::export(ckpt, &out, true).unwrap_or_else(|e| panic!("{label}: {e}"));
    let side: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&exported.sidecar).unwrap()).unwrap();
    let (policy, cfg, _) = saved::load_policy(ckpt, true).unwrap();
    assert_eq!(side["ema"].as_bool(), Some(cfg.train.use_ema), "{label}: the EMA weights are the ones exported");
    let get = |k: &str| side[k].as_u64().unwrap_or_else(|| panic!("{label}: sidecar field {k}")) as usize;
    let (h, to, d, da) = (get("horizon"), get("n_obs_steps"), get("obs_dim"), get("action_dim"));
    assert_eq!(side["normalizer"]["obs"]["scale"].as_array().map(|a| a.len()), Some(d), "{label}: the normalizer is in the sidecar");
    let b = 3usize;
    let x = values(b * h * da, 1, 1.5);
    let cond = values(b * to * d, 2, 1.0);
    let student = policy.downcast_ref::<ConsistencyPolicy>();
    // DDPM step indices; the student's EDM times and stop times.
    let t: Vec<f32> = if student.is_some() { vec![0.7, 5.0, 40.0] } else { vec![0.0, 17.0, 99.0] };
    let s: Vec<f32> = vec![0.002, 0.5, 20.0];
    let tt = |v: &[f32], shape: &[i64]| Tensor::from_slice(v).reshape(shape);
    let (xs, cs, ts) = (tt(&x, &[b as i64, h as i64, da as i64]), tt(&cond, &[b as i64, (to * d) as i64]), tt(&t, &[b as i64]));
    let want = match student {
        Some(c) => c.network_forward(&xs, &ts, &tt(&s, &[b as i64]), &cs).unwrap(),
        None => policy.unet().expect("a U-Net policy").network_forward(&xs, &ts.to_kind(Kind::Int64), &cs).unwrap(),
    };
    let want = Vec::<f32>::try_from(&want.flatten(0, -1)).unwrap();
    let mut inputs = vec![("sample", vec![b, h, da], x), ("timestep", vec![b], t), ("global_cond", vec![b, to * d], cond)];
    if student.is_some() {
        inputs.push(("stop_time", vec![b], s));
    }
    let got = run_onnxruntime(&exported.model, &inputs, dir.path());
    let dev = check_close_f32(&format!("{label}: onnxruntime vs tch"), &got, &want, tol::FORWARD).unwrap_or_else(|e| panic!("{e}"));
    println!("{label}: onnxruntime {dev} ({} nodes, {} initializers, {} parameters)", exported.nodes, exported.initializers, exported.parameters);
    // The same graph on tract.
    let net = TractUnet::new(Checkpoint::read(ckpt, true).unwrap(), b).unwrap_or_else(|e| panic!("{label}: {e}"));
    let stop = student.is_some().then(|| inputs[3].2.as_slice());
    let got = net.forward(&inputs[0].2, &inputs[1].2, stop, &inputs[2].2).unwrap_or_else(|e| panic!("{label}: {e}"));
    let dev = check_close_f32(&format!("{label}: tract vs tch"), &got, &want, tol::FORWARD).unwrap_or_else(|e| panic!("{e}"));
    println!("{label}: tract {dev}");
}

#[test]
fn exported_unets_match_tch_in_onnxruntime() {
    for name in ["diffusion", "diffusion_ddim", "bc_mse", "consistency"] {
        check(name, &data(&format!("{name}.safetensors")));
    }
}

/// A checkpoint of `preset` with `net`'s network, trained for 3 steps on two Push-T episodes.
fn tiny_checkpoint(dir: &Path, preset: &str, net: &[&str]) -> PathBuf {
    diffpolicy::jobs::tiny_checkpoint(dir, preset, net).unwrap()
}

#[test]
fn a_three_level_unet_without_film_scale_matches_tch_in_onnxruntime() {
    let dir = tempfile::tempdir().unwrap();
    let net = ["policy.unet.down_dims=[8, 16, 32]", "policy.unet.diffusion_step_embed_dim=16", "policy.unet.cond_predict_scale=false"];
    check("three levels, no FiLM scale", &tiny_checkpoint(dir.path(), "pusht-dp-cpu", &net));
}

#[test]
fn what_the_exporter_cannot_write_is_refused_by_name() {
    for (name, what) in [("edm", "policy.kind"), ("ibc", "policy.kind")] {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("onnx");
        let err = diffpolicy::onnx::export(&data(&format!("{name}.safetensors")), &out, true).unwrap_err().to_string();
        assert!(err.contains(what), "{name}: {err}");
        assert!(!out.exists(), "{name}: nothing is left behind");
    }
    let dir = tempfile::tempdir().unwrap();
    let err = diffpolicy::onnx::export(&data("diffusion.safetensors"), dir.path(), true).unwrap_err().to_string();
    assert!(err.contains("exists already"), "{err}");
}

/// A visuomotor policy's graph (its image encoder in front of the U-Net) against tch: the
/// condition from `state` and `images`, then the network, on the same inputs.
fn check_visuomotor(label: &str, overrides: &[&str], state_dim: usize, cameras: usize) {
    let mut o: Vec<String> = vec!["policy.unet.down_dims=[16, 32]".into(), "policy.unet.diffusion_step_embed_dim=16".into()];
    o.extend(overrides.iter().map(|s| s.to_string()));
    let cfg = RunConfig::preset("pusht-image-cpu").unwrap().with_overrides(&o).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let ckpt = dir.path().join("ck.safetensors");
    let policy = common::visuomotor_checkpoint(&cfg, state_dim, &ckpt);
    // The checkpoint holds the live weights only (no EMA copy).
    let exported = diffpolicy::onnx::export(&ckpt, &dir.path().join("onnx"), false).unwrap_or_else(|e| panic!("{label}: {e}"));
    let side: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&exported.sidecar).unwrap()).unwrap();
    let names: Vec<&str> = side["inputs"].as_array().unwrap().iter().map(|p| p["name"].as_str().unwrap()).collect();
    assert_eq!(names, ["sample", "timestep", "state", "images"], "{label}: the sidecar lists the graph's inputs");
    let [c, h, w] = cfg.policy.image.as_ref().unwrap().encoder.image_shape.map(|v| v as usize);
    let (b, to, hz, da) = (2usize, cfg.policy.n_obs_steps, cfg.policy.horizon, 2usize);
    let x = values(b * hz * da, 1, 1.5);
    let t = vec![3.0f32, 71.0];
    let state = values(b * to * state_dim, 2, 1.0);
    let images: Vec<f32> = values(b * to * cameras * c * h * w, 3, 0.5).into_iter().map(|v| v + 0.5).collect();
    let tt = |v: &[f32], shape: &[usize]| Tensor::from_slice(v).reshape(shape.iter().map(|&d| d as i64).collect::<Vec<_>>());
    let unet = policy.unet().expect("a U-Net policy");
    let cond = unet.global_condition(&tt(&state, &[b, to, state_dim]), Some(&tt(&images, &[b, to, cameras, c, h, w]))).unwrap();
    let want = unet.network_forward(&tt(&x, &[b, hz, da]), &tt(&t, &[b]).to_kind(Kind::Int64), &cond).unwrap();
    let want = Vec::<f32>::try_from(&want.flatten(0, -1)).unwrap();
    let inputs = vec![("sample", vec![b, hz, da], x), ("timestep", vec![b], t), ("state", vec![b, to, state_dim], state), ("images", vec![b, to, cameras, c, h, w], images)];
    let got = run_onnxruntime(&exported.model, &inputs, dir.path());
    let dev = check_close_f32(&format!("{label}: onnxruntime vs tch"), &got, &want, tol::FORWARD).unwrap_or_else(|e| panic!("{e}"));
    println!("{label}: onnxruntime {dev} ({} nodes, {} parameters)", exported.nodes, exported.parameters);
}

#[test]
fn visuomotor_policies_export_with_their_image_encoders_and_match_tch_in_onnxruntime() {
    check_visuomotor("one camera, GroupNorm", &[], 2, 1);
    check_visuomotor(
        "two cameras, BatchNorm, own encoders, images first",
        &[
            "task.name=\"lerobot\"",
            "policy.image.cameras=[\"front\", \"wrist\"]",
            "policy.image.separate_encoder_per_camera=true",
            "policy.image.images_first=true",
            "policy.image.encoder.norm=\"batch_norm\"",
            "policy.image.encoder.image_shape=[3, 72, 64]",
            "policy.image.encoder.crop_shape=[63, 57]",
            "policy.image.encoder.spatial_softmax_num_keypoints=8",
        ],
        4,
        2,
    );
}

/// Exports a transformer checkpoint and compares onnxruntime's output with tch's network on the
/// same inputs: the graph takes the observation window unflattened, one token per step.
fn check_transformer(label: &str, ckpt: &Path) {
    let dir = tempfile::tempdir().unwrap();
    let exported = diffpolicy::onnx::export(ckpt, &dir.path().join("onnx"), true).unwrap_or_else(|e| panic!("{label}: {e}"));
    let side: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&exported.sidecar).unwrap()).unwrap();
    assert_eq!(side["network"].as_str(), Some("transformer_for_diffusion"), "{label}");
    let names: Vec<&str> = side["inputs"].as_array().unwrap().iter().map(|p| p["name"].as_str().unwrap()).collect();
    assert_eq!(names, ["sample", "timestep", "cond"], "{label}: the sidecar lists the graph's inputs");
    let get = |k: &str| side[k].as_u64().unwrap_or_else(|| panic!("{label}: sidecar field {k}")) as usize;
    let (h, to, d, da) = (get("horizon"), get("n_obs_steps"), get("obs_dim"), get("action_dim"));
    let (policy, _, _) = saved::load_policy(ckpt, true).unwrap();
    let b = 3usize;
    let x = values(b * h * da, 1, 1.5);
    let cond = values(b * to * d, 2, 1.0);
    let t = vec![0.0f32, 17.0, 99.0];
    let tt = |v: &[f32], shape: &[usize]| Tensor::from_slice(v).reshape(shape.iter().map(|&d| d as i64).collect::<Vec<_>>());
    let net = policy.unet().expect("a diffusion policy");
    let want = net.network_forward(&tt(&x, &[b, h, da]), &tt(&t, &[b]).to_kind(Kind::Int64), &tt(&cond, &[b, to, d])).unwrap();
    let want = Vec::<f32>::try_from(&want.flatten(0, -1)).unwrap();
    let inputs = vec![("sample", vec![b, h, da], x), ("timestep", vec![b], t), ("cond", vec![b, to, d], cond)];
    let got = run_onnxruntime(&exported.model, &inputs, dir.path());
    let dev = check_close_f32(&format!("{label}: onnxruntime vs tch"), &got, &want, tol::FORWARD).unwrap_or_else(|e| panic!("{e}"));
    println!("{label}: onnxruntime {dev} ({} nodes, {} initializers, {} parameters)", exported.nodes, exported.initializers, exported.parameters);
}

#[test]
fn exported_transformers_match_tch_in_onnxruntime() {
    check_transformer("transformer (stored: causal, encoder MLP)", &data("transformer.safetensors"));
    // Two decoder layers over a two-layer condition encoder, without the causal masks.
    let dir = tempfile::tempdir().unwrap();
    let net = ["policy.transformer={n_layer = 2, n_head = 4, n_emb = 16, p_drop_emb = 0.0, p_drop_attn = 0.0, causal_attn = false, time_as_cond = true, obs_as_cond = true, n_cond_layers = 2}"];
    check_transformer("transformer (trained: not causal, encoder layers)", &tiny_checkpoint(dir.path(), "pusht-dpt-cpu", &net));
}
