//! `dataset convert` from robomimic hdf5 to the zarr replay buffer: every `obs/<key>`, the
//! actions (delta and absolute) and the states land in `data/`, byte for byte, with one episode
//! per demo in robomimic's order; a filter keeps its mask's demos; bad requests are named.
use std::path::{Path, PathBuf};

use diffpolicy_replay_buffer::{ColumnData, ReplayBuffer};
use diffpolicy_robomimic::convert::hdf5_to_zarr;
use diffpolicy_robomimic::{ArrayData, RobomimicFile};

fn data(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests").join("data").join(name)
}

fn same(col: &ColumnData, a: &ArrayData) -> bool {
    match (col, a) {
        (ColumnData::F32(x), ArrayData::F32(y)) => x.iter().map(|v| v.to_bits()).eq(y.iter().map(|v| v.to_bits())),
        (ColumnData::F64(x), ArrayData::F64(y)) => x.iter().map(|v| v.to_bits()).eq(y.iter().map(|v| v.to_bits())),
        (ColumnData::U8(x), ArrayData::U8(y)) => x == y,
        (ColumnData::I64(x), ArrayData::I64(y)) => x == y,
        _ => false,
    }
}

#[test]
fn a_robomimic_file_converts_to_a_replay_buffer_exactly() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out.zarr");
    let mut calls = Vec::new();
    let c = hdf5_to_zarr(&data("robomimic_fixture.hdf5"), &out, None, false, &mut |d, t| calls.push((d, t))).unwrap();
    let file = RobomimicFile::open(data("robomimic_fixture.hdf5")).unwrap();
    assert_eq!(c.episodes, file.demos().len());
    assert_eq!(calls.last(), Some(&(c.episodes, c.episodes)), "progress reaches the end");
    let rb = ReplayBuffer::open(&out).unwrap();
    assert_eq!(rb.n_episodes(), file.demos().len());
    for (i, name) in file.demos().iter().enumerate() {
        let demo = file.read_demo(name).unwrap();
        let rows = rb.episode_range(i).unwrap();
        assert_eq!(rows.len(), demo.num_samples, "{name}: episode length");
        for (key, a) in &demo.obs {
            assert!(same(&rb.read_rows_column(key, rows.clone()).unwrap(), a.data()), "{name}: data/{key} differs from obs/{key}");
        }
        assert!(same(&rb.read_rows_column("action", rows.clone()).unwrap(), demo.actions.data()), "{name}: action");
        if let Some(abs) = &demo.actions_abs {
            assert!(same(&rb.read_rows_column("action_abs", rows.clone()).unwrap(), abs.data()), "{name}: action_abs");
        }
        if let Some(s) = &demo.states {
            assert!(same(&rb.read_rows_column("states", rows.clone()).unwrap(), s.data()), "{name}: states");
        }
    }
    // An existing output is refused unless asked to overwrite.
    let e = hdf5_to_zarr(&data("robomimic_fixture.hdf5"), &out, None, false, &mut |_, _| {}).unwrap_err().to_string();
    assert!(e.contains("out.zarr"), "{e}");
    hdf5_to_zarr(&data("robomimic_fixture.hdf5"), &out, None, true, &mut |_, _| {}).unwrap();
}

#[test]
fn a_filter_keeps_its_masks_demos_and_an_unknown_one_is_named() {
    let file = RobomimicFile::open(data("robomimic_fixture.hdf5")).unwrap();
    let (mask, demos) = file.masks().iter().next().map(|(k, v)| (k.clone(), v.clone())).expect("the fixture has masks");
    let dir = tempfile::tempdir().unwrap();
    let c = hdf5_to_zarr(&data("robomimic_fixture.hdf5"), &dir.path().join("m.zarr"), Some(&mask), false, &mut |_, _| {}).unwrap();
    assert_eq!(c.episodes, demos.len());
    let e = hdf5_to_zarr(&data("robomimic_fixture.hdf5"), &dir.path().join("x.zarr"), Some("nope"), false, &mut |_, _| {}).unwrap_err().to_string();
    assert!(e.contains("mask/nope") && e.contains("robomimic_fixture.hdf5"), "{e}");
    assert!(!dir.path().join("x.zarr").exists(), "nothing written for a bad filter");
}
