//! `diffpolicy dataset items` with the command line on the LeRobot v3.0 fixture: the
//! file holds `expected.safetensors`' keys with its shapes and dtypes, state/action/pads exactly
//! and images within one intensity level.
use std::process::Command;

use safetensors::SafeTensors;

#[test]
fn dataset_items_writes_what_lerobot_returns() {
    let fx = diffpolicy::fixtures::fixture("lerobot_dataset_v3").expect("fixture lerobot_dataset_v3");
    let exp: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(fx.join("expected.json")).unwrap()).unwrap();
    let indices: Vec<String> = exp["indices"].as_array().unwrap().iter().map(|x| x.to_string()).collect();
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("items.safetensors");
    let run = Command::new(env!("CARGO_BIN_EXE_diffpolicy"))
        .args(["dataset", "items", "--root"])
        .arg(fx.join("dataset"))
        .args(["--obs-offsets=-1,0", "--action-offsets=0..16", "--indices", &indices.join(","), "--output"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));

    let got_bytes = std::fs::read(&out).unwrap();
    let want_bytes = std::fs::read(fx.join("expected.safetensors")).unwrap();
    let (got, want) = (SafeTensors::deserialize(&got_bytes).unwrap(), SafeTensors::deserialize(&want_bytes).unwrap());
    let mut want_keys: Vec<String> = want.names().into_iter().filter(|k| !k.ends_with("source_image") && k.as_str() != "indices").cloned().collect();
    let mut got_keys: Vec<String> = got.names().into_iter().cloned().collect();
    want_keys.sort();
    got_keys.sort();
    assert_eq!(got_keys, want_keys);
    for k in &want_keys {
        let (g, w) = (got.tensor(k).unwrap(), want.tensor(k).unwrap());
        assert_eq!((g.dtype(), g.shape()), (w.dtype(), w.shape()), "{k}");
        if k.ends_with("observation.image") {
            let f = |b: &[u8]| b.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect::<Vec<_>>();
            let (a, b) = (f(g.data()), f(w.data()));
            let mad = a.iter().zip(&b).map(|(x, y)| f64::from((x - y).abs())).sum::<f64>() / a.len() as f64 * 255.0;
            assert!(mad < 1.0, "{k}: {mad:.3} levels");
        } else {
            assert_eq!(g.data(), w.data(), "{k}");
        }
    }
}

/// `diffpolicy dataset bench` runs the loader over the fixture and reports what it timed: the
/// sample count is the batches asked for times the batch size (the dataset wraps into a second
/// epoch), and a bad path is named.
#[test]
fn dataset_bench_reports_what_it_timed() {
    let fx = diffpolicy::fixtures::fixture("lerobot_dataset_v3").expect("fixture lerobot_dataset_v3");
    let tmp = tempfile::tempdir().unwrap();
    let json = tmp.path().join("bench.json");
    let run = Command::new(env!("CARGO_BIN_EXE_diffpolicy"))
        .args(["dataset", "bench", "--root"])
        .arg(fx.join("dataset"))
        .args(["--batch-size", "32", "--batches", "12", "--workers", "2", "--frame-cache", "64", "--json"])
        .arg(&json)
        .output()
        .unwrap();
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    // 313 frames in batches of 32: 10 per epoch, the last one short (25); 12 timed batches after
    // the warm-up are batches 2..=10 of epoch 0 and 1..=3 of epoch 1.
    assert_eq!(v["samples"], 8 * 32 + 25 + 3 * 32, "{v}");
    assert!(v["samples_per_s"].as_f64().unwrap() > 0.0, "{v}");

    let bad = Command::new(env!("CARGO_BIN_EXE_diffpolicy")).args(["dataset", "bench", "--root", "/nonexistent/ds"]).output().unwrap();
    assert!(!bad.status.success());
    let err = String::from_utf8_lossy(&bad.stderr);
    assert!(err.contains("/nonexistent/ds/meta/info.json") && err.matches("No such file").count() == 1, "{err}");
}
