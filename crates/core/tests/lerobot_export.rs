//! `export --format lerobot`: a Push-T diffusion checkpoint written as a LeRobot
//! `pretrained_model/` has the fixture's files, keys and config fields, and our LeRobot loader
//! reads it back to the same actions as the checkpoint itself, from the same noise.
use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use diffpolicy::config::RunConfig;
use diffpolicy::interop::predict::{predict_tensors, CheckpointFormat, PredictOptions};
use diffpolicy::interop::{export_lerobot, ExportOptions};
use diffpolicy::train::saved;
use tch::{Device, Kind, Tensor};

fn train(preset: &str, extra: &[&str], dir: &Path) -> std::path::PathBuf {
    // 30 steps on 6 episodes, with the fixture's three-level U-Net.
    let mut o = vec![
        "train.steps=30",
        "train.batch_size=32",
        "train.max_train_episodes=6",
        "train.lr_warmup_steps=2",
        "policy.unet.down_dims=[8, 16, 32]",
        "policy.unet.diffusion_step_embed_dim=16",
    ];
    o.extend_from_slice(extra);
    diffpolicy::jobs::tiny_checkpoint(dir, preset, &o).unwrap()
}

fn keys_of(path: &Path) -> BTreeSet<String> {
    diffpolicy::nn::read_safetensors(path).unwrap().into_keys().collect()
}

/// The fixture's config fields and `type`, which lerobot's `from_pretrained` needs.
fn fixture_config_keys(fixture: &Path) -> BTreeSet<String> {
    let mut keys = json_keys(&fixture.join("config.json"));
    keys.insert("type".into());
    keys
}

fn json_keys(path: &Path) -> BTreeSet<String> {
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    v.as_object().unwrap().keys().cloned().collect()
}

#[test]
fn export_reads_back_to_the_same_actions_with_the_fixtures_layout() {
    let dir = tempfile::tempdir().unwrap();
    for sampler in ["ddpm", "ddim"] {
        let run = dir.path().join(sampler);
        let ckpt = train("pusht-dp-cpu", &[&format!("policy.scheduler.sampler=\"{sampler}\""), "eval.num_inference_steps=6"], &run);
        let (policy, cfg, _) = saved::load_policy(&ckpt, true).unwrap();
        let out = run.join("pretrained_model");
        let summary = export_lerobot(&policy, &cfg.lerobot_export_run(), &out, &ExportOptions::default()).unwrap();
        assert_eq!((summary.state_dims, summary.env_dims), (2, 18));
        assert_eq!(CheckpointFormat::detect(&out).unwrap(), CheckpointFormat::LeRobot);

        // The fixture's files, and its config fields.
        let fixture = diffpolicy::fixtures::fixture("lerobot_diffusion_small").unwrap().join("pretrained_model");
        let names = |d: &Path| -> BTreeSet<String> {
            std::fs::read_dir(d).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect()
        };
        assert_eq!(names(&out), names(&fixture));
        assert_eq!(json_keys(&out.join("config.json")), fixture_config_keys(&fixture));
        let ours = keys_of(&out.join("model.safetensors"));
        let theirs: BTreeSet<String> = keys_of(&fixture.join("model.safetensors")).into_iter().filter(|k| k.starts_with("diffusion.unet.")).collect();
        assert_eq!(ours, theirs, "the U-Net keys of a LeRobot checkpoint with the same down_dims count");
        let stats = keys_of(&out.join("policy_preprocessor_step_3_normalizer_processor.safetensors"));
        assert!(stats.contains("observation.state.min") && stats.contains("observation.environment_state.max") && stats.contains("action.max"));

        // The same actions from the same raw windows and noise (DDPM draws its step noise from the seed).
        let obs = {
            let _rng = diffpolicy::torch_rng_lock();
            tch::manual_seed(5);
            Tensor::rand([3, 2, 20], (Kind::Float, Device::Cpu)) * 400.0 + 50.0
        };
        let noise = {
            let _rng = diffpolicy::torch_rng_lock();
            tch::manual_seed(6);
            Tensor::randn([3, 16, 2], (Kind::Float, Device::Cpu))
        };
        let ours_in: BTreeMap<String, Tensor> = [("obs".into(), obs.shallow_clone()), ("noise".into(), noise.shallow_clone())].into();
        let lerobot_in: BTreeMap<String, Tensor> = [
            ("observation.state".into(), obs.narrow(2, 18, 2).contiguous()),
            ("observation.environment_state".into(), obs.narrow(2, 0, 18).contiguous()),
            ("noise".into(), noise.shallow_clone()),
        ]
        .into();
        let opts = PredictOptions { seed: 11, ..Default::default() };
        let (a, _) = predict_tensors(&ckpt, &ours_in, &opts).unwrap();
        let (b, fmt) = predict_tensors(&out, &lerobot_in, &opts).unwrap();
        assert_eq!(fmt, CheckpointFormat::LeRobot);
        assert_eq!(a.size(), vec![3, 8, 2]);
        assert_close(&b, &a, &format!("{sampler}: exported policy vs ours"));
        if sampler == "ddim" {
            let windows: BTreeMap<String, Tensor> = lerobot_in.iter().filter(|(k, _)| *k != "noise").map(|(k, v)| (k.clone(), v.shallow_clone())).collect();
            dump_for_lerobot("lowdim-ddim", &out, &windows, &noise, &a);
        }

        // An existing folder is never overwritten.
        let again = export_lerobot(&policy, &cfg.lerobot_export_run(), &out, &ExportOptions::default()).err().unwrap();
        assert!(format!("{again:#}").contains("already exists"), "{again:#}");
        let bad = export_lerobot(&policy, &cfg.lerobot_export_run(), &run.join("x"), &ExportOptions { state_dims: Some(20) }).err().unwrap();
        assert!(format!("{bad:#}").contains("--state-dims 20"), "{bad:#}");
        assert!(!run.join("x").exists());
    }

    // Policies LeRobot's diffusion policy cannot express are refused by name.
    let bc = train("pusht-bc-cpu", &[], &dir.path().join("bc"));
    let (policy, cfg, _) = saved::load_policy(&bc, true).unwrap();
    let err = export_lerobot(&policy, &cfg.lerobot_export_run(), &dir.path().join("bc-out"), &ExportOptions::default()).err().unwrap();
    assert!(format!("{err:#}").contains("bc_mse"), "{err:#}");
}

/// The actions of `policy` and of its LeRobot export from the same raw windows and replayed noise.
fn both_ways(
    name: &str,
    policy: &diffpolicy::policy::Policy,
    exported: &Path,
    obs: &Tensor,
    images: &Tensor,
    lerobot_in: BTreeMap<String, Tensor>,
    steps: usize,
) -> (Tensor, Tensor) {
    use diffpolicy::diffusion::ReplayNoise;
    let b = obs.size()[0];
    let noise: Vec<Tensor> = {
        let _rng = diffpolicy::torch_rng_lock();
        tch::manual_seed(21);
        (0..=steps).map(|_| Tensor::randn([b, 16, 2], (Kind::Float, Device::Cpu))).collect()
    };
    let ours = tch::no_grad(|| policy.predict_action(obs, Some(images), steps, &mut ReplayNoise::new(copies(&noise)))).unwrap().action;
    let theirs = exported_actions(exported, &lerobot_in, &noise, steps);
    dump_for_lerobot(name, exported, &lerobot_in, &noise[0], &ours);
    (ours, theirs)
}

fn copies(noise: &[Tensor]) -> Vec<Tensor> {
    noise.iter().map(Tensor::shallow_clone).collect()
}

/// The actions of the exported folder, through our LeRobot loader.
fn exported_actions(exported: &Path, lerobot_in: &BTreeMap<String, Tensor>, noise: &[Tensor], steps: usize) -> Tensor {
    let loaded = diffpolicy::interop::LoadedPolicy::load(exported, Device::Cpu, None).unwrap();
    assert_eq!(loaded.spec().num_inference_steps, steps);
    loaded.predict(lerobot_in, &mut diffpolicy::diffusion::ReplayNoise::new(copies(noise))).unwrap().action
}

/// With `DIFFPOLICY_EXPORT_DUMP=DIR`, keeps the export and its inputs for lerobot itself:
/// DIR/`name`/pretrained_model and DIR/`name`/io.safetensors (`raw.<feature>` windows, `noise`
/// x_T, `expected.actions` ours), which `python/check_lerobot_export.py` runs through lerobot.
fn dump_for_lerobot(name: &str, exported: &Path, inputs: &BTreeMap<String, Tensor>, x_t: &Tensor, actions: &Tensor) {
    let Some(root) = std::env::var_os("DIFFPOLICY_EXPORT_DUMP") else { return };
    let dir = Path::new(&root).join(name);
    std::fs::create_dir_all(dir.join("pretrained_model")).unwrap();
    for e in std::fs::read_dir(exported).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), dir.join("pretrained_model").join(e.file_name())).unwrap();
    }
    let mut io: Vec<(String, Tensor)> = inputs.iter().map(|(k, v)| (format!("raw.{k}"), v.contiguous())).collect();
    io.push(("noise".into(), x_t.contiguous()));
    io.push(("expected.actions".into(), actions.contiguous()));
    diffpolicy::nn::save_safetensors_atomic(dir.join("io.safetensors"), &io).unwrap();
}

/// The exported policy's actions `got` against ours, `want`: the same maths through another
/// loader, relative to the actions' scale.
fn assert_close(got: &Tensor, want: &Tensor, what: &str) {
    diffpolicy::fixtures::check_close(what, got, want, diffpolicy::fixtures::tol::SAME_MATH).unwrap();
}

/// A trained image Push-T policy exports to exactly the fixture's files, weight keys, statistics
/// keys and config fields (the fixture is a LeRobot image policy), and reads back to its actions.
#[test]
fn an_image_policy_exports_to_the_fixtures_layout_and_reads_back_to_the_same_actions() {
    let dir = tempfile::tempdir().unwrap();
    let ckpt = train(
        "pusht-image-cpu",
        &[
            "train.steps=3",
            "train.batch_size=4",
            "train.max_train_episodes=2",
            "policy.unet.down_dims=[8, 16, 32]",
            "policy.scheduler.sampler=\"ddim\"",
            "eval.num_inference_steps=4",
        ],
        &dir.path().join("run"),
    );
    let (policy, cfg, _) = saved::load_policy(&ckpt, true).unwrap();
    let out = dir.path().join("pretrained_model");
    let summary = export_lerobot(&policy, &cfg.lerobot_export_run(), &out, &ExportOptions::default()).unwrap();
    assert_eq!((summary.state_dims, summary.env_dims, summary.cameras.clone()), (2, 0, vec!["observation.image".to_string()]));

    let fixture = diffpolicy::fixtures::fixture("lerobot_diffusion_small").unwrap().join("pretrained_model");
    for file in ["model.safetensors", "policy_preprocessor_step_3_normalizer_processor.safetensors", "policy_postprocessor_step_0_unnormalizer_processor.safetensors"] {
        assert_eq!(keys_of(&out.join(file)), keys_of(&fixture.join(file)), "{file}: the fixture's keys");
    }
    assert_eq!(json_keys(&out.join("config.json")), fixture_config_keys(&fixture));
    let config: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("config.json")).unwrap()).unwrap();
    let want: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(fixture.join("config.json")).unwrap()).unwrap();
    for field in ["input_features", "output_features", "normalization_mapping", "crop_shape", "crop_is_random", "use_group_norm", "spatial_softmax_num_keypoints"] {
        assert_eq!(config[field], want[field], "config.json `{field}`");
    }
    let stats = diffpolicy::nn::read_safetensors(&out.join("policy_preprocessor_step_3_normalizer_processor.safetensors")).unwrap();
    assert!(stats["observation.image.mean"].equal(&Tensor::full([3, 1, 1], 0.5, (Kind::Float, Device::Cpu))));

    let (obs, images) = {
        let _rng = diffpolicy::torch_rng_lock();
        tch::manual_seed(8);
        (Tensor::rand([2, 2, 2], (Kind::Float, Device::Cpu)) * 400.0 + 50.0, Tensor::rand([2, 2, 1, 3, 96, 96], (Kind::Float, Device::Cpu)))
    };
    let lerobot_in = BTreeMap::from([("observation.state".to_string(), obs.shallow_clone()), ("observation.image".to_string(), images.squeeze_dim(2))]);
    let (a, b) = both_ways("image", &policy, &out, &obs, &images, lerobot_in, 4);
    assert_close(&b, &a, "image Push-T: exported policy vs ours");
}

/// Two cameras with their own BatchNorm encoders, diffusion_policy's images-first condition and
/// an observation split into environment state and state: the export reorders the condition to
/// LeRobot's [state ‖ cameras ‖ env] and computes the same actions.
#[test]
fn a_two_camera_images_first_policy_exports_with_the_condition_reordered() {
    use diffpolicy::data::normalizer::LinearNormalizer;
    use diffpolicy::policy::Policy;
    let cfg = RunConfig::preset("pusht-image-cpu")
        .unwrap()
        .with_overrides(&[
            "task.name=\"lerobot\"",
            "policy.image.cameras=[\"front\", \"wrist\"]",
            "policy.image.separate_encoder_per_camera=true",
            "policy.image.images_first=true",
            "policy.image.encoder.norm=\"batch_norm\"",
            "policy.image.encoder.crop_is_random=false",
            "policy.unet.down_dims=[8, 16, 32]",
            "policy.unet.diffusion_step_embed_dim=16",
            "policy.scheduler.sampler=\"ddim\"",
            "eval.num_inference_steps=3",
        ].map(String::from))
        .unwrap();
    let (obs_data, act_data): (Vec<f32>, Vec<f32>) = ((0..400).map(|i| (i * 37 % 101) as f32).collect(), (0..200).map(|i| (i * 13 % 51) as f32 * 3.0).collect());
    let normalizer = LinearNormalizer::fit_fields(&[("obs", &obs_data, 4), ("action", &act_data, 2)]).unwrap();
    let mut policy = {
        let _rng = diffpolicy::torch_rng_lock();
        tch::manual_seed(4);
        Policy::new(&cfg.policy, 4, 2, normalizer, Device::Cpu).unwrap()
    };
    // Non-trivial BatchNorm statistics, so that exporting them is checked too.
    {
        let _rng = diffpolicy::torch_rng_lock();
        tch::no_grad(|| {
            for (name, mut t) in policy.vs_mut().variables() {
                if name.ends_with("running_var") {
                    let _ = t.copy_(&(t.rand_like() + 0.5));
                } else if name.ends_with("running_mean") {
                    let _ = t.copy_(&(t.randn_like() * 0.1));
                }
            }
        });
    }
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("pretrained_model");
    let summary = export_lerobot(&policy, &cfg.lerobot_export_run(), &out, &ExportOptions { state_dims: Some(2) }).unwrap();
    assert_eq!(summary.cameras, vec!["observation.images.front".to_string(), "observation.images.wrist".to_string()]);
    assert_eq!(summary.env_dims, 2);
    let keys = keys_of(&out.join("model.safetensors"));
    assert!(keys.contains("diffusion.rgb_encoder.1.backbone.1.running_var") && keys.contains("diffusion.rgb_encoder.0.backbone.1.num_batches_tracked"));
    let config: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("config.json")).unwrap()).unwrap();
    assert_eq!((config["use_group_norm"].clone(), config["use_separate_rgb_encoder_per_camera"].clone()), (false.into(), true.into()));

    let (obs, images) = {
        let _rng = diffpolicy::torch_rng_lock();
        tch::manual_seed(9);
        (Tensor::rand([3, 2, 4], (Kind::Float, Device::Cpu)) * 100.0, Tensor::rand([3, 2, 2, 3, 96, 96], (Kind::Float, Device::Cpu)))
    };
    let lerobot_in = BTreeMap::from([
        ("observation.state".to_string(), obs.narrow(2, 2, 2).contiguous()),
        ("observation.environment_state".to_string(), obs.narrow(2, 0, 2).contiguous()),
        ("observation.images.front".to_string(), images.select(2, 0)),
        ("observation.images.wrist".to_string(), images.select(2, 1)),
    ]);
    let copy = |m: &BTreeMap<String, Tensor>| m.iter().map(|(k, v)| (k.clone(), v.shallow_clone())).collect::<BTreeMap<_, _>>();
    let (a, b) = both_ways("two-cameras", &policy, &out, &obs, &images, copy(&lerobot_in), 3);
    assert_close(&b, &a, "two cameras, images first: exported policy vs ours");
    // The cameras are not interchangeable: swapped inputs give other actions (the test can fail).
    let lerobot_in_copy = copy(&lerobot_in);
    let mut swapped = lerobot_in;
    let front = swapped.remove("observation.images.front").unwrap();
    let wrist = swapped.insert("observation.images.wrist".to_string(), front).unwrap();
    swapped.insert("observation.images.front".to_string(), wrist);
    let noise: Vec<Tensor> = (0..=3).map(|_| Tensor::zeros([3, 16, 2], (Kind::Float, Device::Cpu))).collect();
    let (same, c) = (exported_actions(&out, &lerobot_in_copy, &noise, 3), exported_actions(&out, &swapped, &noise, 3));
    assert!((&same - &c).abs().max().double_value(&[]) > 1e-4, "swapping the cameras must change the actions");
}
