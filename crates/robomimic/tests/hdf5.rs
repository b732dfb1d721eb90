//! Reading robomimic hdf5 files.
//!
//! `tests/data/robomimic_fixture.hdf5` was written by h5py and `robomimic_fixture.json` holds what
//! h5py reads back from it (every array's raw bytes); both were made by
//! `python/make_robomimic_hdf5_fixture.py crates/robomimic/tests/data` (see its docstring), so
//! this test needs no Python. The hostile files are written here with hdf5-metno.

use std::path::{Path, PathBuf};

use diffpolicy_robomimic::hdf5::{DemoRead, RobomimicFile};
use diffpolicy_robomimic::{Array, Dtype, RobomimicError};
use hdf5::types::VarLenUnicode;
use hdf5_metno as hdf5;
use serde_json::Value;

fn data(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests")
        .join("data")
        .join(name)
}

fn expected() -> Value {
    serde_json::from_str(&std::fs::read_to_string(data("robomimic_fixture.json")).unwrap()).unwrap()
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

fn assert_same(array: &Array, want: &Value, what: &str) {
    let dtype = Dtype::from_name(want["dtype"].as_str().unwrap()).unwrap();
    let shape: Vec<usize> = want["shape"]
        .as_array()
        .unwrap()
        .iter()
        .map(|d| d.as_u64().unwrap() as usize)
        .collect();
    assert_eq!(array.dtype(), dtype, "{what}: dtype");
    assert_eq!(array.shape(), shape.as_slice(), "{what}: shape");
    assert!(
        hex(&array.to_le_bytes()) == want["hex"].as_str().unwrap(),
        "{what}: the bytes differ from h5py's"
    );
}

#[test]
fn the_fixture_reads_exactly_what_h5py_reads() {
    let want = expected();
    let f = RobomimicFile::open(data("robomimic_fixture.hdf5")).unwrap();
    // As robomimic sorts: by the number, demo_2 before demo_10.
    assert_eq!(f.demos(), ["demo_0", "demo_2", "demo_10"]);
    let env = f.env_args();
    assert_eq!(env.env_name, want["env_args"]["env_name"]);
    assert_eq!(Value::from(env.env_type), want["env_args"]["type"]);
    assert_eq!(env.env_kwargs, want["env_args"]["env_kwargs"]);
    assert_eq!(f.total_attr(), want["total"].as_u64());
    for (name, demos) in want["masks"].as_object().unwrap() {
        let demos: Vec<&str> = demos
            .as_array()
            .unwrap()
            .iter()
            .map(|d| d.as_str().unwrap())
            .collect();
        assert_eq!(f.mask(name).unwrap(), demos.as_slice(), "mask {name}");
    }
    assert_eq!(f.masks().len(), 2);
    assert_eq!(f.mask("test"), None);

    let mut arrays_checked = 0;
    for (name, w) in want["demos"].as_object().unwrap() {
        let demo = f.read_demo(name).unwrap();
        assert_eq!(demo.name, *name);
        assert_eq!(Some(demo.num_samples as u64), w["num_samples"].as_u64());
        assert_eq!(demo.model_file.as_deref(), w["model_file"].as_str());
        let mut got: Vec<(String, &Array)> = vec![("actions".into(), &demo.actions)];
        for (key, a) in [
            ("actions_abs", &demo.actions_abs),
            ("rewards", &demo.rewards),
            ("dones", &demo.dones),
            ("states", &demo.states),
        ] {
            got.push((
                key.into(),
                a.as_ref().unwrap_or_else(|| panic!("{name}: no {key}")),
            ));
        }
        got.extend(demo.obs.iter().map(|(k, a)| (format!("obs/{k}"), a)));
        got.extend(
            demo.next_obs
                .iter()
                .map(|(k, a)| (format!("next_obs/{k}"), a)),
        );
        let want_arrays = w["arrays"].as_object().unwrap();
        let mut got_keys: Vec<&str> = got.iter().map(|(k, _)| k.as_str()).collect();
        got_keys.sort();
        let mut want_keys: Vec<&str> = want_arrays.keys().map(String::as_str).collect();
        want_keys.sort();
        assert_eq!(got_keys, want_keys, "{name}: keys");
        for (key, array) in got {
            assert_same(array, &want_arrays[&key], &format!("{name}/{key}"));
            arrays_checked += 1;
        }
        // Images stay u8 HWC, f32 stays f32.
        assert_eq!(
            demo.obs["robot0_eye_in_hand_image"].shape(),
            [demo.num_samples, 84, 84, 3]
        );
        assert_eq!(demo.obs["robot0_joint_pos"].dtype(), Dtype::F32);
        assert_eq!(demo.dones.as_ref().map(Array::dtype), Some(Dtype::I64));
    }
    assert_eq!(arrays_checked, 3 * (5 + 7 + 6));
}

#[test]
fn info_summarises_the_fixture() {
    let f = RobomimicFile::open(data("robomimic_fixture.hdf5")).unwrap();
    let info = f.info().unwrap();
    assert_eq!(info.demos, ["demo_0", "demo_2", "demo_10"]);
    assert_eq!(info.num_samples, [3, 2, 2]);
    assert_eq!(info.total_samples, 7);
    assert_eq!(info.total_attr, Some(7));
    assert_eq!(info.env_args.env_name, "PickPlaceCan");
    let key = |k: &str| {
        info.keys
            .iter()
            .find(|i| i.key == k)
            .unwrap_or_else(|| panic!("no {k}"))
    };
    assert_eq!(key("actions").step_shape, [7]);
    assert_eq!(key("actions").stored_dtype, "float64");
    assert_eq!(key("dones").step_shape, Vec::<usize>::new());
    assert_eq!(key("dones").stored_dtype, "int64");
    assert_eq!(key("obs/robot0_eye_in_hand_image").step_shape, [84, 84, 3]);
    assert_eq!(key("obs/robot0_eye_in_hand_image").dtype, Dtype::U8);
    assert_eq!(key("obs/robot0_joint_pos").stored_dtype, "float32");
    assert_eq!(key("states").demos, 3);
    assert!(info
        .keys
        .iter()
        .all(|k| k.key != "next_obs/robot0_eye_in_hand_image"));
    assert_eq!(info.keys.len(), 5 + 7 + 6);
    let text = info.to_string();
    assert!(text.contains("env: PickPlaceCan (type 1)"), "{text}");
    assert!(text.contains("demos: 3, samples: 7"), "{text}");
    assert!(text.contains("masks: train (2), valid (1)"), "{text}");
}

#[test]
fn read_demo_with_reads_only_what_is_asked() {
    let f = RobomimicFile::open(data("robomimic_fixture.hdf5")).unwrap();
    let what = DemoRead {
        obs_keys: Some(vec!["object".into(), "agentview_image".into()]),
        next_obs: false,
        states: false,
    };
    let demo = f.read_demo_with("demo_2", &what).unwrap();
    assert_eq!(
        demo.obs.keys().collect::<Vec<_>>(),
        ["agentview_image", "object"]
    );
    assert!(demo.next_obs.is_empty() && demo.states.is_none());
    assert_eq!(demo.obs["object"].shape(), [2, 10]);
    let full = f.read_demo("demo_2").unwrap();
    assert_eq!(demo.obs["object"], full.obs["object"]);

    let what = DemoRead {
        obs_keys: Some(vec!["nope".into()]),
        ..DemoRead::default()
    };
    let err = f.read_demo_with("demo_2", &what).unwrap_err();
    assert!(
        matches!(&err, RobomimicError::MissingDataset { group, key, .. } if group == "data/demo_2/obs" && key == "nope"),
        "{err}"
    );
    let err = f.read_demo("demo_99").unwrap_err();
    assert!(matches!(err, RobomimicError::NoSuchDemo { .. }), "{err}");
}

// --- hostile files, written here --------------------------------------------------------------

/// A valid one-demo file with `n` steps, for each test to break in one place.
struct Builder {
    dir: tempfile::TempDir,
    file: hdf5::File,
}

impl Builder {
    fn new(with_data: bool) -> Self {
        let dir = tempfile::tempdir().unwrap();
        let file = hdf5::File::create(dir.path().join("bad.hdf5")).unwrap();
        let b = Self { dir, file };
        if with_data {
            let data = b.file.create_group("data").unwrap();
            b.string_attr(
                &data,
                "env_args",
                r#"{"env_name": "Lift", "type": 1, "env_kwargs": {}}"#,
            );
            data.new_attr::<i64>()
                .create("total")
                .unwrap()
                .write_scalar(&3i64)
                .unwrap();
        }
        b
    }

    fn path(&self) -> PathBuf {
        self.dir.path().join("bad.hdf5")
    }

    fn string_attr(&self, g: &hdf5::Group, name: &str, value: &str) {
        let v: VarLenUnicode = value.parse().unwrap();
        g.new_attr::<VarLenUnicode>()
            .create(name)
            .unwrap()
            .write_scalar(&v)
            .unwrap();
    }

    fn demo(&self, name: &str, num_samples: i64) -> hdf5::Group {
        let g = self.file.create_group(&format!("data/{name}")).unwrap();
        g.new_attr::<i64>()
            .create("num_samples")
            .unwrap()
            .write_scalar(&num_samples)
            .unwrap();
        g
    }

    fn f64s(&self, g: &hdf5::Group, name: &str, shape: &[usize]) {
        let n: usize = shape.iter().product();
        let values: Vec<f64> = (0..n).map(|i| i as f64 * 0.5).collect();
        g.new_dataset::<f64>()
            .shape(shape)
            .create(name)
            .unwrap()
            .write_raw(&values)
            .unwrap();
    }

    /// A demo with actions (n, 7) and obs/object (n, 3).
    fn good_demo(&self, name: &str, n: usize) -> hdf5::Group {
        let g = self.demo(name, n as i64);
        self.f64s(&g, "actions", &[n, 7]);
        self.f64s(&g, "obs/object", &[n, 3]);
        g
    }

    fn done(self) -> (tempfile::TempDir, PathBuf) {
        let path = self.path();
        self.file.close().unwrap();
        (self.dir, path)
    }
}

/// Opens and reads every demo and the info: the first error.
fn read_all(path: &Path) -> Result<(), RobomimicError> {
    let f = RobomimicFile::open(path)?;
    for demo in f.demos() {
        f.read_demo(demo)?;
    }
    f.info()?;
    Ok(())
}

fn assert_names(err: &RobomimicError, path: &Path, parts: &[&str]) {
    let text = err.to_string();
    assert!(
        text.contains(&path.display().to_string()),
        "no file in: {text}"
    );
    for p in parts {
        assert!(text.contains(p), "no `{p}` in: {text}");
    }
}

#[test]
fn the_builder_makes_a_valid_file() {
    // The baseline the hostile tests break: without the break it reads.
    let b = Builder::new(true);
    b.good_demo("demo_0", 3);
    let (_dir, path) = b.done();
    read_all(&path).unwrap();
}

#[test]
fn truncated_files_are_errors() {
    let bytes = std::fs::read(data("robomimic_fixture.hdf5")).unwrap();
    let dir = tempfile::tempdir().unwrap();
    for cut in [
        0,
        8,
        100,
        2048,
        bytes.len() / 2,
        bytes.len() - 4096,
        bytes.len() - 1,
    ] {
        let path = dir.path().join(format!("cut_{cut}.hdf5"));
        std::fs::write(&path, &bytes[..cut]).unwrap();
        let err = read_all(&path).expect_err(&format!(
            "a file cut at {cut} of {} bytes read",
            bytes.len()
        ));
        assert!(
            err.to_string().contains(&path.display().to_string()),
            "{err}"
        );
    }
}

#[test]
fn a_missing_file_or_not_hdf5_is_an_open_error() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("absent.hdf5");
    assert!(matches!(
        RobomimicFile::open(&path),
        Err(RobomimicError::Open { .. })
    ));
    std::fs::write(&path, b"this is not an hdf5 file, just text").unwrap();
    let err = RobomimicFile::open(&path).unwrap_err();
    assert!(matches!(err, RobomimicError::Open { .. }), "{err}");
    assert_names(&err, &path, &[]);
}

#[test]
fn a_missing_data_group_is_named() {
    let b = Builder::new(false);
    b.file.create_group("mask").unwrap();
    let (_dir, path) = b.done();
    let err = read_all(&path).unwrap_err();
    assert!(
        matches!(&err, RobomimicError::MissingGroup { group, .. } if group == "data"),
        "{err}"
    );
    assert_names(&err, &path, &["`data`"]);
}

#[test]
fn wrong_rank_actions_are_named() {
    let b = Builder::new(true);
    let g = b.demo("demo_0", 3);
    b.f64s(&g, "actions", &[3]);
    let (_dir, path) = b.done();
    let err = read_all(&path).unwrap_err();
    assert!(
        matches!(&err, RobomimicError::WrongRank { group, key, shape, .. } if group == "data/demo_0" && key == "actions" && shape == &[3]),
        "{err}"
    );
    assert_names(&err, &path, &["data/demo_0/actions", "[3]", "rank 2"]);
}

#[test]
fn num_samples_disagreeing_with_the_arrays_is_named() {
    let b = Builder::new(true);
    let g = b.demo("demo_0", 4);
    b.f64s(&g, "actions", &[3, 7]);
    let (_dir, path) = b.done();
    let err = read_all(&path).unwrap_err();
    assert!(
        matches!(&err, RobomimicError::LengthMismatch { key, len: 3, expected: 4, .. } if key == "actions"),
        "{err}"
    );
    assert_names(&err, &path, &["data/demo_0/actions", "num_samples"]);
}

#[test]
fn an_obs_key_shorter_than_the_actions_is_named() {
    let b = Builder::new(true);
    let g = b.good_demo("demo_0", 3);
    b.f64s(&g, "obs/robot0_eef_pos", &[2, 3]);
    let (_dir, path) = b.done();
    let f = RobomimicFile::open(&path).unwrap();
    for err in [f.read_demo("demo_0").unwrap_err(), f.info().unwrap_err()] {
        assert!(
            matches!(&err, RobomimicError::LengthMismatch { group, key, len: 2, expected: 3, .. }
            if group == "data/demo_0/obs" && key == "robot0_eef_pos"),
            "{err}"
        );
    }
}

#[test]
fn garbage_env_args_are_named() {
    // Valid UTF-8, not JSON.
    let b = Builder::new(false);
    let group = b.file.create_group("data").unwrap();
    b.string_attr(
        &group,
        "env_args",
        "{\"env_name\": \"Lift\", \"type\": 1, oops",
    );
    b.good_demo("demo_0", 1);
    let (_dir, path) = b.done();
    let err = read_all(&path).unwrap_err();
    assert!(matches!(err, RobomimicError::EnvArgsJson { .. }), "{err}");
    assert_names(&err, &path, &["data/env_args"]);

    // JSON, but without env_name.
    let b = Builder::new(false);
    let group = b.file.create_group("data").unwrap();
    b.string_attr(&group, "env_args", r#"{"type": 1}"#);
    let (_dir, path) = b.done();
    let err = read_all(&path).unwrap_err();
    assert!(matches!(err, RobomimicError::EnvArgsJson { .. }), "{err}");
    assert!(err.to_string().contains("env_name"), "{err}");

    // Missing.
    let b = Builder::new(false);
    b.file.create_group("data").unwrap();
    let (_dir, path) = b.done();
    let err = read_all(&path).unwrap_err();
    assert!(
        matches!(&err, RobomimicError::MissingAttr { key, .. } if key == "env_args"),
        "{err}"
    );

    // Not UTF-8: fixed-length bytes written by h5py (python/make_robomimic_hdf5_fixture.py).
    let path = data("robomimic_bad_env_args.hdf5");
    let err = read_all(&path).unwrap_err();
    assert!(matches!(err, RobomimicError::NotUtf8 { .. }), "{err}");
    assert_names(&err, &path, &["data/env_args", "UTF-8"]);
}

#[test]
fn unsupported_dtypes_are_named() {
    let b = Builder::new(true);
    let g = b.good_demo("demo_0", 2);
    let v: Vec<VarLenUnicode> = vec!["a".parse().unwrap(), "b".parse().unwrap()];
    g.new_dataset::<VarLenUnicode>()
        .shape([2])
        .create("obs/names")
        .unwrap()
        .write_raw(&v)
        .unwrap();
    let (_dir, path) = b.done();
    let err = read_all(&path).unwrap_err();
    assert!(
        matches!(&err, RobomimicError::UnsupportedDtype { key, .. } if key == "names"),
        "{err}"
    );
    assert_names(&err, &path, &["data/demo_0/obs/names"]);
}

#[test]
fn a_dataset_over_the_size_limit_is_refused() {
    let mut f = RobomimicFile::open(data("robomimic_fixture.hdf5")).unwrap();
    f.read_demo("demo_0").unwrap();
    // demo_0's 84x84 images are 3 * 84 * 84 * 3 = 63504 bytes; everything else is under 1000.
    f.set_max_dataset_bytes(1000);
    let err = f.read_demo("demo_0").unwrap_err();
    assert!(
        matches!(&err, RobomimicError::TooLarge { key, bytes: 63504, .. } if key == "robot0_eye_in_hand_image"),
        "{err}"
    );
    let what = DemoRead {
        obs_keys: Some(vec!["object".into()]),
        ..DemoRead::default()
    };
    f.read_demo_with("demo_0", &what).unwrap();
}

#[test]
fn object_state_reads_as_object() {
    let b = Builder::new(true);
    let g = b.demo("demo_0", 2);
    b.f64s(&g, "actions", &[2, 7]);
    b.f64s(&g, "obs/object-state", &[2, 14]);
    b.f64s(&g, "next_obs/object-state", &[2, 14]);
    let (_dir, path) = b.done();
    let f = RobomimicFile::open(&path).unwrap();
    let demo = f.read_demo("demo_0").unwrap();
    assert_eq!(demo.obs.keys().collect::<Vec<_>>(), ["object"]);
    assert_eq!(demo.obs["object"].shape(), [2, 14]);
    assert_eq!(demo.next_obs.keys().collect::<Vec<_>>(), ["object"]);
    let what = DemoRead {
        obs_keys: Some(vec!["object".into()]),
        ..DemoRead::default()
    };
    assert_eq!(
        f.read_demo_with("demo_0", &what).unwrap().obs["object"],
        demo.obs["object"]
    );
    let info = f.info().unwrap();
    let object = info.keys.iter().find(|k| k.key == "obs/object").unwrap();
    assert_eq!(object.stored_key.as_deref(), Some("obs/object-state"));
}

#[test]
fn a_mask_naming_an_unknown_demo_is_named() {
    let b = Builder::new(true);
    b.good_demo("demo_0", 1);
    let names: Vec<hdf5::types::FixedAscii<7>> =
        vec![hdf5::types::FixedAscii::from_ascii("demo_1").unwrap()];
    b.file
        .new_dataset::<hdf5::types::FixedAscii<7>>()
        .shape([1])
        .create("mask/train")
        .unwrap()
        .write_raw(&names)
        .unwrap();
    let (_dir, path) = b.done();
    let err = read_all(&path).unwrap_err();
    assert!(
        matches!(&err, RobomimicError::MaskUnknownDemo { mask, demo, .. } if mask == "train" && demo == "demo_1"),
        "{err}"
    );
}

#[test]
fn bool_dones_and_int_num_samples_of_other_widths_read() {
    let b = Builder::new(true);
    let g = b.file.create_group("data/demo_0").unwrap();
    g.new_attr::<u32>()
        .create("num_samples")
        .unwrap()
        .write_scalar(&2u32)
        .unwrap();
    b.f64s(&g, "actions", &[2, 7]);
    g.new_dataset::<bool>()
        .shape([2])
        .create("dones")
        .unwrap()
        .write_raw(&[false, true])
        .unwrap();
    g.new_dataset::<i32>()
        .shape([2])
        .create("rewards")
        .unwrap()
        .write_raw(&[0i32, 1])
        .unwrap();
    let (_dir, path) = b.done();
    let demo = RobomimicFile::open(&path)
        .unwrap()
        .read_demo("demo_0")
        .unwrap();
    assert_eq!(demo.num_samples, 2);
    assert_eq!(
        demo.dones.as_ref().and_then(Array::as_i64),
        Some(&[0i64, 1][..])
    );
    assert_eq!(
        demo.rewards.as_ref().and_then(Array::as_i64),
        Some(&[0i64, 1][..])
    );
}

#[test]
fn a_negative_num_samples_is_named() {
    let b = Builder::new(true);
    let g = b.demo("demo_0", -1);
    b.f64s(&g, "actions", &[1, 7]);
    let (_dir, path) = b.done();
    let err = read_all(&path).unwrap_err();
    assert!(
        matches!(&err, RobomimicError::BadValue { key, .. } if key == "num_samples"),
        "{err}"
    );
}

#[test]
fn inconsistent_keys_across_demos_are_named() {
    let b = Builder::new(true);
    b.good_demo("demo_0", 2);
    let g = b.demo("demo_1", 2);
    b.f64s(&g, "actions", &[2, 6]);
    let (_dir, path) = b.done();
    let err = RobomimicFile::open(&path).unwrap().info().unwrap_err();
    assert!(
        matches!(&err, RobomimicError::InconsistentKey { key, .. } if key == "actions"),
        "{err}"
    );
    assert_names(&err, &path, &["demo_0", "demo_1", "[7]", "[6]"]);
}

#[test]
fn corrupted_bytes_give_errors_not_panics() {
    // Overwrite 64 bytes at offsets through the file (metadata and data alike): every read either
    // succeeds (the bytes were array data) or is an error naming the file; none panics.
    let bytes = std::fs::read(data("robomimic_fixture.hdf5")).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let mut errors = 0;
    let offsets: Vec<usize> = (0..bytes.len() - 64).step_by(1024).collect();
    for &offset in &offsets {
        let mut bad = bytes.clone();
        bad[offset..offset + 64].fill(0xa5);
        let path = dir.path().join(format!("corrupt_{offset}.hdf5"));
        std::fs::write(&path, &bad).unwrap();
        if let Err(err) = read_all(&path) {
            assert!(
                err.to_string().contains(&path.display().to_string()),
                "{err}"
            );
            errors += 1;
        }
    }
    assert!(
        errors > 0 && errors < offsets.len(),
        "{errors} errors of {} corruptions",
        offsets.len()
    );
}

/// Found by `diffpolicy-fuzz robomimic-hdf5` (`crates/fuzz/findings/robomimic-mask-8gb.hdf5`): a
/// mutated 200 KB file whose `mask` dataset declares 8.6 GB of 16-byte names, under the 16 GiB
/// default limit; the reader allocated it. A dataset may not declare more than the file could
/// hold (1032 bytes per byte of the file), so it is refused by name before anything is allocated.
#[test]
fn a_dataset_larger_than_its_file_could_hold_is_refused() {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../fuzz/findings/robomimic-mask-8gb.hdf5");
    let err = RobomimicFile::open(&path).unwrap_err();
    assert!(matches!(&err, RobomimicError::TooLarge { group, limit, .. } if group == "mask" && *limit == 201505 * 1032), "{err}");
    assert!(err.to_string().contains("robomimic-mask-8gb.hdf5") && err.to_string().contains("more than the file could hold"), "{err}");
}

/// A file that crashes libhdf5 itself (found by fuzzing: a variable-length `env_args` whose
/// global-heap reference points nowhere segfaults in `H5HG_read`) is read in a child process
/// first: the caller gets an error naming the file, and this process lives on.
#[cfg(unix)]
#[test]
fn a_file_that_crashes_libhdf5_is_an_error_not_a_crash() {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../fuzz/findings/libhdf5-h5hg-read-segfault.hdf5");
    assert!(path.exists(), "{}", path.display());
    let err = RobomimicFile::open(&path).unwrap_err();
    assert!(matches!(err, diffpolicy_robomimic::error::RobomimicError::ReaderCrashed { signal: 11, .. }), "{err}");
    let msg = err.to_string();
    assert!(msg.contains("libhdf5-h5hg-read-segfault.hdf5") && msg.contains("crashed"), "{msg}");
    // The fixture still opens (through the same child-process read).
    RobomimicFile::open(data("robomimic_fixture.hdf5")).unwrap().info().unwrap();
}
