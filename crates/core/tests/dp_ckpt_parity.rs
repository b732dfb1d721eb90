//! diffusion_policy checkpoint parity: `dp_lowdim_ckpt/checkpoints/latest.ckpt` (converted by
//! `python/convert_dp_ckpt.py` with the venv's torch) with the raw `obs` and `noise` of
//! `io.safetensors` reproduces the EMA policy's `expected.action` to 1e-4.
use diffpolicy::diffusion::TorchNoise;
use diffpolicy::fixtures::fixture;
use diffpolicy::interop::{predict_tensors, CheckpointFormat, DpLowdimPolicy, PredictOptions};
use diffpolicy::nn::read_safetensors;
use tch::Device;

#[test]
fn reproduces_diffusion_policy_actions() {
    let ckpt = fixture("dp_lowdim_ckpt/checkpoints/latest.ckpt").expect("the diffusion_policy fixture is required");
    let io = read_safetensors(fixture("dp_lowdim_ckpt/io.safetensors").unwrap()).unwrap();
    let policy = DpLowdimPolicy::load_ckpt(&ckpt, Device::Cpu).unwrap();
    assert_eq!(policy.config.state_dict, "ema_model", "cfg.training.use_ema is true in the fixture");
    let got = policy.predict(&io["obs"], Some(&io["noise"]), None, &mut TorchNoise).unwrap();
    let expected = &io["expected.action"];
    assert_eq!(got.size(), expected.size());
    let err = (&got - expected).abs().max().double_value(&[]);
    println!("dp_lowdim_ckpt: max |action - expected.action| = {err:.3e} over {:?}", got.size());
    assert!(err < 1e-4, "max abs error {err:e}");

    // The same through `predict`'s dispatch on the .ckpt path.
    assert_eq!(CheckpointFormat::detect(&ckpt).unwrap(), CheckpointFormat::DiffusionPolicyCkpt);
    let (again, _) = predict_tensors(&ckpt, &io, &PredictOptions::default()).unwrap();
    assert_eq!((&again - &got).abs().max().double_value(&[]), 0.0);
}
