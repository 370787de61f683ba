//! Build script: libtorch rpath for this package's binaries and tests.

include!("../common/build_rpath.rs");

fn main() {
    emit_libtorch_rpath();
}
