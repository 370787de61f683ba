//! Build script: compiles the op counter against libtorch and sets the rpath.

// The C++ observer is compiled against the headers of the libtorch torch-sys
// found (DEP_TCH_LIBTORCH_LIB is its `lib/` folder; the headers sit beside).
include!("../../common/build_rpath.rs");

fn main() {
    emit_libtorch_rpath();
    println!("cargo:rerun-if-changed=src/opcount.cpp");
    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
    let Some(lib) = std::env::var_os("DEP_TCH_LIBTORCH_LIB") else {
        panic!("torch-sys did not publish DEP_TCH_LIBTORCH_LIB; is torch-sys a dependency?");
    };
    let lib = std::path::PathBuf::from(lib);
    let root = lib
        .parent()
        .expect("libtorch lib dir has a parent")
        .to_path_buf();
    let abi = std::env::var("LIBTORCH_CXX11_ABI").unwrap_or_else(|_| "1".to_owned());
    println!("cargo:rerun-if-env-changed=LIBTORCH_CXX11_ABI");
    cc::Build::new()
        .cpp(true)
        .file("src/opcount.cpp")
        .include(root.join("include"))
        .include(root.join("include/torch/csrc/api/include"))
        .flag("-std=c++20")
        .flag_if_supported("-Wno-unused-parameter")
        .define("_GLIBCXX_USE_CXX11_ABI", abi.as_str())
        .warnings(false)
        .compile("bimrl_opcount");
    println!("cargo:rustc-link-search=native={}", lib.display());
    println!("cargo:rustc-link-lib=dylib=torch_cpu");
    println!("cargo:rustc-link-lib=dylib=c10");
}
