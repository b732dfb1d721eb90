//! The Python client's own tests (clients/python/tests), run against this build's
//! `diffpolicy serve`, which each test module starts itself on a free port.
use std::process::Command;

#[test]
fn python_client_tests_pass_against_a_real_server() {
    let root = diffpolicy::fixtures::workspace_root();
    let client = root.join("clients/python");
    let out = Command::new(diffpolicy::interop::diffusion_policy::python_interpreter())
        .args(["-m", "unittest", "discover", "-v", "-s"])
        .arg(client.join("tests"))
        .env("DIFFPOLICY_BIN", env!("CARGO_BIN_EXE_diffpolicy"))
        .env("PYTHONPATH", &client)
        .output()
        .expect("running python");
    let log = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    println!("{log}");
    assert!(out.status.success(), "the Python client tests failed:\n{log}");
    assert!(log.contains("Ran 12 tests"), "expected the twelve client tests to run (four of them TLS and tokens):\n{log}");
}
