//! Differential cases against gym-pusht (0.1.8, pymunk 6.11.1 / Chipmunk 7.0.3-dfc2fb8), recorded
//! by `python/pusht_diff_record.py` and replayed substep by substep from the same reset seed
//! (`diffpolicy pusht diff`). Each file is the shortest prefix of an episode that once diverged,
//! one per class of divergence found (docs/PUSHT.md, "Differential testing"); every substep must
//! now agree to the last bit.
use std::path::PathBuf;

use diffpolicy_pusht::differential::{classify, compare, read_recording};

fn data(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/data").join(name)
}

/// Replays `file` and asserts that every substep is bit-identical; returns the reference's
/// contact pairs at `substep`.
fn assert_exact(file: &str, seed: u64, steps: usize) {
    let recs = read_recording(&data(file)).unwrap();
    assert_eq!(recs.len(), 1, "{file}");
    let rec = &recs[0];
    assert_eq!((rec.seed, rec.actions.len(), rec.substeps.len()), (seed, steps, 10 * steps + 1), "{file}");
    let d = compare(rec, 0.0);
    assert_eq!(d.substeps, 10 * steps);
    assert!(d.multi_contact_substeps > 0 && d.multi_contact_substeps <= d.contact_substeps, "the case pins the block: {} / {}", d.multi_contact_substeps, d.contact_substeps);
    assert_eq!(d.first_substep, None, "{file}: {} (deviation {:e} px at substep {:?})", classify(&d), d.deviation_at_first, d.first_substep);
    assert_eq!(d.max_deviation, 0.0);
}

/// Class 1: an exact tie in the broad phase's insertion cost. A small box (the agent) inside both
/// children's boxes costs area(A) + area(B) either way; Chipmunk 7.0.3 then picks the child by
/// proximity, which changes the tree, the order of the solver's contacts and the trajectory.
/// Walk seed 94 diverged at substep 954 (tree) → 967 (contact order) by 1.4 px at worst.
#[test]
fn broad_phase_cost_ties_are_broken_by_proximity_as_chipmunk_7_0_3() {
    assert_exact("diff_bbtree_tie_walk94.safetensors", 94, 97);
}

/// The same class under fast, far actions: uniform seed 86 solved agent–stem before wall–bar at
/// substep 1229 (5e-5 px).
#[test]
fn the_tie_break_also_fixes_the_contact_order_under_uniform_actions() {
    assert_exact("diff_bbtree_tie_uniform86.safetensors", 86, 123);
}

#[test]
fn a_recording_with_a_wrong_shape_is_refused_with_the_key() {
    let dir = tempfile::tempdir().unwrap();
    let bytes = std::fs::read(data("diff_bbtree_tie_walk94.safetensors")).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let mut tensors: Vec<(String, safetensors::tensor::TensorView)> = st.tensors();
    // Drop the last substep: 970 rows for 97 actions.
    let sub = tensors.iter().position(|(k, _)| k.ends_with(".substeps")).unwrap();
    let v = &tensors[sub].1;
    let short = v.data()[..v.data().len() - 80].to_vec();
    let view = safetensors::tensor::TensorView::new(safetensors::Dtype::F64, vec![970, 10], &short).unwrap();
    tensors[sub].1 = view;
    let path = dir.path().join("bad.safetensors");
    safetensors::serialize_to_file(tensors, &None, &path).unwrap();
    let err = read_recording(&path).unwrap_err().to_string();
    assert!(err.contains("00094.substeps") && err.contains("bad.safetensors"), "{err}");
}
