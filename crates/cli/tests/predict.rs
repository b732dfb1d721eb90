//! `diffpolicy predict` end to end on the LeRobot fixture: the raw windows and noise of
//! `io.safetensors` in, `actions` out, equal to lerobot's `expected.actions` to 1e-5 of their scale
//! (`fixtures::tol`).
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use diffpolicy::fixtures::{check_close, fixture, tol};
use diffpolicy::nn::{read_safetensors, save_safetensors_atomic};

/// A fresh scratch folder for this test process.
fn scratch(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("diffpolicy-cli-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// Runs `diffpolicy predict --checkpoint MODEL --input INP --output OUT`.
fn predict(model: &Path, inp: &Path, out: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_diffpolicy"))
        .arg("predict")
        .arg("--checkpoint")
        .arg(model)
        .arg("--input")
        .arg(inp)
        .arg("--output")
        .arg(out)
        .output()
        .unwrap()
}

#[test]
fn predict_reproduces_lerobot_fixture() {
    let model = fixture("lerobot_diffusion_small/pretrained_model").expect("the LeRobot fixture is required");
    let io = read_safetensors(fixture("lerobot_diffusion_small/io.safetensors").unwrap()).unwrap();
    let dir = scratch("predict");
    // IN: the feature-named windows and the noise, as a user would record them.
    let input: Vec<(String, &tch::Tensor)> = io
        .iter()
        .filter_map(|(k, t)| k.strip_prefix("raw.").map(|k| (k.to_string(), t)).or_else(|| (k == "noise").then(|| (k.clone(), t))))
        .collect();
    let (inp, out) = (dir.join("in.safetensors"), dir.join("out.safetensors"));
    save_safetensors_atomic(&inp, &input).unwrap();

    let run = predict(&model, &inp, &out);
    assert!(run.status.success(), "predict failed: {}", String::from_utf8_lossy(&run.stderr));
    let got = read_safetensors(&out).unwrap();
    println!("diffpolicy predict: stdout: {}", String::from_utf8_lossy(&run.stdout).trim());
    check_close("diffpolicy predict: actions vs expected.actions", &got["actions"], &io["expected.actions"], tol::SAMPLER).unwrap();

    // A missing input feature is a clear error, not a crash.
    let only_state: Vec<(String, &tch::Tensor)> = input.iter().filter(|(k, _)| k == "observation.state").map(|(k, t)| (k.clone(), *t)).collect();
    save_safetensors_atomic(&inp, &only_state).unwrap();
    let run = predict(&model, &inp, &out);
    assert!(!run.status.success());
    let stderr = String::from_utf8_lossy(&run.stderr);
    assert!(stderr.contains("observation.image") && stderr.contains("missing"), "{stderr}");
    let _ = std::fs::remove_dir_all(&dir);
}
