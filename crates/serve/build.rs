//! Compiles `proto/diffpolicy/v1/policy.proto` with protox (a pure-Rust protobuf compiler, so
//! no `protoc` is needed) and generates the tonic server and client.
//! It also bakes libtorch's rpath into the tests, as the other crates do (core's build.rs).
#[path = "../core/build.rs"]
mod libtorch_rpath;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    libtorch_rpath::main();
    // The manifest folder when the script runs (cargo sets it), not when it was compiled: a build
    // cache shared between clones in other folders may reuse this script's binary.
    let proto_dir = std::path::PathBuf::from(std::env::var("CARGO_MANIFEST_DIR")?).join("../../proto");
    let file = proto_dir.join("diffpolicy/v1/policy.proto");
    println!("cargo:rerun-if-changed={}", file.display());
    let fds = protox::compile([&file], [&proto_dir])?;
    // Decode errors of requests are INVALID_ARGUMENT (src/codec.rs), not tonic's INTERNAL.
    tonic_prost_build::configure().btree_map(".").codec_path("crate::codec::ArgumentCodec").compile_fds(fds)?;
    Ok(())
}
