//! The libtorch-free runtime's image encoder (ResNet-18 + SpatialSoftmax, GroupNorm or eval-mode
//! BatchNorm, shared or per-camera encoders, either condition order) against tch: whole chunks of
//! visuomotor policies on the same images and noise, to the sampler tolerance in f32 and within
//! stated bounds in bf16 and int8.
mod common;

use diffpolicy::config::RunConfig;
use diffpolicy::diffusion::ReplayNoise;
use diffpolicy::fixtures::{check_close_f32, tol};
use diffpolicy::runtime::policy::{GaussianNoise, LoadOptions, NativePolicy};
use diffpolicy::runtime::{Backend, Precision};
use tch::{Device, Kind, Tensor};

fn check(label: &str, overrides: &[&str], obs_dim: usize, cameras: usize) {
    let mut o: Vec<String> = vec!["policy.unet.down_dims=[16, 32]".into(), "policy.unet.diffusion_step_embed_dim=16".into(), "policy.scheduler.sampler=\"ddim\"".into()];
    o.extend(overrides.iter().map(|s| s.to_string()));
    let cfg = RunConfig::preset("pusht-image-cpu").unwrap().with_overrides(&o).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("ck.safetensors");
    let policy = common::visuomotor_checkpoint(&cfg, obs_dim, &path);
    let [c, h, w] = cfg.policy.image.as_ref().unwrap().encoder.image_shape.map(|v| v as usize);
    let (b, to, steps) = (2usize, cfg.policy.n_obs_steps, 3usize);
    let (hz, da) = (cfg.policy.horizon, 2usize);
    let obs: Vec<f32> = (0..b * to * obs_dim).map(|i| (i * 29 % 97) as f32).collect();
    let images: Vec<f32> = {
        let _rng = diffpolicy::torch_rng_lock();
        tch::manual_seed(9);
        Vec::try_from(&Tensor::rand([(b * to * cameras * c * h * w) as i64], (Kind::Float, Device::Cpu))).unwrap()
    };
    let mut g = GaussianNoise::new(3);
    let noise: Vec<Vec<f32>> = (0..=steps)
        .map(|_| {
            let mut v = vec![0.0; b * hz * da];
            g.fill(&mut v);
            v
        })
        .collect();
    let obs_t = Tensor::from_slice(&obs).reshape([b as i64, to as i64, obs_dim as i64]);
    let img_t = Tensor::from_slice(&images).reshape([b as i64, to as i64, cameras as i64, c as i64, h as i64, w as i64]);
    let mut replay = ReplayNoise::new(noise.iter().map(|v| Tensor::from_slice(v).reshape([b as i64, hz as i64, da as i64])).collect());
    let want = policy.predict_action(&obs_t, Some(&img_t), steps, &mut replay).unwrap();
    let want = Vec::<f32>::try_from(&want.action_pred.flatten(0, -1)).unwrap();
    for precision in [Precision::F32, Precision::Bf16, Precision::Int8] {
        let native = NativePolicy::load(&path, &LoadOptions { precision, backend: Backend::Native, threads: 2, prefer_ema: false }).unwrap_or_else(|e| panic!("{label}: {e}"));
        assert!(native.is_visuomotor());
        let mut it = noise.iter();
        let got = native.predict_action_images(&obs, Some(&images), b, steps, &mut |z: &mut [f32]| z.copy_from_slice(it.next().unwrap())).unwrap_or_else(|e| panic!("{label}: {e}"));
        let bound = match precision {
            Precision::F32 => tol::SAMPLER,
            Precision::Bf16 => 5e-2,
            Precision::Int8 => 1e-1,
        };
        let dev = check_close_f32(&format!("{label} {precision:?}"), &got.action_pred, &want, bound).unwrap_or_else(|e| panic!("{e}"));
        println!("{label} {precision:?}: {dev}");
        // Without the images it is refused, not run blind.
        let e = native.predict_action(&obs, b, steps, &mut |z: &mut [f32]| z.fill(0.0)).unwrap_err().to_string();
        assert!(e.contains("camera images"), "{e}");
    }
}

#[test]
fn a_group_norm_image_policy_samples_the_same_on_both_engines() {
    check("one camera, GroupNorm", &[], 2, 1);
}

#[test]
fn two_batch_norm_cameras_with_their_own_encoders_images_first_sample_the_same_on_both_engines() {
    check(
        "two cameras, BatchNorm, images first",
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
