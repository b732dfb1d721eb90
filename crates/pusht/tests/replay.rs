//! `replay_safetensors` / `replay_actions` on the random-walk fixture, and its error reporting.
mod common;
use common::*;
use diffpolicy_pusht::{replay_safetensors, PushTError};

fn tmp(name: &str) -> std::path::PathBuf {
    std::env::temp_dir().join(format!("diffpolicy-pusht-test-{}-{name}", std::process::id()))
}

#[test]
fn replays_fixture_file() {
    let out = tmp("replay.safetensors");
    let summary = match replay_safetensors(&fixture_path(), &out) {
        Ok(s) => s,
        Err(e) => panic!("{e}"),
    };
    assert_eq!(summary.episodes.len(), 20);
    assert_eq!(summary.steps, 20 * 120);
    let bytes = std::fs::read(&out).expect("output written");
    let st = safetensors::SafeTensors::deserialize(&bytes).expect("valid output");
    let walks = load_walks();
    let s0 = st.tensor("ep0.states").expect("ep0.states");
    assert_eq!(s0.shape(), &[121, 5]);
    assert_eq!(s0.dtype(), safetensors::Dtype::F64);
    let c = st.tensor("ep0.coverage").expect("ep0.coverage");
    assert_eq!(c.shape(), &[120]);
    let first: Vec<f64> = s0.data()[..40].chunks_exact(8).map(|b| f64::from_le_bytes(b.try_into().unwrap())).collect();
    assert_eq!(first, walks[0].states[0].to_vec());
    let _ = std::fs::remove_file(out);
}

#[test]
fn reports_missing_key_and_bad_shape() {
    use safetensors::tensor::{Dtype, TensorView};
    let input = tmp("bad-in.safetensors");
    let out = tmp("bad-out.safetensors");
    // states without actions
    let data = vec![0u8; 2 * 5 * 8];
    let v = TensorView::new(Dtype::F64, vec![2, 5], &data).expect("view");
    std::fs::write(&input, safetensors::tensor::serialize(vec![("e.states", v)], &None).expect("ser")).expect("write");
    match replay_safetensors(&input, &out) {
        Err(PushTError::MissingKey { key, .. }) => assert_eq!(key, "e.actions"),
        other => panic!("expected MissingKey, got {other:?}"),
    }
    // wrong shape
    let sdata = vec![0u8; 2 * 4 * 8];
    let adata = vec![0u8; 2 * 8];
    let s = TensorView::new(Dtype::F64, vec![2, 4], &sdata).expect("view");
    let a = TensorView::new(Dtype::F64, vec![1, 2], &adata).expect("view");
    std::fs::write(&input, safetensors::tensor::serialize(vec![("e.states", s), ("e.actions", a)], &None).expect("ser")).expect("write");
    match replay_safetensors(&input, &out) {
        Err(e @ PushTError::BadShape { .. }) => assert!(e.to_string().contains("e.states"), "{e}"),
        other => panic!("expected BadShape, got {other:?}"),
    }
    // wrong dtype
    let s = TensorView::new(Dtype::I64, vec![2, 5], &data).expect("view");
    let a = TensorView::new(Dtype::F64, vec![1, 2], &adata).expect("view");
    std::fs::write(&input, safetensors::tensor::serialize(vec![("e.states", s), ("e.actions", a)], &None).expect("ser")).expect("write");
    assert!(matches!(replay_safetensors(&input, &out), Err(PushTError::BadDtype { .. })));
    // missing file
    assert!(matches!(replay_safetensors(&tmp("nope"), &out), Err(PushTError::Io { .. })));
    let _ = std::fs::remove_file(input);
}
