//! LeRobot checkpoint parity: from `lerobot_diffusion_small/pretrained_model` and the raw windows
//! and initial noise in `io.safetensors`, reproduce lerobot 0.4.4's `expected.actions` to 1e-5 of
//! their scale (`fixtures::tol`: relative, so that it holds on every CPU kind).
//! Also: the older layout (statistics inside model.safetensors) and clear errors for an
//! unsupported config value and a missing weight.
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use diffpolicy::diffusion::TorchNoise;
use diffpolicy::fixtures::{check_close, fixture, tol};
use diffpolicy::interop::{InteropError, LeRobotDiffusion};
use diffpolicy::nn::{read_safetensors, save_safetensors_atomic};
use diffpolicy::policy::{Runtime, RuntimeSelection};
use tch::{Device, Tensor};

use crate::common;

fn model_dir() -> PathBuf {
    fixture("lerobot_diffusion_small/pretrained_model").expect("the LeRobot fixture is required")
}

/// The raw `observation.*` windows (the `raw.` prefix dropped), the noise and the fixture's io.
fn io() -> (BTreeMap<String, Tensor>, Tensor, BTreeMap<String, Tensor>) {
    let io = read_safetensors(fixture("lerobot_diffusion_small/io.safetensors").expect("io.safetensors is required")).unwrap();
    let obs = io.iter().filter_map(|(k, t)| k.strip_prefix("raw.").map(|k| (k.to_string(), t.shallow_clone()))).collect();
    let noise = io["noise"].shallow_clone();
    (obs, noise, io)
}

fn max_abs(a: &Tensor, b: &Tensor) -> f64 {
    assert_eq!(a.size(), b.size());
    (a - b).abs().max().double_value(&[])
}

fn predict(dir: &Path) -> Result<Tensor, InteropError> {
    predict_on(dir, Runtime::Tch)
}

/// The fixture's actions for the checkpoint in `dir`, on the engine `runtime` selects (checked
/// to be the one asked for, `auto` the native one).
fn predict_on(dir: &Path, runtime: Runtime) -> Result<Tensor, InteropError> {
    let (obs, noise, _) = io();
    let mut policy = LeRobotDiffusion::load(dir, Device::Cpu)?;
    let info = policy.select_runtime(&RuntimeSelection { runtime, ..Default::default() }).unwrap();
    let want = if runtime == Runtime::Tch { "tch" } else { "native" };
    assert_eq!(policy.engine(), want, "{runtime:?}: {info}");
    policy.predict(&obs, Some(&noise), None, &mut TorchNoise)
}

#[test]
fn reproduces_lerobot_actions() {
    let (_, _, io) = io();
    let got = predict(&model_dir()).unwrap();
    let expected = &io["expected.actions"];
    check_close("lerobot_diffusion_small: actions vs expected.actions", &got, expected, tol::SAMPLER).unwrap();

    // Not vacuous: other initial noise gives other actions.
    let (obs, noise, _) = self::io();
    let policy = LeRobotDiffusion::load(&model_dir(), Device::Cpu).unwrap();
    let other = policy.predict(&obs, Some(&noise.flip([1])), None, &mut TorchNoise).unwrap();
    assert!(max_abs(&other, expected) > 1e-2, "actions should depend on the noise");
}

/// On the libtorch-free runtime (the checkpoint written as one of ours, its MEAN_STD image and
/// MIN_MAX state/action statistics as affine maps): lerobot's actions again, asked for and as
/// `auto`'s choice after its probe. Not vacuous: the camera's own normalizer is in the written
/// checkpoint (the runtime's default 2x − 1 would give other actions).
#[test]
fn native_runtime_reproduces_lerobot_actions() {
    let (_, _, io) = io();
    for runtime in [Runtime::Native, Runtime::Auto] {
        let got = predict_on(&model_dir(), runtime).unwrap();
        check_close(&format!("lerobot_diffusion_small on {runtime:?}: actions vs expected.actions"), &got, &io["expected.actions"], tol::SAMPLER).unwrap();
    }
    let policy = LeRobotDiffusion::load(&model_dir(), Device::Cpu).unwrap();
    let ck = policy.native_checkpoint().unwrap();
    let scale = &ck.tensors["normalizer.params_dict.observation.image.scale"];
    assert_eq!(scale.size(), [3]);
    assert!((scale - 2.0).abs().max().double_value(&[]) > 0.1, "MEAN_STD is not the default range map");
}

#[test]
fn normalized_chunk_matches_too() {
    let (obs, noise, io) = io();
    let policy = LeRobotDiffusion::load(&model_dir(), Device::Cpu).unwrap();
    let cond = policy.global_cond(&policy.normalize_inputs(&obs).unwrap()).unwrap();
    // (B, To·(2 + 64)) for Push-T's state and one camera.
    assert_eq!(cond.size()[1], policy.config.unet.global_cond_dim.unwrap());
    let x0 = policy.sample_normalized(&cond, Some(&noise), policy.config.num_inference_steps(), &mut TorchNoise).unwrap();
    let chunk = x0.narrow(1, policy.config.n_obs_steps - 1, policy.config.n_action_steps);
    check_close("normalized chunk vs expected.actions_normalized", &chunk, &io["expected.actions_normalized"], tol::SAMPLER).unwrap();
}

/// A writable copy of the checkpoint directory.
fn copy_dir(src: &Path) -> tempfile::TempDir {
    let tmp = tempfile::tempdir().unwrap();
    for e in std::fs::read_dir(src).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), tmp.path().join(e.file_name())).unwrap();
    }
    tmp
}

fn edit_config(dir: &Path, field: &str, value: serde_json::Value) {
    let p = dir.join("config.json");
    let mut cfg: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    cfg[field] = value;
    std::fs::write(&p, serde_json::to_string_pretty(&cfg).unwrap()).unwrap();
}

fn write_weights(dir: &Path, tensors: &BTreeMap<String, Tensor>) {
    let named: Vec<(&str, &Tensor)> = tensors.iter().map(|(k, t)| (k.as_str(), t)).collect();
    save_safetensors_atomic(dir.join("model.safetensors"), &named).unwrap();
}

/// The older layout: no processor files, the statistics as `normalize_inputs.buffer_*` and
/// `unnormalize_outputs.buffer_*` inside model.safetensors. Same actions.
#[test]
fn older_layout_with_buffers_in_model_file() {
    let tmp = copy_dir(&model_dir());
    let stats = read_safetensors(tmp.path().join("policy_preprocessor_step_3_normalizer_processor.safetensors")).unwrap();
    for e in std::fs::read_dir(tmp.path()).unwrap() {
        let name = e.unwrap().file_name().to_string_lossy().into_owned();
        if name.starts_with("policy_") {
            std::fs::remove_file(tmp.path().join(name)).unwrap();
        }
    }
    let mut weights = read_safetensors(tmp.path().join("model.safetensors")).unwrap();
    for (k, t) in &stats {
        let (feat, stat) = k.rsplit_once('.').unwrap();
        let buf = format!("buffer_{}.{stat}", feat.replace('.', "_"));
        if feat == "action" {
            weights.insert(format!("normalize_targets.{buf}"), t.shallow_clone());
            weights.insert(format!("unnormalize_outputs.{buf}"), t.shallow_clone());
        } else {
            weights.insert(format!("normalize_inputs.{buf}"), t.shallow_clone());
        }
    }
    write_weights(tmp.path(), &weights);
    let (_, _, io) = io();
    check_close("older layout: actions vs expected.actions", &predict(tmp.path()).unwrap(), &io["expected.actions"], tol::SAMPLER).unwrap();
    // Its eps rule (+ 1e-8 when normalizing) on the native runtime too.
    check_close("older layout, native: actions vs expected.actions", &predict_on(tmp.path(), Runtime::Native).unwrap(), &io["expected.actions"], tol::SAMPLER).unwrap();
}

#[test]
fn unsupported_config_value_names_the_field() {
    for (field, value) in [
        ("vision_backbone", serde_json::json!("resnet50")),
        ("noise_scheduler_type", serde_json::json!("DPMSolver")),
        ("resize_shape", serde_json::json!([128, 128])),
        ("beta_schedule", serde_json::json!("scaled_linear")),
        ("some_future_field", serde_json::json!(1)),
    ] {
        let tmp = copy_dir(&model_dir());
        edit_config(tmp.path(), field, value);
        let err = LeRobotDiffusion::load(tmp.path(), Device::Cpu).unwrap_err();
        let msg = err.to_string();
        assert!(matches!(err, InteropError::Unsupported { .. }), "{field}: {msg}");
        assert!(msg.contains(&format!("`{field}`")), "the error should name `{field}`: {msg}");
    }
}

#[test]
fn missing_weight_is_named_in_lerobot_terms() {
    let tmp = copy_dir(&model_dir());
    let mut weights = read_safetensors(tmp.path().join("model.safetensors")).unwrap();
    for k in ["diffusion.unet.down_modules.1.0.conv1.block.0.weight", "diffusion.rgb_encoder.pool.nets.bias"] {
        assert!(weights.remove(k).is_some(), "{k} is in the fixture");
    }
    write_weights(tmp.path(), &weights);
    let err = LeRobotDiffusion::load(tmp.path(), Device::Cpu).unwrap_err();
    let msg = format!("{err}: {}", std::error::Error::source(&err).map(|s| s.to_string()).unwrap_or_default());
    assert!(matches!(err, InteropError::Weights { .. }), "{msg}");
    assert!(msg.contains("missing key: diffusion.unet.down_modules.1.0.conv1.block.0.weight"), "{msg}");
    assert!(msg.contains("missing key: diffusion.rgb_encoder.pool.nets.bias"), "{msg}");
}

/// A NaN weight is refused at load, naming it (LeRobot's name), on both engines; it would make
/// every action NaN without a word.
#[test]
fn a_nan_weight_is_refused_at_load() {
    let tmp = copy_dir(&model_dir());
    let mut weights = read_safetensors(tmp.path().join("model.safetensors")).unwrap();
    let key = "diffusion.unet.final_conv.1.weight";
    let w = weights.get_mut(key).unwrap_or_else(|| panic!("{key} is in the fixture"));
    let _ = w.get(0).get(0).fill_(f64::NAN);
    write_weights(tmp.path(), &weights);
    let msg = LeRobotDiffusion::load(tmp.path(), Device::Cpu).unwrap_err();
    let msg = format!("{msg}: {}", std::error::Error::source(&msg).map(|s| s.to_string()).unwrap_or_default());
    assert!(msg.contains("final_conv.1.weight") && msg.contains("NaN"), "{msg}");
}

/// Bad values in the input windows are refused before any engine runs, naming the input: NaN
/// in the state, a float image outside [0, 1], an empty batch; and NaN in `predict`'s noise.
#[test]
fn bad_input_values_are_refused_by_name() {
    use diffpolicy::interop::{predict_tensors, LoadedPolicy, PredictOptions};
    let (obs, noise, _) = io();
    let loaded = LoadedPolicy::load(&model_dir(), Device::Cpu, None).unwrap();
    let with = |key: &str, t: Tensor| -> BTreeMap<String, Tensor> {
        let mut m: BTreeMap<String, Tensor> = obs.iter().map(|(k, v)| (k.clone(), v.shallow_clone())).collect();
        m.insert(key.into(), t);
        m
    };
    let state = &obs["observation.state"];
    let nan_state = state.copy();
    let _ = nan_state.get(0).get(0).get(0).fill_(f64::NAN);
    let cases = [
        ("observation.state", with("observation.state", nan_state), "finite"),
        ("observation.image", with("observation.image", &obs["observation.image"] * 2.0 + 0.5), "[0, 1]"),
        ("observation.state", with("observation.state", state.narrow(0, 0, 0)), "batch of 0"),
    ];
    for (key, inputs, what) in cases {
        let e = loaded.predict(&inputs, &mut TorchNoise).unwrap_err().to_string();
        assert!(e.contains(key) && e.contains(what), "{key}: {e}");
    }
    let io_nan = with("noise", noise.copy());
    let _ = io_nan["noise"].get(0).get(0).get(0).fill_(f64::NAN);
    let e = predict_tensors(&model_dir(), &io_nan, &PredictOptions::default()).unwrap_err().to_string();
    assert!(e.contains("noise") && e.contains("finite"), "{e}");
}

#[test]
fn missing_input_and_bad_noise_are_clear_errors() {
    let (mut obs, noise, _) = io();
    let policy = LeRobotDiffusion::load(&model_dir(), Device::Cpu).unwrap();
    let bad_noise = noise.narrow(1, 0, 8);
    let e = policy.predict(&obs, Some(&bad_noise), None, &mut TorchNoise).unwrap_err().to_string();
    assert!(e.contains("noise") && e.contains("horizon"), "{e}");
    obs.remove("observation.image");
    let e = policy.predict(&obs, Some(&noise), None, &mut TorchNoise).unwrap_err().to_string();
    assert!(e.contains("observation.image") && e.contains("missing"), "{e}");
}

/// `use_separate_rgb_encoder_per_camera` with one camera: the encoder's weights move to
/// `diffusion.rgb_encoder.0.*` and the actions stay the same.
#[test]
fn separate_encoder_per_camera_layout() {
    let tmp = copy_dir(&model_dir());
    edit_config(tmp.path(), "use_separate_rgb_encoder_per_camera", serde_json::json!(true));
    let weights = read_safetensors(tmp.path().join("model.safetensors")).unwrap();
    let moved = weights
        .into_iter()
        .map(|(k, t)| match k.strip_prefix("diffusion.rgb_encoder.") {
            Some(rest) => (format!("diffusion.rgb_encoder.0.{rest}"), t),
            None => (k, t),
        })
        .collect();
    write_weights(tmp.path(), &moved);
    let (_, _, io) = io();
    check_close("one encoder per camera layout: actions vs expected.actions", &predict(tmp.path()).unwrap(), &io["expected.actions"], tol::SAMPLER).unwrap();
}

/// A normalizer setting this port does not implement is refused, naming the step's field.
#[test]
fn unsupported_processor_setting_names_the_field() {
    let tmp = copy_dir(&model_dir());
    let p = tmp.path().join("policy_preprocessor.json");
    let mut v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    v["steps"][3]["config"]["normalize_observation_keys"] = serde_json::json!(["observation.state"]);
    std::fs::write(&p, serde_json::to_string(&v).unwrap()).unwrap();
    let msg = LeRobotDiffusion::load(tmp.path(), Device::Cpu).unwrap_err().to_string();
    assert!(msg.contains("`steps[3].config.normalize_observation_keys`"), "{msg}");
}

/// The two-camera reference checkpoints of `tests/data/lerobot_two_cameras/{shared,separate}`
/// (written by lerobot 0.4.4 through `python/make_two_camera_fixture.py`): the weights not
/// stored there come from the one-camera fixture, as `sources.json` names them.
fn two_camera_dir(variant: &str) -> (tempfile::TempDir, PathBuf) {
    let data = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").unwrap_or_else(|_| env!("CARGO_MANIFEST_DIR").to_string())).join("tests/data/lerobot_two_cameras").join(variant);
    let tmp = tempfile::tempdir().unwrap();
    for e in std::fs::read_dir(&data).unwrap_or_else(|e| panic!("{}: {e}", data.display())) {
        let e = e.unwrap();
        let name = e.file_name().to_string_lossy().into_owned();
        if !["delta.safetensors", "sources.json", "io.safetensors"].contains(&name.as_str()) {
            std::fs::copy(e.path(), tmp.path().join(&name)).unwrap();
        }
    }
    let one = read_safetensors(model_dir().join("model.safetensors")).unwrap();
    write_weights(tmp.path(), &common::weights_from_sources(&data, &one));
    (tmp, data)
}

/// Two cameras, one shared encoder and one encoder each: lerobot's own actions (to
/// `tol::SAMPLER`), and the
/// cameras in lerobot's order (swapping their images changes the actions).
#[test]
fn two_camera_checkpoints_reproduce_lerobot() {
    use diffpolicy::interop::LoadedPolicy;
    for variant in ["shared", "separate"] {
        let (dir, data) = two_camera_dir(variant);
        let io = read_safetensors(data.join("io.safetensors")).unwrap();
        let mut inputs: BTreeMap<String, Tensor> = BTreeMap::new();
        for (k, t) in &io {
            if let Some(key) = k.strip_prefix("raw_u8.") {
                inputs.insert(key.to_string(), t.to_kind(tch::Kind::Float) / 255.0);
            } else if let Some(key) = k.strip_prefix("raw.") {
                inputs.insert(key.to_string(), t.shallow_clone());
            }
        }
        assert_eq!(inputs.len(), 3, "{variant}: state and two cameras");
        let policy = LeRobotDiffusion::load(dir.path(), Device::Cpu).unwrap();
        assert_eq!(policy.config.cameras().count(), 2);
        assert_eq!(policy.config.separate_rgb_encoder_per_camera, variant == "separate");
        let got = policy.predict(&inputs, Some(&io["noise"]), None, &mut TorchNoise).unwrap();
        check_close(&format!("two cameras ({variant}): actions vs lerobot's"), &got, &io["expected.actions"], tol::SAMPLER).unwrap();

        // The native runtime (per-camera normalizers, one encoder or one per camera) through
        // `predict`'s loader.
        let native = LoadedPolicy::load_on(dir.path(), Device::Cpu, None, &RuntimeSelection { runtime: Runtime::Native, ..Default::default() }).unwrap();
        assert!(native.engine().starts_with("native"), "{variant}: {}", native.engine());
        let got = native.predict(&inputs, &mut diffpolicy::diffusion::ReplayNoise::new(vec![io["noise"].shallow_clone()])).unwrap().action;
        check_close(&format!("two cameras ({variant}), native: actions vs lerobot's"), &got, &io["expected.actions"], tol::SAMPLER).unwrap();

        // Through `predict`'s loader too, and with the cameras swapped the actions move.
        let loaded = LoadedPolicy::load(dir.path(), Device::Cpu, None).unwrap();
        let keys: Vec<&str> = loaded.spec().features.iter().map(|f| f.key.as_str()).collect();
        assert_eq!(keys, ["observation.state", "observation.images.left", "observation.images.right"]);
        let mut swapped: BTreeMap<String, Tensor> = inputs.iter().map(|(k, v)| (k.clone(), v.shallow_clone())).collect();
        let left = swapped.remove("observation.images.left").unwrap();
        let right = swapped.insert("observation.images.right".into(), left).unwrap();
        swapped.insert("observation.images.left".into(), right);
        let other = policy.predict(&swapped, Some(&io["noise"]), None, &mut TorchNoise).unwrap();
        assert!(max_abs(&other, &io["expected.actions"]) > 1e-2, "{variant}: the cameras must not be interchangeable");
    }
}
