//! The v2.1 layout: `tests/data/lerobot_v21` is the v3.0 fixture rewritten by
//! `python/make_v21_dataset.py` (one parquet and one libsvtav1 video per episode, JSON-lines
//! metadata, no stats.json). Read as v2.1 it must give the v3.0 fixture's items: state, action and
//! pads exactly, frames within the re-encoding's loss; its global stats are aggregated.
use std::path::{Path, PathBuf};

use diffpolicy_lerobot_dataset::{LeRobotDataset, Values, Window};

fn v21() -> PathBuf {
    PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").unwrap_or_else(|_| env!("CARGO_MANIFEST_DIR").to_string())).join("tests/data/lerobot_v21")
}

fn v3() -> PathBuf {
    let base = std::env::var_os("DIFFPOLICY_FIXTURES").map(PathBuf::from).unwrap_or_else(|| PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").unwrap_or_else(|_| env!("CARGO_MANIFEST_DIR").to_string())).join("../../../shared/fixtures"));
    let p = base.join("lerobot_dataset_v3/dataset");
    assert!(p.is_dir(), "fixture missing: {} (set DIFFPOLICY_FIXTURES)", p.display());
    p
}

#[test]
fn v21_reads_as_the_v3_original() {
    let (old, new) = (LeRobotDataset::open(&v21()).unwrap(), LeRobotDataset::open(&v3()).unwrap());
    assert!(old.info.is_v2() && !new.info.is_v2());
    assert_eq!(old.len(), new.len());
    let span = |d: &LeRobotDataset| d.episodes.iter().map(|e| (e.episode_index, e.dataset_from_index, e.dataset_to_index)).collect::<Vec<_>>();
    assert_eq!(span(&old), span(&new));
    let (obs, act) = (Window::frames(vec![-1, 0]), Window::frames((0..16).collect()));
    for i in 0..old.len() as i64 {
        for (key, w) in [("observation.state", &obs), ("action", &act)] {
            assert_eq!(old.window(i, key, w).unwrap(), new.window(i, key, w).unwrap(), "{key} at {i}");
        }
    }
    let mut worst = 0.0f64;
    for i in [0i64, 1, 64, 65, 100, 224, 225, 312] {
        let (a, b) = (old.window(i, "observation.image", &obs).unwrap(), new.window(i, "observation.image", &obs).unwrap());
        assert_eq!((&a.shape, &a.is_pad), (&b.shape, &b.is_pad));
        let (Values::F32(a), Values::F32(b)) = (a.values, b.values) else { panic!("frames are float") };
        let mad = a.iter().zip(&b).map(|(x, y)| f64::from((x - y).abs()) * 255.0).sum::<f64>() / a.len() as f64;
        worst = worst.max(mad);
    }
    eprintln!("v2.1 (re-encoded) vs v3.0 frames: worst mean absolute difference {worst:.3} levels");
    assert!(worst < 2.0, "{worst}");
}

#[test]
fn v21_stats_are_aggregated_from_the_episodes() {
    let (old, new) = (LeRobotDataset::open(&v21()).unwrap(), LeRobotDataset::open(&v3()).unwrap());
    assert!(!v21().join("meta/stats.json").exists());
    for key in ["observation.state", "action"] {
        for stat in ["min", "max", "mean", "std"] {
            let (a, b) = (&old.stats[key][stat], &new.stats[key][stat]);
            for d in 0..2 {
                let (x, y) = (a[d].as_f64().unwrap(), b[d].as_f64().unwrap());
                assert!((x - y).abs() <= 1e-4 * y.abs().max(1.0), "{key}.{stat}[{d}]: aggregated {x}, global {y}");
            }
        }
        assert_eq!(old.stats[key]["count"][0].as_u64(), Some(313));
    }
    // Camera stats keep their (3, 1, 1) nesting.
    assert!(old.stats["observation.image"]["mean"][2][0][0].is_number());
}

#[test]
fn v21_bad_data_is_named() {
    let tmp = tempfile::tempdir().unwrap();
    let copy = |to: &Path| {
        for e in walk(&v21()) {
            let rel = e.strip_prefix(v21()).unwrap();
            std::fs::create_dir_all(to.join(rel).parent().unwrap()).unwrap();
            std::fs::copy(&e, to.join(rel)).unwrap();
        }
    };
    let a = tmp.path().join("a");
    copy(&a);
    std::fs::remove_file(a.join("data/chunk-000/episode_000001.parquet")).unwrap();
    let err = LeRobotDataset::open(&a).unwrap_err().to_string();
    assert!(err.contains("episode_000001.parquet"), "{err}");

    let b = tmp.path().join("b");
    copy(&b);
    std::fs::write(b.join("meta/episodes.jsonl"), "{\"episode_index\": 0, \"length\": 65}\n{\"episode_index\": 1}\n").unwrap();
    let err = LeRobotDataset::open(&b).unwrap_err().to_string();
    assert!(err.contains("episodes.jsonl") && err.contains("length") && err.contains("line 2"), "{err}");

    let c = tmp.path().join("c");
    copy(&c);
    std::fs::remove_file(c.join("videos/chunk-000/observation.image/episode_000002.mp4")).unwrap();
    let ds = LeRobotDataset::open(&c).unwrap();
    let err = ds.window(300, "observation.image", &Window::frames(vec![0])).unwrap_err().to_string();
    assert!(err.contains("episode_000002.mp4"), "{err}");
}

fn walk(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            out.extend(walk(&p));
        } else {
            out.push(p);
        }
    }
    out
}
