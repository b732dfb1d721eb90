//! Compiles ONNX's own `proto/onnx.proto` (vendored unchanged from the `onnx` 1.24.0 package,
//! Apache-2.0) with protox, a pure-Rust protobuf compiler (no `protoc` needed), into prost types.
fn main() -> Result<(), Box<dyn std::error::Error>> {
    // The manifest folder when the script runs (cargo sets it), not when it was compiled: a build
    // cache shared between clones in other folders may reuse this script's binary.
    let dir = std::path::PathBuf::from(std::env::var("CARGO_MANIFEST_DIR")?).join("proto");
    let file = dir.join("onnx.proto");
    println!("cargo:rerun-if-changed={}", file.display());
    let fds = protox::compile([&file], [&dir])?;
    prost_build::Config::new().compile_fds(fds)?;
    Ok(())
}
