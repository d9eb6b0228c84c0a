//! With the `cuda` feature, force libtorch_cuda into the link: the linker's default --as-needed
//! drops it (nothing references its symbols directly), and libtorch then sees no GPU.
fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    if std::env::var_os("CARGO_FEATURE_CUDA").is_none() {
        return;
    }
    let lib = std::env::var("DEP_TCH_LIBTORCH_LIB").expect("torch-sys reports its libtorch lib folder");
    let lib = std::path::Path::new(&lib);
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
