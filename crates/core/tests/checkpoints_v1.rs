//! Checkpoints written by an older diffpolicy keep loading and predicting the same: one of each
//! policy kind, written by commit 4809b21 (before the crate split and the policy trait), with the
//! actions that build predicted from a fixed window (tests/data/checkpoints_v1/make.sh says how).
use std::path::PathBuf;

use diffpolicy::config::PolicyKind;
use diffpolicy::diffusion::TorchNoise;
use diffpolicy::fixtures::{check_close, tol};
use diffpolicy::interop::predict::{predict_tensors, PredictOptions};
use diffpolicy::nn::read_safetensors;
use diffpolicy::train::saved;
use tch::Tensor;

fn data(name: &str) -> PathBuf {
    PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").unwrap_or_else(|_| env!("CARGO_MANIFEST_DIR").to_string())).join("tests/data/checkpoints_v1").join(name)
}

#[test]
fn every_kind_predicts_what_it_predicted_when_written() {
    let inputs = read_safetensors(data("input.safetensors")).expect("input.safetensors");
    let opts = PredictOptions::default(); // seed 0, the checkpoint's own step count, as make.sh ran it
    for (name, kind) in [
        ("diffusion", PolicyKind::Diffusion),
        ("diffusion_ddim", PolicyKind::Diffusion),
        ("transformer", PolicyKind::Diffusion),
        ("bc_mse", PolicyKind::BcMse),
        ("ibc", PolicyKind::Ibc),
        ("edm", PolicyKind::Edm),
        ("consistency", PolicyKind::Consistency),
    ] {
        let ckpt = data(&format!("{name}.safetensors"));
        let (policy, cfg, _) = saved::load_policy(&ckpt, true).unwrap_or_else(|e| panic!("{name}: {e:#}"));
        assert_eq!(policy.kind(), kind, "{name}");
        assert_eq!(cfg.policy.kind, kind, "{name}");
        let (actions, _) = predict_tensors(&ckpt, &inputs, &opts).unwrap_or_else(|e| panic!("{name}: {e}"));
        let want = read_safetensors(data(&format!("{name}.actions.safetensors"))).expect("actions");
        let d = check_close(name, &actions, &want["actions"], tol::SAME_MATH).unwrap_or_else(|e| panic!("{e}"));
        println!("{name}: {d}");
    }
}

#[test]
fn the_recurrent_kind_loads_and_steps() {
    let (policy, cfg, state) = saved::load_policy(&data("lstm_gmm.safetensors"), true).expect("lstm_gmm");
    assert_eq!((policy.kind(), cfg.policy.kind), (PolicyKind::LstmGmm, PolicyKind::LstmGmm));
    assert!(policy.is_recurrent());
    assert_eq!((state.step, state.obs_dim, state.action_dim), (2, 2, 2));
    let obs = Tensor::from_slice(&[0.0f32, -0.5, 0.1, -0.3]).reshape([2, 2]);
    let mut rnn = None;
    let a = {
        let _rng = diffpolicy::torch_rng_lock();
        tch::manual_seed(0);
        policy.step_recurrent(&obs, &mut rnn, &mut TorchNoise).expect("step")
    };
    assert_eq!(a.size(), vec![2, 2]);
    assert_eq!(a.isfinite().all().int64_value(&[]), 1);
}
