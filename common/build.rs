//! Build script of `common`: libtorch rpath for the crate's binaries and tests.

include!("build_rpath.rs");

fn main() {
    emit_libtorch_rpath();
}
