//! Compiles the fused CPU kernels (`csrc/fused.cpp`) against the libtorch that torch-sys links.
//! With the `cuda` feature, also forces libtorch_cuda into the link: the linker's default
//! --as-needed drops it (nothing references its symbols directly), and libtorch then sees no GPU.
fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    println!("cargo:rerun-if-changed=csrc/fused.cpp");
    let lib = std::env::var("DEP_TCH_LIBTORCH_LIB").expect("torch-sys reports its libtorch lib folder");
    let lib = std::path::Path::new(&lib);
    let include = lib.join("../include");
    cc::Build::new()
        .cpp(true)
        .pic(true)
        .std("c++17")
        .include(&include)
        .include(include.join("torch/csrc/api/include"))
        .define("_GLIBCXX_USE_CXX11_ABI", "1")
        .define("GLOG_USE_GLOG_EXPORT", None)
        .flag_if_supported("-Wno-unused-parameter")
        .file("csrc/fused.cpp")
        .compile("tandem_fused");
    if std::env::var_os("CARGO_FEATURE_CUDA").is_none() {
        return;
    }
    let cuda = lib.join("libtorch_cuda.so");
    // The wheel's CUDA 13 libraries (cuBLAS, cuDNN, …) sit in site-packages/nvidia beside torch/.
    let stack = lib.join("../../nvidia/cu13/lib/libcublas.so.13");
    if !cuda.exists() || !stack.exists() {
        panic!(
            "the `cuda` feature needs libtorch's CUDA build with its CUDA libraries: {} or {} is missing. \
             Run `deploy/bootstrap --cuda` first.",
            cuda.display(),
            stack.display()
        );
    }
    println!("cargo:rustc-link-arg=-Wl,--no-as-needed,-ltorch_cuda,--as-needed");
}
