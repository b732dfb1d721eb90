//! Compiles `src/c10d_shim.cpp` against the libtorch that torch-sys found (`links = "tch"` hands
//! its lib folder to direct dependents as `DEP_TCH_LIBTORCH_LIB`; the headers sit beside it), with
//! the Gloo headers of `vendor/` (pip's wheel lacks them), and bakes the rpath as core's build does.
//!
//! With `DIFFPOLICY_CUDA=1` and a libtorch that has CUDA, the NCCL backend is compiled in too.
use std::path::PathBuf;

fn main() {
    println!("cargo:rerun-if-changed=src/c10d_shim.cpp");
    println!("cargo:rerun-if-changed=vendor");
    println!("cargo:rerun-if-env-changed=DIFFPOLICY_CUDA");
    let lib = PathBuf::from(std::env::var("DEP_TCH_LIBTORCH_LIB").expect("torch-sys did not say where libtorch is (DEP_TCH_LIBTORCH_LIB)"));
    let root = lib.parent().expect("libtorch's lib folder has a parent").to_path_buf();
    let include = root.join("include");
    let abi = std::env::var("LIBTORCH_CXX11_ABI").unwrap_or_else(|_| "1".into());
    let cuda = std::env::var("DIFFPOLICY_CUDA").is_ok_and(|v| v == "1") && lib.join("libtorch_cuda.so").exists();
    let mut build = cc::Build::new();
    build
        .cpp(true)
        .pic(true)
        .warnings(false)
        .include("vendor")
        .include(&include)
        .include(include.join("torch/csrc/api/include"))
        .flag("-std=c++20")
        .flag(format!("-D_GLIBCXX_USE_CXX11_ABI={abi}"))
        .define("USE_DISTRIBUTED", None)
        .define("USE_C10D_GLOO", None)
        .define("GLOG_USE_GLOG_EXPORT", None)
        .file("src/c10d_shim.cpp");
    if cuda {
        // ProcessGroupNCCL.hpp includes CUDA's and NCCL's headers: a CUDA toolkit's (CUDA_HOME,
        // else /usr/local/cuda) and the ones pip's nvidia-* wheels put beside torch (nccl.h from
        // nvidia-nccl-cu*, cuda_runtime.h from nvidia-cuda-runtime; the toolkit's crt/ comes
        // with a toolkit or with pip's nvidia-cuda-crt).
        let site = root.parent().map(|p| p.join("nvidia"));
        let mut dirs: Vec<PathBuf> = Vec::new();
        if let Ok(home) = std::env::var("CUDA_HOME") {
            dirs.push(PathBuf::from(home).join("include"));
        }
        dirs.push(PathBuf::from("/usr/local/cuda/include"));
        if let Some(site) = site {
            for sub in ["cu13", "cu12", "cuda_runtime", "nccl"] {
                dirs.push(site.join(sub).join("include"));
            }
        }
        for d in dirs.into_iter().filter(|d| d.is_dir()) {
            build.include(d);
        }
        build.define("USE_C10D_NCCL", None).define("DIFFPOLICY_NCCL", None);
    }
    println!("cargo:rerun-if-env-changed=CUDA_HOME");
    build.compile("diffpolicy_c10d");
    println!("cargo:rustc-link-search=native={}", lib.display());
    println!("cargo:rustc-link-lib=torch_cpu");
    println!("cargo:rustc-link-lib=c10");
    if cuda {
        println!("cargo:rustc-link-lib=torch_cuda");
    }
    println!("cargo:rustc-link-arg=-Wl,-rpath,{}", lib.display());
}
