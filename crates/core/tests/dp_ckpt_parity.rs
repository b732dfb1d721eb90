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
