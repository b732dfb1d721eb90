//! diffusion_policy checkpoint parity: `dp_lowdim_ckpt/checkpoints/latest.ckpt` (converted by
//! `interop::dp_ckpt`, the restricted unpickler, no Python) with the raw `obs` and `noise` of
//! `io.safetensors` reproduces the EMA policy's `expected.action` to 1e-5 of the actions' scale
//! (`fixtures::tol`: relative, so that it holds on every CPU kind).
use diffpolicy::diffusion::TorchNoise;
use diffpolicy::fixtures::{check_close, fixture, tol};
use diffpolicy::interop::{predict_tensors, CheckpointFormat, DpLowdimPolicy, PredictOptions};
use diffpolicy::nn::read_safetensors;
use tch::Device;

use crate::common;

#[test]
fn reproduces_diffusion_policy_actions() {
    let ckpt = fixture("dp_lowdim_ckpt/checkpoints/latest.ckpt").expect("the diffusion_policy fixture is required");
    let io = read_safetensors(fixture("dp_lowdim_ckpt/io.safetensors").unwrap()).unwrap();
    let policy = DpLowdimPolicy::load_ckpt(&ckpt, Device::Cpu).unwrap();
    assert_eq!(policy.config.state_dict, "ema_model", "cfg.training.use_ema is true in the fixture");
    let got = policy.predict(&io["obs"], Some(&io["noise"]), None, &mut TorchNoise).unwrap();
    check_close("dp_lowdim_ckpt: action vs expected.action", &got, &io["expected.action"], tol::SAMPLER).unwrap();

    // The same through `predict`'s dispatch on the .ckpt path: the same computation in the same
    // process, so bit-identical.
    assert_eq!(CheckpointFormat::detect(&ckpt).unwrap(), CheckpointFormat::DiffusionPolicyCkpt);
    let (again, _) = predict_tensors(&ckpt, &io, &PredictOptions::default()).unwrap();
    assert_eq!((&again - &got).abs().max().double_value(&[]), 0.0);

    // On the libtorch-free runtime (the policy mapped onto ours): the reference's actions again,
    // and `auto` takes it after its probe.
    use diffpolicy::policy::{Runtime, RuntimeSelection};
    for runtime in [Runtime::Native, Runtime::Auto] {
        let opts = PredictOptions { runtime: RuntimeSelection { runtime, ..Default::default() }, ..Default::default() };
        let (native, _) = predict_tensors(&ckpt, &io, &opts).unwrap();
        check_close(&format!("dp_lowdim_ckpt on {runtime:?}: action vs expected.action"), &native, &io["expected.action"], tol::SAMPLER).unwrap();
        let loaded = diffpolicy::interop::LoadedPolicy::load_on(&ckpt, Device::Cpu, None, &opts.runtime).unwrap();
        assert!(loaded.engine().starts_with("native"), "{runtime:?}: {}", loaded.engine());
    }
}

/// `oa_step_convention = false`: the reference executes the chunk from step T_o, not T_o − 1.
/// The fixture's cfg flipped, the same predicted sequence gives the chunk one step later, on tch
/// and on the native runtime (the policy mapped onto ours).
#[test]
fn oa_step_convention_false_executes_from_t_o() {
    use diffpolicy::diffusion::ReplayNoise;
    use diffpolicy::interop::LoadedPolicy;
    use diffpolicy::policy::{Runtime, RuntimeSelection};
    let ckpt = fixture("dp_lowdim_ckpt/checkpoints/latest.ckpt").expect("the diffusion_policy fixture is required");
    let io = read_safetensors(fixture("dp_lowdim_ckpt/io.safetensors").unwrap()).unwrap();
    let dir = tempfile::tempdir().unwrap();
    diffpolicy::interop::diffusion_policy::convert_ckpt(&ckpt, dir.path()).unwrap();
    let cfg_path = dir.path().join("config.json");
    let mut cfg: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&cfg_path).unwrap()).unwrap();
    assert_eq!(cfg["policy"]["oa_step_convention"], true, "the fixture executes from T_o - 1");
    cfg["policy"]["oa_step_convention"] = false.into();
    std::fs::write(&cfg_path, cfg.to_string()).unwrap();
    let (to, ta) = (cfg["policy"]["n_obs_steps"].as_i64().unwrap(), cfg["policy"]["n_action_steps"].as_i64().unwrap());
    let want = io["expected.action_pred"].narrow(1, to, ta);
    let inputs = std::collections::BTreeMap::from([("obs".to_string(), io["obs"].shallow_clone())]);
    for runtime in [Runtime::Tch, Runtime::Native] {
        let loaded = LoadedPolicy::load_on(dir.path(), Device::Cpu, None, &RuntimeSelection { runtime, ..Default::default() }).unwrap();
        assert!(loaded.engine().starts_with(runtime.name()), "{runtime:?}: {}", loaded.engine());
        assert_eq!(loaded.spec().first_action_step, to as usize);
        let got = loaded.predict(&inputs, &mut ReplayNoise::new(vec![io["noise"].shallow_clone()])).unwrap();
        check_close(&format!("oa_step_convention false on {runtime:?}: action vs action_pred[To:To+Ta]"), &got.action, &want, tol::SAMPLER).unwrap();
        check_close(&format!("oa_step_convention false on {runtime:?}: action_pred"), &got.action_pred, &io["expected.action_pred"], tol::SAMPLER).unwrap();
    }
}

/// A hybrid-image policy's encoder keys (robomimic's VisualCore, with its duplicated `nets.*`
/// copies), built from one of our encoders, map back onto a fresh encoder with equal features.
#[test]
fn dp_hybrid_encoder_keys_map_onto_rgb_encoder() {
    use diffpolicy::interop::diffusion_policy::rgb_encoder_from_dp_hybrid;
    use diffpolicy::nn::{load_into, RgbEncoder, RgbEncoderConfig};
    use std::collections::BTreeMap;
    use tch::{nn::VarStore, Kind, Tensor};

    let cfg = RgbEncoderConfig::default();
    let vs = VarStore::new(Device::Cpu);
    let enc = RgbEncoder::new(&vs.root(), &cfg).unwrap();
    let p = "obs_encoder.obs_nets.image.";
    let mut dp: BTreeMap<String, Tensor> = BTreeMap::new();
    for (k, t) in vs.variables() {
        if let Some(r) = k.strip_prefix("backbone.") {
            dp.insert(format!("{p}backbone.nets.{r}"), t.copy());
            dp.insert(format!("{p}nets.0.nets.{r}"), t.copy());
        } else if let Some(r) = k.strip_prefix("pool.nets.") {
            dp.insert(format!("{p}pool.nets.{r}"), t.copy());
            dp.insert(format!("{p}nets.1.nets.{r}"), t.copy());
        } else if k == "pool.pos_grid" {
            for (i, axis) in ["x", "y"].iter().enumerate() {
                dp.insert(format!("{p}pool.pos_{axis}"), t.select(1, i as i64).reshape([1, -1]));
                dp.insert(format!("{p}nets.1.pos_{axis}"), t.select(1, i as i64).reshape([1, -1]));
            }
        } else if let Some(r) = k.strip_prefix("out.") {
            dp.insert(format!("{p}nets.3.{r}"), t.copy());
        }
    }
    dp.insert(format!("{p}pool.temperature"), Tensor::ones([1], (Kind::Float, Device::Cpu)));
    dp.insert("obs_encoder.obs_nets.agent_pos.unused".into(), Tensor::zeros([1], (Kind::Float, Device::Cpu)));

    let mapped = rgb_encoder_from_dp_hybrid(&dp, "image").unwrap();
    let mut vs2 = VarStore::new(Device::Cpu);
    let enc2 = RgbEncoder::new(&vs2.root(), &cfg).unwrap();
    load_into(&mut vs2, &mapped, "").unwrap();
    let x = Tensor::rand([2, 3, 96, 96], (Kind::Float, Device::Cpu));
    assert_eq!((enc.forward(&x, false).unwrap() - enc2.forward(&x, false).unwrap()).abs().max().double_value(&[]), 0.0);

    // A differing duplicate is refused.
    let k = format!("{p}nets.0.nets.0.weight");
    let _ = dp.get_mut(&k).unwrap().fill_(0.5);
    let e = rgb_encoder_from_dp_hybrid(&dp, "image").unwrap_err().to_string();
    assert!(e.contains("backbone.0.weight"), "{e}");
}

/// The hybrid-image reference of `tests/data/dp_hybrid` (robomimic 0.2.0's own encoder, built as
/// diffusion_policy builds it; `python/make_dp_hybrid_fixture.py`) rebuilt as a converted
/// checkpoint folder: `model.safetensors` from the stored tensors and the one-camera LeRobot
/// fixture, as `sources.json` names each key.
fn dp_hybrid_dir(variant: &str) -> (tempfile::TempDir, std::collections::BTreeMap<String, tch::Tensor>) {
    let data = std::path::PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").unwrap_or_else(|_| env!("CARGO_MANIFEST_DIR").to_string())).join("tests/data/dp_hybrid").join(variant);
    let one = read_safetensors(fixture("lerobot_diffusion_small/pretrained_model/model.safetensors").expect("the LeRobot fixture is required")).unwrap();
    let weights: Vec<(String, tch::Tensor)> = common::weights_from_sources(&data, &one).into_iter().collect();
    let dir = tempfile::tempdir().unwrap();
    diffpolicy::nn::save_safetensors_atomic(dir.path().join("model.safetensors"), &weights).unwrap();
    std::fs::copy(data.join("config.json"), dir.path().join("config.json")).unwrap();
    let io = read_safetensors(data.join("io.safetensors")).unwrap();
    (dir, io)
}

#[test]
fn reproduces_the_hybrid_image_reference() {
    for variant in ["group_norm", "batch_norm"] {
        reproduces_hybrid(variant);
    }
}

fn reproduces_hybrid(variant: &str) {
    use diffpolicy::diffusion::ReplayNoise;
    use diffpolicy::interop::{FeatureDtype, LoadedPolicy};
    use std::collections::BTreeMap;
    let (dir, io) = dp_hybrid_dir(variant);
    assert_eq!(CheckpointFormat::detect(dir.path()).unwrap(), CheckpointFormat::DiffusionPolicyConverted);
    let policy = LoadedPolicy::load(dir.path(), Device::Cpu, None).unwrap();
    let spec = policy.spec();
    let keys: Vec<(&str, FeatureDtype)> = spec.features.iter().map(|f| (f.key.as_str(), f.dtype)).collect();
    assert_eq!(keys, [("image", FeatureDtype::Image), ("agent_pos", FeatureDtype::Float32)], "shape_meta order");
    assert_eq!((spec.num_inference_steps, spec.first_action_step), (8, 1));
    let inputs = BTreeMap::from([
        ("image".to_string(), io["raw_u8.image"].to_kind(tch::Kind::Float) / 255.0),
        ("agent_pos".to_string(), io["raw.agent_pos"].shallow_clone()),
    ]);
    // robomimic's features of every (step, sample) image: the mapped encoder gives them too.
    {
        use diffpolicy::interop::diffusion_policy::rgb_encoder_from_dp_hybrid;
        use diffpolicy::nn::{load_into, RgbEncoder, RgbEncoderConfig};
        let weights = read_safetensors(dir.path().join("model.safetensors")).unwrap();
        let mut vs = tch::nn::VarStore::new(Device::Cpu);
        let norm = if variant == "batch_norm" { diffpolicy::nn::ResNetNorm::BatchNorm } else { diffpolicy::nn::ResNetNorm::GroupNorm };
        let enc = RgbEncoder::new(&vs.root(), &RgbEncoderConfig { norm, ..RgbEncoderConfig::default() }).unwrap();
        load_into(&mut vs, &rgb_encoder_from_dp_hybrid(&weights, "image").unwrap(), "").unwrap();
        let x = inputs["image"].reshape([-1, 3, 96, 96]) * 2.0 - 1.0;
        let ours = tch::no_grad(|| enc.forward(&x, false)).unwrap();
        let want = io["expected.encoder_features"].narrow(1, 0, 64);
        check_close(&format!("dp_hybrid ({variant}): features vs robomimic's"), &ours, &want, tol::FORWARD).unwrap();
    }
    let got = policy.predict(&inputs, &mut ReplayNoise::new(vec![io["noise"].shallow_clone()])).unwrap().action;
    let expected = &io["expected.action"];
    // float32 differences in the encoder's reductions, through 8 DDIM steps: measured 5e-7 to
    // 3.6e-6 of the action scale, depending on the CPU.
    check_close(&format!("dp_hybrid ({variant}): action vs expected.action"), &got, expected, tol::SAMPLER).unwrap();
    // Not vacuous: another agent position moves the actions.
    let moved = BTreeMap::from([
        ("image".to_string(), inputs["image"].shallow_clone()),
        ("agent_pos".to_string(), &inputs["agent_pos"] + 40.0),
    ]);
    let other = policy.predict(&moved, &mut ReplayNoise::new(vec![io["noise"].shallow_clone()])).unwrap().action;
    assert!((&other - expected).abs().max().double_value(&[]) > 1e-2);

    // The same policy on the libtorch-free runtime (mapped onto ours, its image encoder native).
    let native_only = diffpolicy::policy::RuntimeSelection { runtime: diffpolicy::policy::Runtime::Native, ..Default::default() };
    let native = LoadedPolicy::load_on(dir.path(), Device::Cpu, None, &native_only).unwrap();
    assert!(native.engine().starts_with("native"), "{}", native.engine());
    let got = native.predict(&inputs, &mut ReplayNoise::new(vec![io["noise"].shallow_clone()])).unwrap().action;
    check_close(&format!("dp_hybrid ({variant}) native: action vs expected.action"), &got, expected, tol::SAMPLER).unwrap();
}

/// What the hybrid loader cannot reproduce is refused, naming the cfg field or weight.
#[test]
fn hybrid_cfg_values_it_cannot_reproduce_are_named() {
    use diffpolicy::interop::LoadedPolicy;
    let (dir, _) = dp_hybrid_dir("group_norm");
    let cfg_path = dir.path().join("config.json");
    let original = std::fs::read_to_string(&cfg_path).unwrap();
    let edit = |pointer: &str, value: serde_json::Value| {
        let mut v: serde_json::Value = serde_json::from_str(&original).unwrap();
        *v.pointer_mut(pointer).unwrap() = value;
        std::fs::write(&cfg_path, serde_json::to_string(&v).unwrap()).unwrap();
        LoadedPolicy::load(dir.path(), Device::Cpu, None).err().map(|e| format!("{e:#}")).unwrap_or_default()
    };
    let e = edit("/policy/eval_fixed_crop", false.into());
    assert!(e.contains("policy.eval_fixed_crop"), "{e}");
    let e = edit("/policy/obs_as_global_cond", false.into());
    assert!(e.contains("policy.obs_as_global_cond"), "{e}");
    let e = edit("/policy/shape_meta/obs/image/type", "depth".into());
    assert!(e.contains("policy.shape_meta.obs.image.type"), "{e}");
    let e = edit("/policy/down_dims", serde_json::json!([32, 64]));
    assert!(e.contains("model."), "a U-Net of other widths names the weights: {e}");
    std::fs::write(&cfg_path, &original).unwrap();
    // A normalizer other than the image range one.
    let mut w = read_safetensors(dir.path().join("model.safetensors")).unwrap();
    w.insert("normalizer.params_dict.image.scale".into(), tch::Tensor::from_slice(&[1.0f32]));
    let w: Vec<(String, tch::Tensor)> = w.into_iter().collect();
    diffpolicy::nn::save_safetensors_atomic(dir.path().join("model.safetensors"), &w).unwrap();
    let e = LoadedPolicy::load(dir.path(), Device::Cpu, None).err().map(|e| format!("{e:#}")).unwrap_or_default();
    assert!(e.contains("normalizer.params_dict.image"), "{e}");
}
