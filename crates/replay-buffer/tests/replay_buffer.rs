//! Reader/writer tests: the shared Push-T dataset, write→read round trips, and error cases.
use std::path::Path;

use diffpolicy_replay_buffer::{
    get_optimal_chunks, write_replay_buffer, Column, Dtype, Field, ReplayBuffer, ReplayBufferError,
    ReplayBufferWriter, WriterOptions, TARGET_CHUNK_BYTES,
};

/// The shared Push-T dataset, from the package folder cargo runs the test in (read at run time: a
/// test binary reused from another checkout keeps that checkout's compile-time path).
fn shared() -> String {
    let here = std::env::var("CARGO_MANIFEST_DIR").unwrap_or_else(|_| env!("CARGO_MANIFEST_DIR").to_string());
    format!("{here}/../../../shared/data/pusht_expert_v0.zarr")
}

#[test]
fn reads_the_shared_dataset() {
    let rb = ReplayBuffer::open(&shared()).unwrap();
    assert_eq!(rb.n_steps(), 17913);
    assert_eq!(rb.n_episodes(), 200);
    assert_eq!(*rb.episode_ends().last().unwrap(), 17913);
    assert_eq!(&rb.episode_ends()[..5], &[65, 225, 313, 398, 477]);
    assert_eq!(
        rb.data_keys(),
        vec![
            "data/action",
            "data/img",
            "data/keypoint",
            "data/n_contacts",
            "data/state"
        ]
    );
    let img = rb.info("img").unwrap();
    assert_eq!(img.shape, vec![17913, 96, 96, 3]);
    assert_eq!(img.chunks, vec![73, 96, 96, 3]);
    assert_eq!(img.dtype, Dtype::U8);
    assert_eq!(rb.info("data/state").unwrap().shape, vec![17913, 5]);
    assert_eq!(rb.info("keypoint").unwrap().shape, vec![17913, 9, 2]);
    assert_eq!(rb.info("n_contacts").unwrap().dtype, Dtype::F32);
    assert_eq!(rb.info("meta/episode_ends").unwrap().dtype, Dtype::I64);
    let lens = rb.episode_lengths();
    assert_eq!(
        (*lens.iter().min().unwrap(), *lens.iter().max().unwrap()),
        (20, 160)
    );

    // Episode 3 starts at the seed-3 reset state (docs/PUSHT.md §3: the first stored state is the reset).
    let s: Vec<f32> = rb.read_episode("state", 3).unwrap();
    assert_eq!(s.len(), (398 - 313) * 5);
    assert_eq!(&s[..5], &[374.0, 84.0, 195.68481, 230.24803, 1.8929633]);
    // Whole-array and row-range reads agree.
    let all: Vec<f32> = rb.read("state").unwrap();
    assert_eq!(all.len(), 17913 * 5);
    assert_eq!(&all[313 * 5..314 * 5], &s[..5]);
    let img_rows: Vec<u8> = rb.read_rows("img", 70..76).unwrap(); // crosses a chunk boundary (73)
    let img_all: Vec<u8> = rb.read_rows("img", 0..146).unwrap();
    assert_eq!(&img_rows[..], &img_all[70 * 27648..76 * 27648]);
    // Background pixels are white.
    assert_eq!(&img_rows[..3], &[255, 255, 255]);
    let n_contacts: Vec<f32> = rb.read("n_contacts").unwrap();
    let frac = n_contacts.iter().filter(|&&v| v > 0.0).count() as f64 / 17913.0;
    assert!((frac - 0.456).abs() < 0.001, "{frac}");
}

fn copy_first_episodes(
    src: &ReplayBuffer,
    dst: &Path,
    n_eps: usize,
    opts: WriterOptions,
) -> Vec<std::ops::Range<usize>> {
    let mut w = ReplayBufferWriter::create(dst, opts).unwrap();
    let ranges: Vec<_> = src.episode_ranges().into_iter().take(n_eps).collect();
    for r in &ranges {
        let img: Vec<u8> = src.read_rows("img", r.clone()).unwrap();
        let state: Vec<f32> = src.read_rows("state", r.clone()).unwrap();
        let kp: Vec<f32> = src.read_rows("keypoint", r.clone()).unwrap();
        let action: Vec<f32> = src.read_rows("action", r.clone()).unwrap();
        let nc: Vec<f32> = src.read_rows("n_contacts", r.clone()).unwrap();
        w.append_episode(&[
            Field::new("img", &[96, 96, 3], Column::U8(&img)),
            Field::new("state", &[5], Column::F32(&state)),
            Field::new("keypoint", &[9, 2], Column::F32(&kp)),
            Field::new("action", &[2], Column::F32(&action)),
            Field::new("n_contacts", &[1], Column::F32(&nc)),
        ])
        .unwrap();
    }
    w.finish().unwrap();
    ranges
}

#[test]
fn incremental_round_trip_of_real_episodes() {
    let src = ReplayBuffer::open(&shared()).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let dst = dir.path().join("copy.zarr");
    let ranges = copy_first_episodes(&src, &dst, 4, WriterOptions::default());
    let rb = ReplayBuffer::open(&dst).unwrap();
    let n = ranges.last().unwrap().end;
    assert_eq!(rb.n_steps(), n);
    assert_eq!(rb.episode_ends(), &[65, 225, 313, 398]);
    for key in ["img", "state", "keypoint", "action", "n_contacts"] {
        let info = rb.info(key).unwrap();
        assert_eq!(
            info.shape,
            src.info(key)
                .unwrap()
                .shape
                .iter()
                .enumerate()
                .map(|(i, &d)| if i == 0 { n as u64 } else { d })
                .collect::<Vec<_>>()
        );
        // DP's add_episode rule: chunks from the first episode's shape (65 rows).
        let mut first = vec![65u64];
        first.extend_from_slice(&info.shape[1..]);
        assert_eq!(
            info.chunks,
            get_optimal_chunks(&first, info.dtype.size(), TARGET_CHUNK_BYTES),
            "{key}"
        );
        assert_eq!(info.compressor, src.info(key).unwrap().compressor, "{key}");
    }
    let a: Vec<u8> = rb.read("img").unwrap();
    let b: Vec<u8> = src.read_rows("img", 0..n).unwrap();
    assert!(a == b, "img differs");
    let a: Vec<f32> = rb.read("keypoint").unwrap();
    let b: Vec<f32> = src.read_rows("keypoint", 0..n).unwrap();
    assert_eq!(a, b);
}

#[test]
fn chunk_hint_reproduces_the_shared_chunking() {
    let src = ReplayBuffer::open(&shared()).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let dst = dir.path().join("hint.zarr");
    let opts = WriterOptions {
        chunk_len_hint: Some(17913),
        ..WriterOptions::default()
    };
    copy_first_episodes(&src, &dst, 2, opts);
    let rb = ReplayBuffer::open(&dst).unwrap();
    assert_eq!(rb.info("img").unwrap().chunks, vec![73, 96, 96, 3]);
    assert_eq!(rb.info("state").unwrap().chunks, vec![17913, 5]);
    let a: Vec<f32> = rb.read("state").unwrap();
    let b: Vec<f32> = src.read_rows("state", 0..225).unwrap();
    assert_eq!(a, b);
    // The .zarray documents are formatted like Python zarr's.
    let ours = std::fs::read_to_string(dst.join("data/img/.zarray")).unwrap();
    let theirs = std::fs::read_to_string(Path::new(&shared()).join("data/img/.zarray")).unwrap();
    assert_eq!(ours.replace("225", "17913"), theirs);
}

#[test]
fn all_at_once_round_trip_of_every_dtype() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("all.zarr");
    let n = 7usize;
    let u: Vec<u8> = (0..n * 4).map(|i| (i * 37 % 256) as u8).collect();
    let i: Vec<i64> = (0..n as i64).map(|v| v * 1_000_000_007 - 3).collect();
    let f: Vec<f32> = (0..n * 2).map(|v| v as f32 * 0.25 - 1.0).collect();
    let d: Vec<f64> = (0..n * 3).map(|v| (v as f64).sin()).collect();
    write_replay_buffer(
        &p,
        &[
            Field::new("u", &[2, 2], Column::U8(&u)),
            Field::new("i", &[1], Column::I64(&i)),
            Field::new("f", &[2], Column::F32(&f)),
            Field::new("d", &[3], Column::F64(&d)),
        ],
        &[3, 3 + 4],
        false,
    )
    .unwrap();
    let rb = ReplayBuffer::open(&p).unwrap();
    assert_eq!(rb.episode_ranges(), vec![0..3, 3..7]);
    assert_eq!(rb.read::<u8>("u").unwrap(), u);
    assert_eq!(rb.read::<i64>("i").unwrap(), i);
    assert_eq!(rb.read::<f32>("f").unwrap(), f);
    assert_eq!(rb.read::<f64>("d").unwrap(), d);
    assert_eq!(rb.read_episode::<f64>("d", 1).unwrap(), d[9..].to_vec());
    assert_eq!(rb.info("u").unwrap().chunks, vec![7, 2, 2]);
    // Existing store without overwrite is refused; with overwrite it is replaced.
    let again = write_replay_buffer(&p, &[Field::new("u", &[2, 2], Column::U8(&u))], &[7], false);
    assert!(matches!(again, Err(ReplayBufferError::Exists(_))));
    write_replay_buffer(&p, &[Field::new("u", &[2, 2], Column::U8(&u))], &[7], true).unwrap();
    assert_eq!(ReplayBuffer::open(&p).unwrap().data_keys(), vec!["data/u"]);
}

fn small_store(p: &Path) {
    let s: Vec<f32> = (0..10).map(|v| v as f32).collect();
    write_replay_buffer(
        p,
        &[Field::new("state", &[2], Column::F32(&s))],
        &[2, 5],
        false,
    )
    .unwrap();
}

/// Overwrites `meta/episode_ends` with raw (uncompressed) int64 values.
fn set_episode_ends(p: &Path, ends: &[i64]) {
    let dir = p.join("meta/episode_ends");
    let zarray = format!(
        "{{\"chunks\": [{}], \"compressor\": null, \"dtype\": \"<i8\", \"fill_value\": 0, \"filters\": null, \"order\": \"C\", \"shape\": [{}], \"zarr_format\": 2}}",
        ends.len().max(1),
        ends.len()
    );
    std::fs::write(dir.join(".zarray"), zarray).unwrap();
    let bytes: Vec<u8> = ends.iter().flat_map(|v| v.to_le_bytes()).collect();
    std::fs::write(dir.join("0"), bytes).unwrap();
}

#[test]
fn error_missing_key() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("m.zarr");
    small_store(&p);
    let rb = ReplayBuffer::open(&p).unwrap();
    let e = rb.read::<f32>("img").unwrap_err();
    assert!(
        matches!(&e, ReplayBufferError::MissingKey { key, .. } if key == "data/img"),
        "{e}"
    );
    assert!(
        e.to_string().contains("m.zarr") && e.to_string().contains("data/img"),
        "{e}"
    );
    std::fs::remove_dir_all(p.join("meta/episode_ends")).unwrap();
    let e = ReplayBuffer::open(&p).unwrap_err();
    assert!(
        matches!(&e, ReplayBufferError::MissingKey { key, .. } if key == "meta/episode_ends"),
        "{e}"
    );
    std::fs::remove_dir_all(p.join("meta")).unwrap();
    let e = ReplayBuffer::open(&p).unwrap_err();
    assert!(
        matches!(&e, ReplayBufferError::MissingKey { key, .. } if key == "meta"),
        "{e}"
    );
    assert!(ReplayBuffer::open(dir.path().join("nope.zarr")).is_err());
}

#[test]
fn error_wrong_dtype() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("d.zarr");
    small_store(&p);
    let rb = ReplayBuffer::open(&p).unwrap();
    let e = rb.read::<f64>("state").unwrap_err();
    match &e {
        ReplayBufferError::WrongDtype {
            key,
            expected,
            found,
            ..
        } => {
            assert_eq!(
                (key.as_str(), expected.as_str(), found.as_str()),
                ("data/state", "<f8", "<f4")
            )
        }
        other => panic!("{other}"),
    }
    // episode_ends stored as float is rejected at open.
    let z = p.join("meta/episode_ends/.zarray");
    let text = std::fs::read_to_string(&z).unwrap().replace("<i8", "<f8");
    std::fs::write(&z, text).unwrap();
    let e = ReplayBuffer::open(&p).unwrap_err();
    assert!(
        matches!(&e, ReplayBufferError::WrongDtype { key, .. } if key == "meta/episode_ends"),
        "{e}"
    );
    // An unsupported dtype string is named.
    let z = p.join("data/state/.zarray");
    let text = std::fs::read_to_string(&z).unwrap().replace("<f4", "<c8");
    std::fs::write(&z, text).unwrap();
    set_episode_ends(&p, &[2, 5]);
    let e = ReplayBuffer::open(&p).unwrap_err();
    assert!(
        e.to_string().contains("<c8") && e.to_string().contains("data/state"),
        "{e}"
    );
}

#[test]
fn error_episode_ends_that_do_not_add_up() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("e.zarr");
    small_store(&p);
    set_episode_ends(&p, &[2, 4]);
    let e = ReplayBuffer::open(&p).unwrap_err();
    assert!(matches!(e, ReplayBufferError::EpisodeEnds { .. }), "{e}");
    assert!(
        e.to_string().contains("data/state")
            && e.to_string().contains('4')
            && e.to_string().contains('5'),
        "{e}"
    );
    set_episode_ends(&p, &[3, 2, 5]);
    let e = ReplayBuffer::open(&p).unwrap_err();
    assert!(e.to_string().contains("not monotone"), "{e}");
    set_episode_ends(&p, &[2, 5]);
    let rb = ReplayBuffer::open(&p).unwrap();
    assert!(matches!(
        rb.episode_range(2),
        Err(ReplayBufferError::OutOfRange { .. })
    ));
    assert!(matches!(
        rb.read_rows::<f32>("state", 3..9),
        Err(ReplayBufferError::OutOfRange { .. })
    ));
    // Writer side.
    let s = vec![0f32; 10];
    let e = write_replay_buffer(
        dir.path().join("w.zarr"),
        &[Field::new("state", &[2], Column::F32(&s))],
        &[2, 4],
        false,
    )
    .unwrap_err();
    assert!(matches!(e, ReplayBufferError::EpisodeEnds { .. }), "{e}");
}

#[test]
fn error_inconsistent_episodes() {
    let dir = tempfile::tempdir().unwrap();
    let mut w =
        ReplayBufferWriter::create(dir.path().join("c.zarr"), WriterOptions::default()).unwrap();
    let a = vec![0f32; 6];
    let b = vec![0u8; 3];
    w.append_episode(&[
        Field::new("state", &[2], Column::F32(&a)),
        Field::new("x", &[1], Column::U8(&b)),
    ])
    .unwrap();
    // Different row counts.
    let e = w
        .append_episode(&[
            Field::new("state", &[2], Column::F32(&a)),
            Field::new("x", &[1], Column::U8(&b[..2])),
        ])
        .unwrap_err();
    assert!(e.to_string().contains("data/x"), "{e}");
    // Missing key.
    let e = w
        .append_episode(&[Field::new("state", &[2], Column::F32(&a))])
        .unwrap_err();
    assert!(
        e.to_string().contains("data/x") && e.to_string().contains("missing"),
        "{e}"
    );
    // Wrong dtype.
    let c = vec![0f64; 6];
    let e = w
        .append_episode(&[
            Field::new("state", &[2], Column::F64(&c)),
            Field::new("x", &[1], Column::U8(&b)),
        ])
        .unwrap_err();
    assert!(matches!(e, ReplayBufferError::WrongDtype { .. }), "{e}");
    // Not a whole number of rows.
    let e = w
        .append_episode(&[
            Field::new("state", &[4], Column::F32(&a)),
            Field::new("x", &[1], Column::U8(&b)),
        ])
        .unwrap_err();
    assert!(e.to_string().contains("whole number of rows"), "{e}");
    // The failed appends left the writer usable.
    w.append_episode(&[
        Field::new("state", &[2], Column::F32(&a)),
        Field::new("x", &[1], Column::U8(&b)),
    ])
    .unwrap();
    let path = w.finish().unwrap();
    let rb = ReplayBuffer::open(path).unwrap();
    assert_eq!(rb.episode_ends(), &[3, 6]);
}

/// A chunk file deleted from a copy of the shared store is an error naming it, not zeros (zarr
/// reads a missing chunk as the fill value); the arrays whose chunks are all there still read.
#[test]
fn error_missing_chunk_is_not_read_as_zeros() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("copy.zarr");
    let src = Path::new(&shared()).to_path_buf();
    let mut stack = vec![src.clone()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let e = e.unwrap().path();
            let to = p.join(e.strip_prefix(&src).unwrap());
            if e.is_dir() {
                std::fs::create_dir_all(&to).unwrap();
                stack.push(e);
            } else {
                std::fs::create_dir_all(to.parent().unwrap()).unwrap();
                std::fs::copy(&e, &to).unwrap();
            }
        }
    }
    std::fs::remove_file(p.join("data/action/0.0")).unwrap();
    let rb = ReplayBuffer::open(&p).unwrap();
    let e = rb.read::<f32>("action").unwrap_err();
    assert!(matches!(&e, ReplayBufferError::MissingChunk { key, chunk, .. } if key == "data/action" && chunk == "0.0"), "{e}");
    assert!(e.to_string().contains("copy.zarr") && e.to_string().contains("data/action/0.0"), "{e}");
    assert!(rb.read_rows::<f32>("action", 0..3).is_err(), "a row range inside the missing chunk");
    assert_eq!(rb.read::<f32>("state").unwrap().len(), rb.n_steps() * 5);
}

/// Sizes in `.zarray` that would overflow or allocate without bound (found by `diffpolicy-fuzz
/// zarr`: `crates/fuzz/findings/zarr-chunks-overflow.zarray`) are refused when the store opens.
#[test]
fn error_chunk_sizes_that_overflow_or_exceed_the_cap() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("m.zarr");
    small_store(&p);
    let zarray = p.join("data/state/.zarray");
    let good = std::fs::read_to_string(&zarray).unwrap();
    let v: serde_json::Value = serde_json::from_str(&good).unwrap();
    for (chunks, what) in [("[10, 9223372036854775807]", "MiB per chunk"), ("[0, 2]", "chunks[0] is 0"), ("[10, 40000000]", "MiB per chunk")] {
        let mut bad = v.clone();
        bad["chunks"] = serde_json::from_str(chunks).unwrap();
        std::fs::write(&zarray, bad.to_string()).unwrap();
        let e = ReplayBuffer::open(&p).and_then(|rb| rb.read::<f32>("state")).unwrap_err().to_string();
        assert!(e.contains("data/state") && e.contains(what), "{chunks}: {e}");
    }
}
