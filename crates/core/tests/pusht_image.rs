//! Image Push-T end to end: the shared zarr's `data/img` + agent position → a visuomotor
//! diffusion policy (ResNet-18 + GroupNorm, random crop, colour jitter) trained a few steps →
//! exact resume → the pixel-observation protocol (shortened) on our environment → the
//! checkpoint served through `LoadedPolicy` with a camera input. It checks the plumbing and
//! exactness, not success rates.
use std::collections::BTreeMap;

use diffpolicy::config::RunConfig;
use diffpolicy::diffusion::ReplayNoise;
use diffpolicy::eval::{evaluate_task, EvalOptions, TaskReport};
use diffpolicy::interop::{FeatureDtype, LoadedPolicy};
use diffpolicy::tasks::pusht::image_episodes;
use diffpolicy::policy::checkpoint::Checkpoint;
use diffpolicy::train::{saved, train, TrainOptions};
use diffpolicy_replay_buffer::ReplayBuffer;

mod common;
use tch::{Device, Kind, Tensor};

fn zarr() -> std::path::PathBuf {
    let z = diffpolicy::fixtures::shared_data_dir().join("pusht_expert_v0.zarr");
    assert!(z.is_dir(), "{} is missing", z.display());
    z
}

fn tiny() -> RunConfig {
    common::tiny_pusht(
        "pusht-image-cpu",
        &zarr(),
        &[
            "train.max_train_episodes=3",
            "policy.image.color_jitter={brightness = 0.3, contrast = 0.3, saturation = 0.5, hue = 0.05}",
            "eval.num_inference_steps=10",
            "eval.videos=1",
        ],
    )
}

#[test]
fn image_episodes_are_the_camera_and_the_agent_position() {
    let data = image_episodes(&zarr()).unwrap();
    let rb = ReplayBuffer::open(&zarr()).unwrap();
    let n = rb.n_steps();
    assert_eq!((data.obs_dim, data.action_dim, data.len()), (2, 2, n));
    assert_eq!(data.images.len(), 1);
    assert_eq!((data.images[0].name.as_str(), data.images[0].shape), ("image", [3, 96, 96]));
    let state: Vec<f32> = rb.read("state").unwrap();
    let img: Vec<u8> = rb.read("img").unwrap();
    for i in [0, 1234, n - 1] {
        assert_eq!(&data.obs[2 * i..2 * i + 2], &state[5 * i..5 * i + 2]);
    }
    assert!(matches!(&data.images[0].frames, diffpolicy::data::FrameStore::Memory(d) if *d == img));
}

#[test]
fn visuomotor_policy_trains_resumes_exactly_evaluates_on_pixels_and_serves() {
    let cfg = tiny();
    let data = image_episodes(&zarr()).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let full = common::train_and_check_exact_resume(&cfg, &data, dir.path(), 3);
    let ca = Checkpoint::load(&full.checkpoint).unwrap();
    assert!(ca.tensors.contains_key("obs_encoder.rgb_encoder.backbone.4.0.conv1.weight"));
    assert!(ca.tensors.contains_key("ema.obs_encoder.rgb_encoder.out.weight"));

    // The pixel protocol: agent position + rendered 96x96 frame, batched over both episodes.
    let (policy, cfg2, _) = saved::load_policy(&full.checkpoint, true).unwrap();
    assert!(policy.is_visuomotor());
    let out = dir.path().join("eval");
    let mut opts = EvalOptions::from_config(&cfg2, cfg2.eval.episodes, Some(&out), true);
    opts.source = Some((&full.checkpoint, &cfg2));
    let TaskReport::PushT(report) = evaluate_task(&policy, &cfg2, &opts, &mut diffpolicy::diffusion::TorchNoise).unwrap() else {
        panic!("not a Push-T report")
    };
    assert_eq!(report.run.task, "pusht_image");
    assert_eq!(report.run.policy_calls, 2, "16 steps, 8 actions per chunk, both episodes in one call");
    assert!(report.episodes.iter().all(|e| e.steps == 16 && (0.0..=1.0).contains(&e.max_reward)));
    assert!(out.join("eval.json").exists() && out.join("episode_seed100000.gif").exists());

    // Served: `obs` (agent position) and `image` windows; the same chunk as the policy itself.
    let loaded = LoadedPolicy::load(&full.checkpoint, Device::Cpu, Some(4)).unwrap();
    let keys: Vec<(&str, FeatureDtype)> = loaded.spec().features.iter().map(|f| (f.key.as_str(), f.dtype)).collect();
    assert_eq!(keys, vec![("obs", FeatureDtype::Float32), ("image", FeatureDtype::Image)]);
    let obs = Tensor::from_slice(&[200f32, 300., 210., 305.]).view([1, 2, 2]);
    let image = Tensor::linspace(0.0, 1.0, 2 * 3 * 96 * 96, (Kind::Float, Device::Cpu)).view([1, 2, 3, 96, 96]);
    // x_T and the 4 DDPM steps' noise, replayed on both sides.
    let noise: Vec<Tensor> = {
        let _rng = diffpolicy::torch_rng_lock();
        (0..5).map(|_| Tensor::randn([1, 16, 2], (Kind::Float, Device::Cpu))).collect()
    };
    let inputs = BTreeMap::from([("obs".to_string(), obs.shallow_clone()), ("image".to_string(), image.shallow_clone())]);
    let served = loaded.predict(&inputs, &mut ReplayNoise::new(noise.iter().map(Tensor::shallow_clone).collect())).unwrap();
    let direct = policy.predict_action(&obs, Some(&image.unsqueeze(2)), 4, &mut ReplayNoise::new(noise)).unwrap();
    assert!(served.action.equal(&direct.action));
    // Without the camera the error says what is missing.
    let e = loaded.predict(&BTreeMap::from([("obs".to_string(), obs)]), &mut diffpolicy::diffusion::TorchNoise).unwrap_err().to_string();
    assert!(e.contains("image"), "{e}");
}

/// `policy.image.pretrained_backbone`: a fresh run starts its encoder from the torchvision-layout
/// file, and the checkpoint then loads (and serves) without that file.
#[test]
fn a_fresh_run_starts_from_the_pretrained_backbone_and_its_checkpoint_needs_no_file() {
    use diffpolicy::nn::resnet::sequential_to_torchvision_key;
    use diffpolicy::nn::{save_safetensors_atomic, ResNet18, ResNetNorm};
    let dir = tempfile::tempdir().unwrap();
    let backbone = dir.path().join("resnet18.safetensors");
    let tv: Vec<(String, Tensor)> = {
        let _rng = diffpolicy::torch_rng_lock();
        let vs = tch::nn::VarStore::new(Device::Cpu);
        let r = ResNet18::new(&vs.root(), 3, ResNetNorm::GroupNorm).unwrap();
        r.named_tensors().into_iter().map(|(k, t)| (sequential_to_torchvision_key(&k), t.copy())).collect()
    };
    save_safetensors_atomic(&backbone, &tv).unwrap();
    // lr 0: the one step leaves the loaded weights as they are.
    let cfg = tiny()
        .with_overrides(&[format!("policy.image.pretrained_backbone=\"{}\"", backbone.display()), "train.steps=1".into(), "train.lr=0.0".into()])
        .unwrap();
    let data = image_episodes(&zarr()).unwrap();
    let out = train(&cfg, &data, &dir.path().join("run"), &TrainOptions { quiet: true, ..Default::default() }).unwrap();
    let ck = Checkpoint::load(&out.checkpoint).unwrap();
    let conv1 = tv.iter().find(|(k, _)| k == "conv1.weight").map(|(_, t)| t).unwrap();
    assert!(ck.tensors["obs_encoder.rgb_encoder.backbone.0.weight"].equal(conv1));
    std::fs::remove_file(&backbone).unwrap();
    let (policy, _, _) = saved::load_policy(&out.checkpoint, true).unwrap();
    assert!(policy.is_visuomotor());
    assert!(LoadedPolicy::load(&out.checkpoint, Device::Cpu, Some(2)).is_ok());
}
