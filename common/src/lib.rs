//! What actors and the learner both execute, on top of the MiniGrid engine
//! (the `minigrid` crate).
//!
//! # Layout
//! - [`edge`]: what both binaries do at their edges (device names, tracing).
//! - [`model`]: the BIMRL agent and its baselines in tch.
//! - [`rollout`]: plain whole-task trajectory types shared by actors and learner.
//! - [`sampler`]: N env slots stepped through batched `act`, emitting whole tasks.
//! - [`wire`]: the protobuf contract and its checked conversions (no IO).
//!
//! Architecture Invariant: of this workspace, `common` depends on the engine
//! crate `minigrid` alone; `actor` and `learner` depend on both, never on
//! each other.

pub mod edge;
pub mod model;
pub mod rollout;
pub mod sampler;
pub mod wire;
