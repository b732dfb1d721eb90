//! Bake libtorch's folder into this package's executables as an rpath, so that they find
//! `libtorch_cpu.so` without LD_LIBRARY_PATH. torch-sys (`links = "tch"`) tells direct
//! dependents where it found libtorch through `DEP_TCH_LIBTORCH_LIB`.
//!
//! With `DIFFPOLICY_CUDA=1`, `libtorch_cuda.so` is linked even though no symbol of it is used
//! directly (otherwise `--as-needed` drops it and libtorch sees no CUDA device).
pub fn main() {
    println!("cargo:rerun-if-env-changed=DIFFPOLICY_CUDA");
    if let Ok(lib) = std::env::var("DEP_TCH_LIBTORCH_LIB") {
        println!("cargo:rustc-link-arg=-Wl,-rpath,{lib}");
        let cuda = std::env::var("DIFFPOLICY_CUDA").is_ok_and(|v| v == "1");
        if cuda && std::path::Path::new(&lib).join("libtorch_cuda.so").exists() {
            println!("cargo:rustc-link-arg=-Wl,--no-as-needed");
            println!("cargo:rustc-link-arg=-ltorch_cuda");
            println!("cargo:rustc-link-arg=-Wl,--as-needed");
        }
    }
}
