//! `dataset convert`'s round trip on real data: the first episodes of
//! `../shared/data/pusht_expert_v0.zarr` → LeRobot v3.0 (AV1 video written by us) → zarr.
//! Everything but the camera must come back exactly; the camera within the AV1 loss.
use std::path::{Path, PathBuf};

use diffpolicy_lerobot_dataset::convert::{lerobot_to_zarr, zarr_key, zarr_to_lerobot, ZarrToLeRobot};
use diffpolicy_lerobot_dataset::{DatasetError, DatasetWriter, EpisodeData, FeatureSpec, LeRobotDataset, Values, Window, WriteOptions};
use diffpolicy_replay_buffer::{write_replay_buffer, ColumnData, Field, ReplayBuffer};

fn shared_zarr() -> PathBuf {
    let dir = std::env::var_os("DIFFPOLICY_SHARED_DATA").map(PathBuf::from).unwrap_or_else(|| PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").unwrap_or_else(|_| env!("CARGO_MANIFEST_DIR").to_string())).join("../../../shared/data"));
    let p = dir.join("pusht_expert_v0.zarr");
    assert!(p.is_dir(), "shared data missing: {} (set DIFFPOLICY_SHARED_DATA)", p.display());
    p
}

/// The first `n` episodes of the shared buffer as their own replay buffer.
fn slice(n: usize, out: &Path) -> ReplayBuffer {
    let rb = ReplayBuffer::open(shared_zarr()).unwrap();
    let end = rb.episode_ends()[n - 1] as usize;
    let keys: Vec<String> = rb.data_keys().iter().map(|k| k.trim_start_matches("data/").to_string()).collect();
    let cols: Vec<(String, Vec<u64>, ColumnData)> =
        keys.iter().map(|k| (k.clone(), rb.info(k).unwrap().shape[1..].to_vec(), rb.read_rows_column(k, 0..end).unwrap())).collect();
    let fields: Vec<Field<'_>> = cols.iter().map(|(k, s, d)| Field::new(k, s, d.as_column())).collect();
    let ends: Vec<i64> = rb.episode_ends()[..n].iter().map(|&e| e as i64).collect();
    write_replay_buffer(out, &fields, &ends, false).unwrap();
    ReplayBuffer::open(out).unwrap()
}

fn mad(a: &[u8], b: &[u8]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(&x, &y)| (f64::from(x) - f64::from(y)).abs()).sum::<f64>() / a.len() as f64
}

#[test]
fn zarr_to_lerobot_and_back() {
    let tmp = tempfile::tempdir().unwrap();
    let src = slice(3, &tmp.path().join("src.zarr"));
    let root = tmp.path().join("lerobot");
    let mut calls = 0;
    zarr_to_lerobot(src.path(), &root, &ZarrToLeRobot::default(), &mut |done, total| {
        calls += 1;
        assert!(done <= total && total == 3);
    })
    .unwrap();
    assert_eq!(calls, 3);
    assert!(!tmp.path().join(".lerobot.partial").exists(), "the partial folder must be renamed away");

    // Our reader opens it, with LeRobot's order and layout.
    let ds = LeRobotDataset::open(&root).unwrap();
    let keys: Vec<&str> = ds.info.features.iter().map(|(k, _)| k).collect();
    assert_eq!(keys, ["observation.image", "observation.keypoint", "observation.n_contacts", "observation.state", "action", "timestamp", "frame_index", "episode_index", "index", "task_index"]);
    assert_eq!(ds.len(), src.n_steps());
    assert_eq!(ds.episodes.iter().map(|e| e.length as usize).collect::<Vec<_>>(), src.episode_lengths());
    let state: Vec<f32> = src.read("state").unwrap();
    assert_eq!(ds.columns["observation.state"].values, Values::F32(state.clone()));
    assert_eq!(ds.columns["action"].values, Values::F32(src.read("action").unwrap()));
    assert_eq!(ds.columns["observation.keypoint"].width, 18);
    // Episode 1's first frame, through a delta_timestamps window: the same state, no pad.
    let first = src.episode_range(1).unwrap().start as i64;
    let w = ds.window(first, "observation.state", &Window::frames(vec![-1, 0])).unwrap();
    assert_eq!(w.is_pad, [true, false]);
    assert_eq!(w.values, Values::F32([&state[first as usize * 5..first as usize * 5 + 5]; 2].concat()));
    // meta/stats.json over all frames.
    let st = &ds.stats["observation.state"];
    let min0 = state.iter().step_by(5).copied().fold(f32::INFINITY, f32::min);
    assert_eq!(st["min"][0].as_f64(), Some(f64::from(min0)));
    assert_eq!(st["count"][0].as_u64(), Some(src.n_steps() as u64));
    assert_eq!(ds.stats["observation.image"]["mean"].as_array().map(Vec::len), Some(3));

    // The camera, decoded: within the AV1 loss of the original frames.
    let img: Vec<u8> = src.read("img").unwrap();
    let decoded = ds.camera_frames("observation.image").unwrap();
    let m = mad(&img, &decoded);
    eprintln!("camera mean absolute difference after AV1: {m:.3} levels");
    assert!(m < 1.5, "AV1 round trip too lossy: {m} levels");

    // And back to zarr: the same arrays, keypoints flattened to (18,).
    let back = ReplayBuffer::open(lerobot_to_zarr(&root, &tmp.path().join("back.zarr"), false).unwrap()).unwrap();
    assert_eq!(back.episode_ends(), src.episode_ends());
    assert_eq!(back.data_keys(), src.data_keys());
    for k in ["action", "state", "keypoint", "n_contacts"] {
        assert_eq!(back.read::<f32>(k).unwrap(), src.read::<f32>(k).unwrap(), "{k}");
    }
    assert_eq!(back.info("keypoint").unwrap().shape, [src.n_steps() as u64, 18]);
    assert_eq!(back.info("img").unwrap().shape, src.info("img").unwrap().shape);
    assert_eq!(back.read::<u8>("img").unwrap(), decoded);
    assert_eq!(zarr_key("observation.images.wrist"), "wrist");
}

#[test]
fn writer_refuses_bad_input_naming_it() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("ds");
    let spec = |key: &str, dtype: &str, shape: Vec<usize>| FeatureSpec { key: key.into(), dtype: dtype.into(), shape, names: serde_json::Value::Null };
    let opts = WriteOptions::default();

    let err = DatasetWriter::create(&root, 10.0, vec![spec("observation.image", "video", vec![95, 96, 3])], &opts).unwrap_err().to_string();
    assert!(err.contains("features.observation.image") && err.contains("even"), "{err}");
    let err = DatasetWriter::create(&root, 10.5, vec![spec("action", "float32", vec![2])], &opts).unwrap_err().to_string();
    assert!(err.contains("fps"), "{err}");
    let err = DatasetWriter::create(&root, 10.0, vec![spec("index", "int64", vec![1])], &opts).unwrap_err().to_string();
    assert!(err.contains("features.index"), "{err}");

    let mut w = DatasetWriter::create(&root, 10.0, vec![spec("observation.state", "float32", vec![2]), spec("action", "float32", vec![2])], &opts).unwrap();
    let mut ep = EpisodeData { task: "t".into(), ..EpisodeData::default() };
    ep.columns.insert("observation.state".into(), Values::F32(vec![0.0; 6]));
    let err = w.add_episode(&ep).unwrap_err().to_string();
    assert!(err.contains("`action`") && err.contains("missing"), "{err}");
    ep.columns.insert("action".into(), Values::F32(vec![0.0; 5]));
    let err = w.add_episode(&ep).unwrap_err().to_string();
    assert!(err.contains("`action`") && err.contains("5 values"), "{err}");
    ep.columns.insert("action".into(), Values::F64(vec![0.0; 6]));
    let err = w.add_episode(&ep).unwrap_err().to_string();
    assert!(err.contains("float64"), "{err}");
    ep.columns.insert("action".into(), Values::F32(vec![1.0; 6]));
    w.add_episode(&ep).unwrap();
    w.finish().unwrap();
    let ds = LeRobotDataset::open(&root).unwrap();
    assert_eq!(ds.len(), 3);
    assert!(ds.info.video_path.is_none());

    // An existing dataset is not replaced without overwrite.
    match DatasetWriter::create(&root, 10.0, vec![spec("action", "float32", vec![2])], &opts) {
        Err(DatasetError::Format { path, msg }) => assert!(path == root && msg.contains("exists"), "{msg}"),
        other => panic!("expected a refusal, got {other:?}"),
    }
    // A zarr that is not there is named.
    let err = zarr_to_lerobot(&tmp.path().join("nope.zarr"), &tmp.path().join("x"), &ZarrToLeRobot::default(), &mut |_, _| {}).unwrap_err().to_string();
    assert!(err.contains("nope.zarr"), "{err}");
}

#[test]
fn a_dataset_lerobot_wrote_converts_to_zarr() {
    let base = std::env::var_os("DIFFPOLICY_FIXTURES").map(PathBuf::from).unwrap_or_else(|| PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").unwrap_or_else(|_| env!("CARGO_MANIFEST_DIR").to_string())).join("../../../shared/fixtures"));
    let root = base.join("lerobot_dataset_v3/dataset");
    assert!(root.is_dir(), "fixture missing: {} (set DIFFPOLICY_FIXTURES)", root.display());
    let tmp = tempfile::tempdir().unwrap();
    let ds = LeRobotDataset::open(&root).unwrap();
    let zb = ReplayBuffer::open(lerobot_to_zarr(&root, &tmp.path().join("f.zarr"), false).unwrap()).unwrap();
    assert_eq!(zb.data_keys(), ["data/action", "data/img", "data/state"]);
    let ends: Vec<u64> = ds.episodes.iter().map(|e| e.dataset_to_index as u64).collect();
    assert_eq!(zb.episode_ends(), ends.as_slice());
    assert_eq!(Values::F32(zb.read("state").unwrap()), ds.columns["observation.state"].values);
    assert_eq!(Values::F32(zb.read("action").unwrap()), ds.columns["action"].values);
    assert_eq!(zb.read::<u8>("img").unwrap(), ds.camera_frames("observation.image").unwrap());
    // An existing output is refused and left alone.
    let err = lerobot_to_zarr(&root, &tmp.path().join("f.zarr"), false).unwrap_err().to_string();
    assert!(err.contains("f.zarr"), "{err}");
    assert_eq!(ReplayBuffer::open(tmp.path().join("f.zarr")).unwrap().n_steps(), ds.len());
}
