//! Shared test helpers: fixture paths, a safetensors loader, and a tiny zarr v2 reader.
#![allow(dead_code)]
pub mod zarr;

use std::path::PathBuf;

/// `../shared` beside the workspace (or `$DIFFPOLICY_SHARED`, or the parent of
/// `$DIFFPOLICY_SHARED_DATA` as the core crate's tests read it).
pub fn shared_dir() -> PathBuf {
    if let Ok(p) = std::env::var("DIFFPOLICY_SHARED") {
        return PathBuf::from(p);
    }
    if let Some(parent) = std::env::var_os("DIFFPOLICY_SHARED_DATA").map(PathBuf::from).and_then(|p| p.parent().map(PathBuf::from)) {
        return parent;
    }
    // crates/pusht -> repo root -> ../shared, found by walking up from the manifest.
    let here = PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").unwrap_or_else(|_| env!("CARGO_MANIFEST_DIR").to_string()));
    for dir in here.ancestors() {
        let cand = dir.join("shared");
        if cand.join("fixtures").is_dir() {
            return cand;
        }
    }
    here.join("../../../shared")
}

pub fn fixture_path() -> PathBuf {
    shared_dir().join("fixtures/pusht_random_walks.safetensors")
}

pub fn dataset_path() -> PathBuf {
    shared_dir().join("data/pusht_expert_v0.zarr")
}

/// One random-walk fixture episode.
pub struct WalkEpisode {
    pub states: Vec<[f64; 5]>,
    pub actions: Vec<[f64; 2]>,
    pub coverage: Vec<f64>,
    pub reward: Vec<f64>,
}

fn f64s(st: &safetensors::SafeTensors, key: &str) -> Vec<f64> {
    let t = st.tensor(key).unwrap_or_else(|e| panic!("fixture key {key}: {e}"));
    assert_eq!(t.dtype(), safetensors::Dtype::F64, "{key}");
    t.data().chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().unwrap())).collect()
}

/// The 20 episodes of the random-walk fixture (seeds 0..19).
pub fn load_walks() -> Vec<WalkEpisode> {
    let bytes = std::fs::read(fixture_path()).expect("read fixture");
    let st = safetensors::SafeTensors::deserialize(&bytes).expect("parse fixture");
    (0..20)
        .map(|e| {
            let s = f64s(&st, &format!("ep{e}.states"));
            let a = f64s(&st, &format!("ep{e}.actions"));
            WalkEpisode {
                states: s.chunks_exact(5).map(|c| [c[0], c[1], c[2], c[3], c[4]]).collect(),
                actions: a.chunks_exact(2).map(|c| [c[0], c[1]]).collect(),
                coverage: f64s(&st, &format!("ep{e}.coverage")),
                reward: f64s(&st, &format!("ep{e}.reward")),
            }
        })
        .collect()
}

/// Wrapped angle difference in (−π, π].
pub fn angle_diff(a: f64, b: f64) -> f64 {
    let d = (a - b).rem_euclid(2.0 * std::f64::consts::PI);
    if d > std::f64::consts::PI {
        d - 2.0 * std::f64::consts::PI
    } else {
        d
    }
}

/// Median of a slice (sorted copy).
pub fn median(v: &[f64]) -> f64 {
    let mut s = v.to_vec();
    s.sort_by(|a, b| a.total_cmp(b));
    if s.is_empty() {
        return f64::NAN;
    }
    s[s.len() / 2]
}
