//! The deploy binary end to end: `predict` on a stored checkpoint gives what the runtime's
//! library gives for the same windows and noise; bad inputs are refused naming the file and key.
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Command;

use diffpolicy_runtime::policy::{GaussianNoise, LoadOptions, NativePolicy};
use diffpolicy_runtime::weights::Weights;
use safetensors::tensor::{Dtype, TensorView};

fn checkpoint(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../core/tests/data/checkpoints_v1").join(name)
}

fn write(path: &Path, tensors: &[(&str, Vec<usize>, Vec<f32>)]) {
    let bytes: Vec<Vec<u8>> = tensors.iter().map(|(_, _, v)| v.iter().flat_map(|x| x.to_le_bytes()).collect()).collect();
    let views: Vec<(String, TensorView)> =
        tensors.iter().zip(&bytes).map(|((n, s, _), b)| (n.to_string(), TensorView::new(Dtype::F32, s.clone(), b).unwrap())).collect();
    std::fs::write(path, safetensors::serialize(views, &None::<HashMap<String, String>>).unwrap()).unwrap();
}

fn deploy(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_diffpolicy-deploy")).args(args).output().unwrap()
}

#[test]
fn predict_writes_the_runtimes_chunk_and_refuses_bad_inputs_by_name() {
    let ckpt = checkpoint("diffusion.safetensors");
    let policy = NativePolicy::load(&ckpt, &LoadOptions::default()).unwrap();
    let (b, to, d, h, da) = (3, policy.n_obs_steps, policy.obs_dim, policy.horizon, policy.action_dim);
    let obs: Vec<f32> = (0..b * to * d).map(|i| (i as f32 * 0.31).cos() * 0.6).collect();
    let mut x_t = vec![0.0f32; b * h * da];
    GaussianNoise::new(3).fill(&mut x_t);
    let dir = std::env::temp_dir().join(format!("diffpolicy-deploy-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (input, output) = (dir.join("in.safetensors"), dir.join("out.safetensors"));
    write(&input, &[("obs", vec![b, to, d], obs.clone()), ("noise", vec![b, h, da], x_t.clone())]);
    let c = ckpt.to_str().unwrap();
    let out = deploy(&["predict", "--checkpoint", c, "--input", input.to_str().unwrap(), "--output", output.to_str().unwrap(), "--steps", "6", "--seed", "9"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));

    // The library on the same windows, x_T from the input and the rest from the same seed.
    let mut first = Some(x_t);
    let mut g = GaussianNoise::new(9);
    let want = policy
        .predict_action(&obs, b, 6, &mut |z: &mut [f32]| match first.take() {
            Some(v) => z.copy_from_slice(&v),
            None => g.fill(z),
        })
        .unwrap();
    let bytes = std::fs::read(&output).unwrap();
    let (got, _) = Weights::from_safetensors(&bytes, &output).unwrap();
    assert_eq!(got.shape("actions").unwrap(), [b, policy.n_action_steps, da]);
    assert_eq!(got.values("actions").unwrap(), want.action, "bit-identical: the same code on the same draws");
    assert_eq!(got.values("action_pred").unwrap(), want.action_pred);

    // A window of the wrong width, a missing `obs`, and a kind the runtime does not run.
    write(&input, &[("obs", vec![b, to, d + 1], vec![0.0; b * to * (d + 1)])]);
    let err = String::from_utf8_lossy(&deploy(&["predict", "--checkpoint", c, "--input", input.to_str().unwrap(), "--output", output.to_str().unwrap()]).stderr).to_string();
    assert!(err.contains("in.safetensors") && err.contains("`obs`"), "{err}");
    write(&input, &[("observation", vec![b, to, d], obs)]);
    let err = String::from_utf8_lossy(&deploy(&["predict", "--checkpoint", c, "--input", input.to_str().unwrap(), "--output", output.to_str().unwrap()]).stderr).to_string();
    assert!(err.contains("no tensor `obs`"), "{err}");
    let edm = checkpoint("edm.safetensors");
    let out = deploy(&["info", "--checkpoint", edm.to_str().unwrap()]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("policy.kind = \"edm\""));
    std::fs::remove_dir_all(&dir).ok();
}
