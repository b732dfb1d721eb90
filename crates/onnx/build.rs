//! Compiles ONNX's own `proto/onnx.proto` (vendored unchanged from the `onnx` 1.24.0 package,
//! Apache-2.0) with protox, a pure-Rust protobuf compiler (no `protoc` needed), into prost types.
fn main() -> Result<(), Box<dyn std::error::Error>> {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("proto");
    let file = dir.join("onnx.proto");
    println!("cargo:rerun-if-changed={}", file.display());
    let fds = protox::compile([&file], [&dir])?;
    prost_build::Config::new().compile_fds(fds)?;
    Ok(())
}
