//! The layer order of this crate's modules, checked against their `crate::` paths (ARCHITECTURE.md,
//! "Layers"): a module may name modules of its own layer or below, never above.
//!
//! | layer | modules |
//! |---|---|
//! | 0, utilities | `fixtures`, `progress` |
//! | 1, tensors and networks | `nn`, `diffusion`, `consistency` |
//! | 2, policies | `data`, `policy` |
//! | 3, reference formats | `interop` |
//! | 4, training and evaluation | `config`, `train`, `tasks`, `eval`, `jobs`, `bench` |
//!
//! The backward edges that exist today are listed in [`KNOWN_BACKWARD`] (issue #20 removes them
//! with the crate split). The check is a ratchet: a new backward edge fails, and so does a listed
//! one that no longer exists, so the list can only shrink.
#![cfg(test)]

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

const LAYERS: &[(&str, u8)] = &[
    ("fixtures", 0),
    ("progress", 0),
    ("nn", 1),
    ("diffusion", 1),
    ("consistency", 1),
    ("data", 2),
    ("policy", 2),
    ("interop", 3),
    ("config", 4),
    ("train", 4),
    ("tasks", 4),
    ("eval", 4),
    ("jobs", 4),
    ("bench", 4),
];

/// Today's backward edges (from → to): the kinds read `config::PolicyConfig`/`PolicyKind` and load
/// teachers through `train::saved`; interop builds `PolicyConfig`s and reads our own checkpoints
/// through `train::saved`.
const KNOWN_BACKWARD: &[(&str, &str)] = &[("interop", "config"), ("interop", "train"), ("policy", "config"), ("policy", "train")];

fn layer(module: &str) -> Option<u8> {
    LAYERS.iter().find(|(m, _)| *m == module).map(|(_, l)| *l)
}

/// Every `crate::<module>` a file names outside comments, per top-level module: (from, to) →
/// the files.
fn edges(src_dir: &Path) -> BTreeMap<(String, String), BTreeSet<String>> {
    let mut out: BTreeMap<(String, String), BTreeSet<String>> = BTreeMap::new();
    let mut stack = vec![src_dir.to_path_buf()];
    while let Some(dir) = stack.pop() {
        for entry in std::fs::read_dir(&dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display())) {
            let path = entry.unwrap_or_else(|e| panic!("{}: {e}", dir.display())).path();
            if path.is_dir() {
                stack.push(path);
                continue;
            }
            if path.extension().is_none_or(|e| e != "rs") {
                continue;
            }
            let rel = path.strip_prefix(src_dir).unwrap_or(&path).to_string_lossy().into_owned();
            let from = rel.split('/').next().unwrap_or("").trim_end_matches(".rs").to_string();
            if layer(&from).is_none() {
                continue; // lib.rs and this file
            }
            let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
            for line in text.lines() {
                let code = line.split("//").next().unwrap_or("");
                for (i, _) in code.match_indices("crate::") {
                    let to: String = code[i + 7..].chars().take_while(|c| c.is_alphanumeric() || *c == '_').collect();
                    if to != from && layer(&to).is_some() {
                        out.entry((from.clone(), to)).or_default().insert(rel.clone());
                    }
                }
            }
        }
    }
    out
}

#[test]
fn modules_only_point_down_but_for_the_known_edges() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let all = edges(&src);
    assert!(all.contains_key(&("policy".to_string(), "nn".to_string())), "the scan found no edges: {all:?}");
    let backward: BTreeMap<(String, String), BTreeSet<String>> =
        all.into_iter().filter(|((a, b), _)| layer(b).unwrap_or(0) > layer(a).unwrap_or(0)).collect();
    let known: BTreeSet<(String, String)> = KNOWN_BACKWARD.iter().map(|(a, b)| (a.to_string(), b.to_string())).collect();
    let new: Vec<String> = backward.iter().filter(|(k, _)| !known.contains(*k)).map(|((a, b), f)| format!("{a} -> {b} in {f:?}")).collect();
    assert!(new.is_empty(), "modules reaching up a layer (see this file's table):\n{}", new.join("\n"));
    let gone: Vec<&(String, String)> = known.iter().filter(|k| !backward.contains_key(*k)).collect();
    assert!(gone.is_empty(), "backward edges no longer present: remove them from KNOWN_BACKWARD: {gone:?}");
    for ((a, b), files) in &backward {
        println!("known backward edge {a} -> {b}: {files:?}");
    }
}

/// The environment, task and dataset crates stay free of the tensor engine and of this crate.
#[test]
fn plain_crates_do_not_depend_on_the_engine() {
    let crates = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    for name in ["pusht", "obstacle", "replay-buffer", "lerobot-dataset", "numpy-rng"] {
        let manifest = crates.join(name).join("Cargo.toml");
        let text = std::fs::read_to_string(&manifest).unwrap_or_else(|e| panic!("{}: {e}", manifest.display()));
        let deps: Vec<&str> = text.lines().skip_while(|l| l.trim() != "[dependencies]").skip(1).take_while(|l| !l.starts_with('[')).collect();
        for dep in deps {
            let key = dep.split(['=', '.', ' ']).next().unwrap_or("");
            assert!(!["tch", "torch-sys", "diffpolicy"].contains(&key), "{}: depends on {key}", manifest.display());
        }
    }
}
