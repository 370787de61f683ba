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
    }
}
