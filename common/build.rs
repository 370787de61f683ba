//! Build script of `common`: libtorch rpath for the crate's binaries and
//! tests, and the wire contract (`../proto`) compiled into `common::wire::pb`.

include!("build_rpath.rs");

fn main() {
    emit_libtorch_rpath();
    compile_wire_contract();
}

/// Generates prost messages and tonic client/server stubs for the actor-
/// learner protocol. protoc comes from the `protoc-bin-vendored` crate so a
/// fresh clone builds without a system protobuf compiler.
fn compile_wire_contract() {
    let manifest_dir = std::path::PathBuf::from(
        std::env::var_os("CARGO_MANIFEST_DIR").expect("cargo sets CARGO_MANIFEST_DIR"),
    );
    let proto_root = manifest_dir.join("../proto");
    let proto_file = proto_root.join("rl/v1/actor_learner.proto");
    let protoc = protoc_bin_vendored::protoc_bin_path().expect("vendored protoc for this host");
    // prost-build reads PROTOC; setting it here (a single-threaded build
    // script) keeps any system protoc out of the picture.
    std::env::set_var("PROTOC", protoc);
    println!("cargo:rerun-if-changed={}", proto_file.display());
    let out_dir =
        std::path::PathBuf::from(std::env::var_os("OUT_DIR").expect("cargo sets OUT_DIR"));
    tonic_prost_build::configure()
        // Image and weight payloads become `bytes::Bytes`: decoding slices
        // the received buffer instead of copying it, and the learner cuts
        // weight chunks out of one shared blob without copies.
        .bytes(".rl.v1")
        // The encoded descriptors, for gRPC server reflection.
        .file_descriptor_set_path(out_dir.join("rl_v1_descriptor.bin"))
        .compile_protos(&[proto_file], &[proto_root])
        .expect("compiling proto/rl/v1/actor_learner.proto");
}
