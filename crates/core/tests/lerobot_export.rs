//! `export --format lerobot`: a Push-T diffusion checkpoint written as a LeRobot
//! `pretrained_model/` has the fixture's files, keys and config fields, and our LeRobot loader
//! reads it back to the same actions as the checkpoint itself, from the same noise.
use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use diffpolicy::config::RunConfig;
use diffpolicy::interop::predict::{predict_tensors, CheckpointFormat, PredictOptions};
use diffpolicy::interop::{export_lerobot, ExportOptions};
use diffpolicy::train::{saved, TrainOptions};
use tch::{Device, Kind, Tensor};

fn train(preset: &str, extra: &[&str], dir: &Path) -> std::path::PathBuf {
    let zarr = diffpolicy::fixtures::shared_data_dir().join("pusht_expert_v0.zarr");
    let mut o: Vec<String> = vec![
        format!("task.dataset=\"{}\"", zarr.display()),
        "train.steps=30".into(),
        "train.batch_size=32".into(),
        "train.max_train_episodes=6".into(),
        "train.lr_warmup_steps=2".into(),
        "train.eval_every=0".into(),
        "train.threads=1".into(),
        "policy.unet.down_dims=[8, 16, 32]".into(), // three levels, as the fixture
        "policy.unet.diffusion_step_embed_dim=16".into(),
    ];
    o.extend(extra.iter().map(|s| s.to_string()));
    let cfg = RunConfig::preset(preset).unwrap().with_overrides(&o).unwrap();
    diffpolicy::jobs::prepare_and_train(&cfg, dir, &TrainOptions { quiet: true, ..Default::default() }).unwrap().checkpoint
}

fn keys_of(path: &Path) -> BTreeSet<String> {
    diffpolicy::nn::read_safetensors(path).unwrap().into_keys().collect()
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
        let summary = export_lerobot(&policy, &cfg, &out, &ExportOptions::default()).unwrap();
        assert_eq!((summary.state_dims, summary.env_dims), (2, 18));
        assert_eq!(CheckpointFormat::detect(&out).unwrap(), CheckpointFormat::LeRobot);

        // The fixture's files, and its config fields.
        let fixture = diffpolicy::fixtures::fixture("lerobot_diffusion_small").unwrap().join("pretrained_model");
        let names = |d: &Path| -> BTreeSet<String> {
            std::fs::read_dir(d).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect()
        };
        assert_eq!(names(&out), names(&fixture));
        assert_eq!(json_keys(&out.join("config.json")), json_keys(&fixture.join("config.json")));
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
        let scale = a.abs().max().double_value(&[]);
        let err = (&a - &b).abs().max().double_value(&[]);
        assert!(err <= 1e-5 * scale, "{sampler}: exported policy differs by {err} (actions up to {scale})");

        // An existing folder is never overwritten.
        let again = export_lerobot(&policy, &cfg, &out, &ExportOptions::default()).err().unwrap();
        assert!(format!("{again:#}").contains("already exists"), "{again:#}");
        let bad = export_lerobot(&policy, &cfg, &run.join("x"), &ExportOptions { state_dims: Some(20) }).err().unwrap();
        assert!(format!("{bad:#}").contains("--state-dims 20"), "{bad:#}");
        assert!(!run.join("x").exists());
    }

    // Policies LeRobot's diffusion policy cannot express are refused by name.
    let bc = train("pusht-bc-cpu", &[], &dir.path().join("bc"));
    let (policy, cfg, _) = saved::load_policy(&bc, true).unwrap();
    let err = export_lerobot(&policy, &cfg, &dir.path().join("bc-out"), &ExportOptions::default()).err().unwrap();
    assert!(format!("{err:#}").contains("bc_mse"), "{err:#}");
}
