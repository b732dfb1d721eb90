//! `predict` on our own training checkpoints: the same actions as the loaded policy sampling
//! from the given initial noise, and clear errors for a missing `obs`.
use std::collections::BTreeMap;

use diffpolicy::config::RunConfig;
use diffpolicy::diffusion::ReplayNoise;
use diffpolicy::interop::predict::{predict_tensors, CheckpointFormat, PredictOptions};
use diffpolicy::train::{saved, TrainOptions};
use tch::{Device, Kind, Tensor};

#[test]
fn predict_reads_a_diffpolicy_checkpoint() {
    let cfg = RunConfig::preset("obstacle-tiny")
        .unwrap()
        .with_overrides(&["train.steps=20".into(), "policy.scheduler.sampler=\"ddim\"".into(), "train.threads=1".into()])
        .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let out = diffpolicy::jobs::prepare_and_train(&cfg, dir.path(), &TrainOptions { quiet: true, ..Default::default() }).unwrap();
    assert_eq!(CheckpointFormat::detect(&out.checkpoint).unwrap(), CheckpointFormat::Diffpolicy);

    let obs = Tensor::from_slice(&[0.0f32, -0.5, 0.01, -0.49, 0.1, -0.3, 0.12, -0.28]).reshape([2, 2, 2]);
    let noise = {
        let _rng = diffpolicy::torch_rng_lock();
        tch::manual_seed(7);
        Tensor::randn([2, 16, 2], (Kind::Float, Device::Cpu))
    };
    let inputs: BTreeMap<String, Tensor> = [("obs".to_string(), obs.shallow_clone()), ("noise".to_string(), noise.shallow_clone())].into();
    let opts = PredictOptions { num_inference_steps: Some(4), ..Default::default() };
    let (actions, _) = predict_tensors(&out.checkpoint, &inputs, &opts).unwrap();
    assert_eq!(actions.size(), vec![2, 8, 2]);

    let (policy, _, _) = saved::load_policy(&out.checkpoint, true).unwrap();
    let expected = policy.predict_action(&obs, None, 4, &mut ReplayNoise::new(vec![noise])).unwrap().action;
    let err = (&actions - &expected).abs().max().double_value(&[]);
    assert!(err == 0.0, "predict differs from the policy by {err}");

    let no_obs: BTreeMap<String, Tensor> = [("noise".to_string(), Tensor::zeros([2, 16, 2], (Kind::Float, Device::Cpu)))].into();
    let msg = format!("{}", predict_tensors(&out.checkpoint, &no_obs, &opts).err().unwrap());
    assert!(msg.contains("`obs`"), "{msg}");
}
