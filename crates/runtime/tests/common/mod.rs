//! Helpers of the runtime's fixture tests.
#![allow(dead_code)]
use std::path::PathBuf;

use diffpolicy_runtime::cpu::{CpuFeatures, KernelPath};

/// `$DIFFPOLICY_FIXTURES`, else `../shared/fixtures` beside the workspace; missing is a failure.
pub fn fixture(name: &str) -> PathBuf {
    let dir = std::env::var_os("DIFFPOLICY_FIXTURES")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared/fixtures"));
    let p = dir.join(name);
    assert!(p.exists(), "fixture {} is missing (set DIFFPOLICY_FIXTURES)", p.display());
    p
}

/// max |got − want| / max |want|.
pub fn rel(got: &[f32], want: &[f32]) -> f64 {
    assert_eq!(got.len(), want.len(), "lengths");
    let scale = want.iter().fold(0.0f64, |a, v| a.max(v.abs() as f64));
    got.iter().zip(want).fold(0.0f64, |a, (g, w)| a.max((g - w).abs() as f64)) / scale
}

/// The kernel paths this CPU runs (portable, and AVX2+FMA, AVX-512, AVX-512 BF16 where present).
pub fn kernel_paths() -> Vec<KernelPath> {
    println!("{}", CpuFeatures::detect().describe());
    CpuFeatures::detect().paths()
}
