//! The robomimic commands' errors a user meets first, through the binary: a simulator whose
//! Python sources are missing is named with the folder and the variable that places them, and
//! nothing is started.
use std::process::Command;

#[test]
fn a_missing_simulator_source_folder_is_named() {
    let tmp = tempfile::tempdir().unwrap();
    let gone = tmp.path().join("no-python-here");
    let out = tmp.path().join("demos.hdf5");
    let run = Command::new(env!("CARGO_BIN_EXE_diffpolicy"))
        .args(["robomimic", "demos", "--task", "lift", "--episodes", "1", "--out"])
        .arg(&out)
        .env("DIFFPOLICY_PYTHON_DIR", &gone)
        // The sources are checked first, before the venv and before Python is started.
        .env("DIFFPOLICY_ROBOSUITE_VENV", tmp.path().join("no-venv-either"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&run.stderr);
    assert!(!run.status.success(), "{err}");
    assert!(err.contains("robomimic_sim/worker.py") && err.contains(&gone.display().to_string()) && err.contains("DIFFPOLICY_PYTHON_DIR"), "{err}");
    assert!(!out.exists());
}
