//! The layers of diffpolicy's library code, checked against their `crate::` paths and their
//! crates' manifests (ARCHITECTURE.md, "Layers"): a module may name modules of its own layer or
//! below, never above; a crate may depend on the crates below it, never above.
//!
//! | layer | modules | crate |
//! |---|---|---|
//! | 0, utilities | `fixtures`, `progress`, `atomic` | `diffpolicy-nn` |
//! | 1, tensors and networks | `nn`, `diffusion`, `consistency` | `diffpolicy-torch-ckpt` (PyTorch checkpoints read by a restricted unpickler), `diffpolicy-runtime` (the libtorch-free inference engine, below `nn`, which shares its scheduler maths), then `diffpolicy-onnx` (its networks written as ONNX); `diffpolicy-nn`; `diffpolicy-distributed` (c10d collectives) |
//! | 2, policies | `data`, `policy` | `diffpolicy-policy` |
//! | 3, reference formats | `interop` (every file of its crate) | `diffpolicy-interop` |
//! | 4, training and evaluation | `config`, `train`, `tasks`, `eval`, `jobs`, `bench` | `diffpolicy` |
//! | 5, front ends | | `diffpolicy-serve`, then `diffpolicy-cli`; `diffpolicy-deploy` (the runtime alone, no libtorch) |
//!
//! Cargo refuses a dependency cycle between crates, so the module check matters within a crate
//! (`fixtures`/`progress` below `nn`); the manifest check keeps each crate on the layers below it
//! (the server on nn, policy and interop, not on training's datasets and plots).
#![cfg(test)]

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

const LAYERS: &[(&str, u8)] = &[
    ("fixtures", 0),
    ("progress", 0),
    ("atomic", 0),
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

/// The library crates in layer order (folder, package): each may depend only on those before it.
const CRATES: &[(&str, &str)] = &[
    ("torch-ckpt", "diffpolicy-torch-ckpt"),
    ("runtime", "diffpolicy-runtime"),
    ("onnx", "diffpolicy-onnx"),
    ("distributed", "diffpolicy-distributed"),
    ("nn", "diffpolicy-nn"),
    ("policy", "diffpolicy-policy"),
    ("interop", "diffpolicy-interop"),
    ("core", "diffpolicy"),
    ("serve", "diffpolicy-serve"),
    ("cli", "diffpolicy-cli"),
    ("deploy", "diffpolicy-deploy"),
    ("fuzz", "diffpolicy-fuzz"),
];

/// Backward module edges allowed (from → to): none.
const KNOWN_BACKWARD: &[(&str, &str)] = &[];

/// The `crates/` folder.
fn crates_dir() -> PathBuf {
    PathBuf::from(std::env::var("CARGO_MANIFEST_DIR").unwrap_or_else(|_| env!("CARGO_MANIFEST_DIR").to_string())).join("..")
}

fn layer(module: &str) -> Option<u8> {
    LAYERS.iter().find(|(m, _)| *m == module).map(|(_, l)| *l)
}

/// Every `crate::<module>` a file names outside comments, per top-level module: (from, to) →
/// the files. `whole_crate`: every file of the crate is that one module (the interop crate).
fn edges(src_dir: &Path, whole_crate: Option<&str>) -> BTreeMap<(String, String), BTreeSet<String>> {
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
            let from = match whole_crate {
                Some(m) if rel != "lib.rs" => m.to_string(),
                _ => rel.split('/').next().unwrap_or("").trim_end_matches(".rs").to_string(),
            };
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
    let mut all = BTreeMap::new();
    for (dir, whole_crate) in [("nn", None), ("policy", None), ("interop", Some("interop")), ("core", None)] {
        for (edge, files) in edges(&crates_dir().join(dir).join("src"), whole_crate) {
            all.entry(edge).or_insert_with(BTreeSet::new).extend(files.into_iter().map(|f| format!("{dir}/{f}")));
        }
    }
    for edge in [("policy", "nn"), ("interop", "policy"), ("train", "policy"), ("consistency", "nn")] {
        assert!(all.contains_key(&(edge.0.to_string(), edge.1.to_string())), "the scan missed the edge {edge:?}: {all:?}");
    }
    let backward: BTreeMap<(String, String), BTreeSet<String>> =
        all.clone().into_iter().filter(|((a, b), _)| layer(b).unwrap_or(0) > layer(a).unwrap_or(0)).collect();
    let known: BTreeSet<(String, String)> = KNOWN_BACKWARD.iter().map(|(a, b)| (a.to_string(), b.to_string())).collect();
    let new: Vec<String> = backward.iter().filter(|(k, _)| !known.contains(*k)).map(|((a, b), f)| format!("{a} -> {b} in {f:?}")).collect();
    assert!(new.is_empty(), "modules reaching up a layer (see this file's table):\n{}", new.join("\n"));
    let gone: Vec<&(String, String)> = known.iter().filter(|k| !backward.contains_key(*k)).collect();
    assert!(gone.is_empty(), "backward edges no longer present: remove them from KNOWN_BACKWARD: {gone:?}");
    // No cycle within a layer either: the module graph is a DAG.
    if let Some(cycle) = find_cycle(&all.keys().cloned().collect()) {
        panic!("an import cycle: {}", cycle.join(" -> "));
    }
    for ((a, b), files) in &backward {
        println!("known backward edge {a} -> {b}: {files:?}");
    }
}

/// A cycle of the directed graph `edges` (from, to), as the modules along it, if there is one.
fn find_cycle(edges: &BTreeSet<(String, String)>) -> Option<Vec<String>> {
    fn visit(u: &str, edges: &BTreeSet<(String, String)>, state: &mut BTreeMap<String, u8>, path: &mut Vec<String>) -> Option<Vec<String>> {
        state.insert(u.to_string(), 1);
        path.push(u.to_string());
        for (_, v) in edges.iter().filter(|(a, _)| a == u) {
            match state.get(v) {
                Some(1) => {
                    let start = path.iter().position(|m| m == v).unwrap_or(0);
                    return Some(path[start..].iter().cloned().chain([v.clone()]).collect());
                }
                Some(_) => {}
                None => {
                    if let Some(c) = visit(v, edges, state, path) {
                        return Some(c);
                    }
                }
            }
        }
        path.pop();
        state.insert(u.to_string(), 2);
        None
    }
    let mut state = BTreeMap::new();
    for (u, _) in edges {
        if !state.contains_key(u) {
            if let Some(c) = visit(u, edges, &mut state, &mut Vec::new()) {
                return Some(c);
            }
        }
    }
    None
}

#[test]
fn the_cycle_finder_finds_cycles() {
    let e = |pairs: &[(&str, &str)]| pairs.iter().map(|(a, b)| (a.to_string(), b.to_string())).collect::<BTreeSet<_>>();
    assert_eq!(find_cycle(&e(&[("a", "b"), ("b", "c")])), None);
    assert_eq!(find_cycle(&e(&[("a", "b"), ("b", "c"), ("c", "a")])), Some(vec!["a".into(), "b".into(), "c".into(), "a".into()]));
}

/// The environment, task and dataset crates stay free of the tensor engine and of this crate.
#[test]
fn plain_crates_do_not_depend_on_the_engine() {
    let crates = crates_dir();
    for name in ["pusht", "obstacle", "replay-buffer", "lerobot-dataset", "numpy-rng"] {
        let manifest = crates.join(name).join("Cargo.toml");
        let text = std::fs::read_to_string(&manifest).unwrap_or_else(|e| panic!("{}: {e}", manifest.display()));
        for key in dependencies(&text) {
            let engine = ["tch", "torch-sys"].contains(&key) || CRATES.iter().any(|(_, p)| *p == key);
            assert!(!engine, "{}: depends on {key}", manifest.display());
        }
    }
}

/// The keys of a manifest's `[dependencies]` and `[dev-dependencies]` tables.
fn dependencies(manifest: &str) -> Vec<&str> {
    let mut out = Vec::new();
    let mut inside = false;
    for line in manifest.lines() {
        if line.starts_with('[') {
            inside = matches!(line.trim(), "[dependencies]" | "[dev-dependencies]");
        } else if inside && !line.trim().is_empty() && !line.trim_start().starts_with('#') {
            out.push(line.split(['=', '.', ' ']).next().unwrap_or(""));
        }
    }
    out
}

/// Each library crate depends on crates of the layers below it only, dev-dependencies included,
/// so that `cargo tree -p diffpolicy-serve` shows nothing of training (datasets, video, plots).
#[test]
fn crates_only_depend_down() {
    for (i, (dir, package)) in CRATES.iter().enumerate() {
        let manifest = crates_dir().join(dir).join("Cargo.toml");
        let text = std::fs::read_to_string(&manifest).unwrap_or_else(|e| panic!("{}: {e}", manifest.display()));
        assert!(text.contains(&format!("name = \"{package}\"")), "{}: not the package {package}", manifest.display());
        for key in dependencies(&text) {
            if let Some(j) = CRATES.iter().position(|(_, p)| *p == key) {
                assert!(j < i, "{package} depends on {key}, a crate of its own layer or above");
            }
        }
    }
    let serve = std::fs::read_to_string(crates_dir().join("serve/Cargo.toml")).expect("serve manifest");
    for heavy in ["diffpolicy", "diffpolicy-lerobot-dataset", "diffpolicy-pusht", "plotters"] {
        assert!(!dependencies(&serve).contains(&heavy), "the server depends on {heavy}");
    }
}
