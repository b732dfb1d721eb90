//! The Python client's own tests (clients/python/tests), run against this build's
//! `diffpolicy serve`, which each test module starts itself on a free port: on the LeRobot
//! fixture, and, for the execution strategies (real-time chunking guides our own sampler), on a
//! tiny diffusion checkpoint of ours trained here.
use std::process::Command;

/// A DDIM-8 diffusion checkpoint on Push-T keypoints (T_o 2, horizon 16, T_e 8), 3 steps of training.
fn tiny_checkpoint(dir: &std::path::Path) -> std::path::PathBuf {
    let o = ["policy.unet.down_dims=[8, 16]", "policy.unet.diffusion_step_embed_dim=8", "policy.scheduler.sampler=\"ddim\"", "eval.num_inference_steps=8"];
    diffpolicy::jobs::tiny_checkpoint(dir, "pusht-dp-cpu", &o).unwrap()
}

#[test]
fn python_client_tests_pass_against_a_real_server() {
    let root = diffpolicy::fixtures::workspace_root();
    let client = root.join("clients/python");
    let dir = tempfile::tempdir().unwrap();
    let checkpoint = tiny_checkpoint(dir.path());
    let out = Command::new(diffpolicy::interop::diffusion_policy::python_interpreter())
        .args(["-m", "unittest", "discover", "-v", "-s"])
        .arg(client.join("tests"))
        .env("DIFFPOLICY_BIN", env!("CARGO_BIN_EXE_diffpolicy"))
        .env("DIFFPOLICY_TEST_CHECKPOINT", &checkpoint)
        .env("PYTHONPATH", &client)
        .output()
        .expect("running python");
    let log = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    println!("{log}");
    assert!(out.status.success(), "the Python client tests failed:\n{log}");
    assert!(log.contains("Ran 14 tests"), "expected the fourteen client tests to run (four of them TLS and tokens, two the execution strategies):\n{log}");
    assert!(!log.contains("skipped"), "no client test may be skipped:\n{log}");
}
