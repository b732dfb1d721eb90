//! Bake libtorch's folder into this package's test and bench executables as an rpath, so that
//! `cargo test` finds `libtorch_cpu.so` without LD_LIBRARY_PATH. torch-sys (`links = "tch"`)
//! tells direct dependents where it found libtorch through `DEP_TCH_LIBTORCH_LIB`.
fn main() {
    if let Ok(lib) = std::env::var("DEP_TCH_LIBTORCH_LIB") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{lib}");
    }
}
