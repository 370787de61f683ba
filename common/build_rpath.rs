// Shared by the build scripts of every package that links libtorch (included
// with `include!`), so that its binaries, tests and benches find the libtorch
// shared libraries without the user setting LD_LIBRARY_PATH.
//
// torch-sys declares `links = "tch"` and publishes its library folder as
// DEP_TCH_LIBTORCH_LIB to every package that depends on it directly; the
// `-rpath` written here is an absolute path to that folder (the project venv).

fn emit_libtorch_rpath() {
    println!("cargo:rerun-if-env-changed=DEP_TCH_LIBTORCH_LIB");
    if let Some(lib_dir) = std::env::var_os("DEP_TCH_LIBTORCH_LIB") {
        let lib_dir = lib_dir.to_string_lossy();
        // Old-style DT_RPATH (not RUNPATH) so the folder is also searched for
        // the libraries that libtorch itself depends on.
        println!("cargo:rustc-link-arg=-Wl,--disable-new-dtags");
        println!("cargo:rustc-link-arg=-Wl,-rpath,{lib_dir}");
        // tch calls nothing in libtorch_cuda directly, so as-needed linking
        // drops it and `--device cuda` finds no CUDA backend. Keep it linked
        // when the libtorch in use ships it (the PyPI wheel does) and this
        // machine has an NVIDIA GPU, or when BIMRL_LINK_CUDA=1 (e.g. an image
        // built elsewhere); BIMRL_LINK_CUDA=0 never links it. Linked, every
        // process maps the CUDA libraries (~370 MB more RSS, ~0.2 s more
        // start-up), which CPU-only machines are spared.
        println!("cargo:rerun-if-env-changed=BIMRL_LINK_CUDA");
        let wanted = match std::env::var("BIMRL_LINK_CUDA").as_deref() {
            Ok("1") => true,
            Ok("0") => false,
            _ => std::path::Path::new("/proc/driver/nvidia/version").exists(),
        };
        if wanted && std::path::Path::new(&*lib_dir).join("libtorch_cuda.so").exists() {
            println!("cargo:rustc-link-arg=-Wl,--no-as-needed");
            println!("cargo:rustc-link-arg=-ltorch_cuda");
            println!("cargo:rustc-link-arg=-Wl,--as-needed");
        }
    }
}
