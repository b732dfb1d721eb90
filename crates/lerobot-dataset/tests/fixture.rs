//! Against `../shared/fixtures/lerobot_dataset_v3`: a dataset written by lerobot 0.4.4 and what
//! `LeRobotDataset(root, delta_timestamps)[i]` returned for the indices of `expected.json`.
//! State, action and every pad flag must match exactly; bad data must fail naming the file.
use std::path::{Path, PathBuf};

use diffpolicy_lerobot_dataset::{DatasetError, LeRobotDataset, Values, Window, DEFAULT_TOLERANCE_S};
use safetensors::SafeTensors;

fn fixture_dir() -> PathBuf {
    let base = std::env::var_os("DIFFPOLICY_FIXTURES")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").unwrap_or_else(|_| env!("CARGO_MANIFEST_DIR").to_string())).join("../../../shared/fixtures"));
    let dir = base.join("lerobot_dataset_v3");
    assert!(dir.is_dir(), "fixture missing: {} (set DIFFPOLICY_FIXTURES)", dir.display());
    dir
}

fn expected_json() -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(fixture_dir().join("expected.json")).unwrap()).unwrap()
}

fn seconds(v: &serde_json::Value) -> Vec<f64> {
    v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect()
}

#[test]
fn reads_the_metadata() {
    let ds = LeRobotDataset::open(&fixture_dir().join("dataset")).unwrap();
    let exp = expected_json();
    assert_eq!(ds.len() as u64, exp["len"].as_u64().unwrap());
    assert_eq!(ds.info.fps, 10.0);
    assert_eq!(ds.episodes.len(), 3);
    assert_eq!(ds.episodes.iter().map(|e| e.length).sum::<i64>(), ds.len() as i64);
    let keys: Vec<&str> = ds.info.features.iter().map(|(k, _)| k).collect();
    assert_eq!(&keys[..3], ["observation.image", "observation.state", "action"]);
    assert!(ds.episodes[0].videos.contains_key("observation.image"));
    assert!(ds.stats["observation.state"]["min"].is_array());
}

#[test]
fn windows_match_lerobot_exactly() {
    let dir = fixture_dir();
    let ds = LeRobotDataset::open(&dir.join("dataset")).unwrap();
    let exp = expected_json();
    let bytes = std::fs::read(dir.join("expected.safetensors")).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let dts = &exp["delta_timestamps"];
    let mut checked = 0;
    for key in ["observation.state", "action"] {
        let w = Window::seconds(key, &seconds(&dts[key]), ds.info.fps, DEFAULT_TOLERANCE_S).unwrap();
        for i in exp["indices"].as_array().unwrap().iter().map(|x| x.as_i64().unwrap()) {
            let got = ds.window(i, key, &w).unwrap();
            let want = st.tensor(&format!("{i}.{key}")).unwrap();
            assert_eq!(got.shape, want.shape(), "{i}.{key} shape");
            let want_vals: Vec<f32> = want.data().chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
            assert_eq!(got.values, Values::F32(want_vals), "{i}.{key} values");
            let pad = st.tensor(&format!("{i}.{key}_is_pad")).unwrap();
            let want_pad: Vec<bool> = pad.data().iter().map(|&b| b != 0).collect();
            assert_eq!(got.is_pad, want_pad, "{i}.{key}_is_pad");
            checked += 1;
        }
    }
    // Not vacuous: some windows are padded at episode starts and ends.
    let w = Window::seconds("action", &seconds(&dts["action"]), 10.0, DEFAULT_TOLERANCE_S).unwrap();
    let last = exp["indices"].as_array().unwrap().last().unwrap().as_i64().unwrap();
    assert!(ds.window(last, "action", &w).unwrap().is_pad.iter().any(|&p| p));
    assert_eq!(checked, 2 * exp["indices"].as_array().unwrap().len());
}

#[test]
fn video_frames_match_lerobot_within_one_level() {
    let dir = fixture_dir();
    let ds = LeRobotDataset::open(&dir.join("dataset")).unwrap();
    let exp = expected_json();
    let bytes = std::fs::read(dir.join("expected.safetensors")).unwrap();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let key = "observation.image";
    let w = Window::seconds(key, &seconds(&exp["delta_timestamps"][key]), ds.info.fps, DEFAULT_TOLERANCE_S).unwrap();
    let mut worst: f64 = 0.0;
    for i in exp["indices"].as_array().unwrap().iter().map(|x| x.as_i64().unwrap()) {
        let got = ds.window(i, key, &w).unwrap();
        let want = st.tensor(&format!("{i}.{key}")).unwrap();
        assert_eq!(got.shape, want.shape(), "{i}.{key} shape");
        let Values::F32(got_vals) = &got.values else { panic!("images are float32") };
        let want_vals: Vec<f32> = want.data().chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
        let mad = got_vals.iter().zip(&want_vals).map(|(a, b)| f64::from((a - b).abs())).sum::<f64>() / want_vals.len() as f64 * 255.0;
        println!("{i}.{key}: mean |ours - lerobot| = {mad:.3} levels");
        worst = worst.max(mad);
        let pad = st.tensor(&format!("{i}.{key}_is_pad")).unwrap();
        assert_eq!(got.is_pad, pad.data().iter().map(|&b| b != 0).collect::<Vec<_>>(), "{i}.{key}_is_pad");
    }
    assert!(worst < 1.0, "mean absolute difference {worst:.3} levels (must be < 1)");
}

#[test]
fn the_loader_is_seeded_ordered_and_complete() {
    use diffpolicy_lerobot_dataset::{Loader, LoaderConfig};
    let ds = std::sync::Arc::new(LeRobotDataset::open(&fixture_dir().join("dataset")).unwrap());
    let windows = vec![
        ("observation.image".to_string(), Window::frames(vec![-1, 0])),
        ("observation.state".to_string(), Window::frames(vec![-1, 0])),
        ("action".to_string(), Window::frames((0..16).collect())),
    ];
    let cfg = |workers| LoaderConfig { batch_size: 32, workers, prefetch: 2, seed: 7, windows: windows.clone() };
    let one: Vec<_> = Loader::epoch(ds.clone(), &cfg(1), 0).map(Result::unwrap).collect();
    let three: Vec<_> = Loader::epoch(ds.clone(), &cfg(3), 0).map(Result::unwrap).collect();
    assert_eq!(one, three, "the same batches whatever the number of workers");
    let mut seen: Vec<i64> = one.iter().flat_map(|b| b.indices.clone()).collect();
    seen.sort_unstable();
    assert_eq!(seen, (0..ds.len() as i64).collect::<Vec<_>>(), "every frame once per epoch");
    assert_eq!(one.len(), 10); // 313 frames in batches of 32
    assert_eq!(one[0].values["observation.image"].0, [32, 2, 3, 96, 96]);
    let other: Vec<_> = Loader::epoch(ds.clone(), &cfg(2), 1).map(Result::unwrap).collect();
    assert_ne!(one[0].indices, other[0].indices, "another epoch, another order");
    // A batch holds exactly the items of its indices.
    let b = &one[3];
    let i = b.indices[5];
    let w = ds.window(i, "action", &windows[2].1).unwrap();
    let Values::F32(want) = w.values else { panic!() };
    assert_eq!(&b.values["action"].1[5 * 32..6 * 32], &want[..]);
    assert_eq!(&b.is_pad["action"][5 * 16..6 * 16], &w.is_pad[..]);
}

/// A writable copy of the fixture dataset.
fn copy() -> tempfile::TempDir {
    fn cp(src: &Path, dst: &Path) {
        std::fs::create_dir_all(dst).unwrap();
        for e in std::fs::read_dir(src).unwrap() {
            let e = e.unwrap();
            let to = dst.join(e.file_name());
            if e.path().is_dir() {
                cp(&e.path(), &to);
            } else {
                std::fs::copy(e.path(), to).unwrap();
            }
        }
    }
    let tmp = tempfile::tempdir().unwrap();
    cp(&fixture_dir().join("dataset"), tmp.path());
    tmp
}

#[test]
fn bad_data_fails_naming_the_file_and_field() {
    // A truncated data parquet.
    let t = copy();
    let data = t.path().join("data/chunk-000/file-000.parquet");
    let len = std::fs::metadata(&data).unwrap().len();
    std::fs::OpenOptions::new().write(true).open(&data).unwrap().set_len(len / 2).unwrap();
    let e = LeRobotDataset::open(t.path()).unwrap_err();
    assert!(matches!(e, DatasetError::Format { .. }), "{e}");
    assert!(e.to_string().contains("data/chunk-000/file-000.parquet"), "{e}");

    // A feature in info.json that the data lacks.
    let t = copy();
    let info = t.path().join("meta/info.json");
    let mut v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&info).unwrap()).unwrap();
    v["features"]["observation.velocity"] = serde_json::json!({"dtype": "float32", "shape": [2], "names": null});
    std::fs::write(&info, serde_json::to_string(&v).unwrap()).unwrap();
    let e = LeRobotDataset::open(t.path()).unwrap_err();
    assert!(matches!(&e, DatasetError::MissingFeature { feature, .. } if feature == "observation.velocity"), "{e}");
    assert!(e.to_string().contains("file-000.parquet"), "{e}");

    // info.json declaring shape [3] for 2-d data is refused at open, naming the field.
    let t = copy();
    let info = t.path().join("meta/info.json");
    let mut v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&info).unwrap()).unwrap();
    v["features"]["observation.state"]["shape"] = serde_json::json!([3]);
    std::fs::write(&info, serde_json::to_string(&v).unwrap()).unwrap();
    let e = LeRobotDataset::open(t.path()).unwrap_err();
    assert!(matches!(&e, DatasetError::Field { field, .. } if field == "features.observation.state.shape"), "{e}");
    assert!(e.to_string().contains("meta/info.json") && e.to_string().contains("2 per frame"), "{e}");

    // A missing video file, and an index out of range.
    let t = copy();
    std::fs::remove_file(t.path().join("videos/observation.image/chunk-000/file-000.mp4")).unwrap();
    let ds = LeRobotDataset::open(t.path()).unwrap();
    let w = Window::frames(vec![-1, 0]);
    let e = ds.window(0, "observation.image", &w).unwrap_err();
    assert!(matches!(e, DatasetError::Io { .. }) && e.to_string().contains("videos/observation.image/chunk-000/file-000.mp4"), "{e}");
    let e = ds.window(ds.len() as i64, "observation.state", &w).unwrap_err();
    assert!(matches!(e, DatasetError::IndexOutOfRange { index: 313, len: 313 }), "{e}");
    let e = ds.window(0, "observation.nothing", &w).unwrap_err();
    assert!(e.to_string().contains("observation.nothing"), "{e}");

    // Offsets outside the tolerance.
    let e = Window::seconds("action", &[0.0, 0.05], 10.0, DEFAULT_TOLERANCE_S).unwrap_err();
    assert!(e.to_string().contains("0.05") && e.to_string().contains("action"), "{e}");

    // A version this reader does not know, and a v3.0 layout labelled v2.1 (whose v2.1 metadata
    // is then missing, by name).
    let t = copy();
    let mut v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(t.path().join("meta/info.json")).unwrap()).unwrap();
    v["codebase_version"] = "v1.6".into();
    std::fs::write(t.path().join("meta/info.json"), v.to_string()).unwrap();
    let e = LeRobotDataset::open(t.path()).unwrap_err();
    assert!(e.to_string().contains("v1.6") && e.to_string().contains("not supported"), "{e}");
    v["codebase_version"] = "v2.1".into();
    std::fs::write(t.path().join("meta/info.json"), v.to_string()).unwrap();
    let e = LeRobotDataset::open(t.path()).unwrap_err();
    assert!(e.to_string().contains("episodes.jsonl"), "{e}");
}

/// The long fuzz run's findings (crates/fuzz/findings), each put in place of the file it mutated
/// in a copy of the fixture: every one is an error naming that file, at once, not a panic or a
/// hang (three parquet decoder panics, a path template with a width `format!` cannot take, and an
/// MP4 with a nested size-0 box on which the demuxer looped forever).
#[test]
fn the_long_fuzz_runs_findings_are_errors_naming_the_file() {
    let findings = Path::new(env!("CARGO_MANIFEST_DIR")).join("../fuzz/findings");
    for (finding, replaces) in [
        ("parquet-dict-decoder-panic.parquet", "meta/episodes/chunk-000/file-000.parquet"),
        ("parquet-vlq-panic.parquet", "data/chunk-000/file-000.parquet"),
        ("parquet-byte-stream-split-panic.parquet", "data/chunk-000/file-000.parquet"),
        ("info-template-width-panic.json", "meta/info.json"),
        ("re_mp4-nested-size0-hang.mp4", "videos/observation.image/chunk-000/file-000.mp4"),
    ] {
        let t = copy();
        std::fs::copy(findings.join(finding), t.path().join(replaces)).unwrap();
        let t0 = std::time::Instant::now();
        let result = std::panic::catch_unwind(|| {
            let ds = LeRobotDataset::open(t.path())?;
            let n = ds.len() as i64;
            let req = diffpolicy_lerobot_dataset::ItemsRequest { obs: Window::frames(vec![-1, 0]), action: Window::frames((0..4).collect()), indices: vec![0, n / 2, (n - 1).max(0)], skip_video: false };
            diffpolicy_lerobot_dataset::items(&ds, &req).map(|_| ())
        });
        let e = result.unwrap_or_else(|_| panic!("{finding}: the reader panicked")).expect_err(finding).to_string();
        let file = Path::new(replaces).file_name().unwrap().to_string_lossy().into_owned();
        assert!(e.contains(&file), "{finding}: the error names no file: {e}");
        assert!(t0.elapsed() < std::time::Duration::from_secs(10), "{finding}: {:?}", t0.elapsed());
    }
}
