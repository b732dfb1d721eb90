//! A short run of every fuzz target (a few seconds each, in its own process so that the memory
//! cap's abort is seen as a failure): regressions in the readers show in CI. The long runs are
//! in docs/RELIABILITY.md.
use std::process::Command;

#[test]
fn every_target_survives_a_short_run() {
    let bin = env!("CARGO_BIN_EXE_diffpolicy-fuzz");
    let seconds = std::env::var("DIFFPOLICY_FUZZ_SECONDS").unwrap_or_else(|_| "3".into());
    let mut failed = Vec::new();
    for name in diffpolicy_fuzz::targets::NAMES {
        let crash = tempfile::tempdir().unwrap();
        // A 10 s bound per case here (2 s in the long runs): the suite may share the machine,
        // and loading a whole pretrained_model/ takes ~0.3 s alone; a hang still fails.
        let out = Command::new(bin).args([name, "--seconds", &seconds, "--seed", "1", "--slow-ms", "10000", "--crash-dir"]).arg(crash.path()).output().expect("runs the fuzzer");
        let log = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
        println!("{log}");
        if !out.status.success() {
            let current = std::fs::read(crash.path().join("current")).unwrap_or_default();
            failed.push(format!("{name}: {} (last input {} bytes)\n{log}", out.status, current.len()));
        } else {
            assert!(log.contains(" cases in "), "{name}: no report:\n{log}");
        }
    }
    assert!(failed.is_empty(), "fuzz targets failed:\n{}", failed.join("\n"));
}
