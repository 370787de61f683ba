//! The wire: the code generated from `proto/rl/v1/actor_learner.proto`
//! ([`pb`]) and the hand-written conversions between it and the domain types.
//!
//! Only this module serialises (style rule 4): [`crate::rollout`] and
//! [`crate::model`] carry no prost derives, and actors and the learner read
//! protobuf messages through [`convert`] and [`weights`] alone, which check
//! shapes and ranges so that nothing downstream sees a malformed task.
//!
//! Architecture Invariant: `wire` knows nothing about sockets, TLS or
//! tokio; the transport (tonic channels and servers) lives in `actor::client`
//! and `learner::service`.

pub mod convert;
pub mod fuzz;
pub mod weights;

pub use convert::{RunInfo, TrajectoryShape, WireError, MAX_SUGGESTED_NUM_ENVS};
pub use weights::{WeightsAssembler, WeightsChunks, WeightsError};

/// Generated protobuf messages and the tonic client and server of the
/// `rl.v1.ActorLearner` service (see the `.proto` for every field's shape
/// and units).
#[allow(missing_docs, clippy::all, clippy::pedantic)]
pub mod pb {
    tonic::include_proto!("rl.v1");

    /// The encoded `FileDescriptorSet` of the contract, for gRPC server
    /// reflection (`grpcurl list` / `describe`).
    pub const FILE_DESCRIPTOR_SET: &[u8] =
        include_bytes!(concat!(env!("OUT_DIR"), "/rl_v1_descriptor.bin"));
}

/// Version of the wire protocol spoken by this build; bumped whenever the
/// meaning of an existing field changes. The handshake refuses a mismatch.
/// 2: `Trajectory.images` shows the terminal observation at an episode start
/// inside a task.
pub const PROTOCOL_VERSION: u32 = 2;

/// Largest `data` of one [`pb::WeightsChunk`]: 1 MiB keeps every frame far
/// below gRPC's customary 4 MiB message limit, whatever the model size.
pub const MAX_CHUNK_BYTES: usize = 1 << 20;

/// Default limit on one gRPC message, both directions and both sides
/// (tonic's `max_{de,en}coding_message_size`). A 1080-step KeyCorridor task
/// is ~160 KB of images plus ~50 KB of floats (latent 8), so 8 MiB leaves a
/// wide margin while bounding what a broken or hostile peer can make the
/// other side allocate.
pub const DEFAULT_MAX_MESSAGE_BYTES: usize = 8 << 20;
