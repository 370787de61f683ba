//! What actors and the learner both execute, on top of the MiniGrid engine
//! (the `minigrid` crate).
//!
//! # Layout
//! - [`model`]: the BIMRL agent and its baselines in tch.
//! - [`rollout`]: plain whole-task trajectory types shared by actors and learner.
//! - [`sampler`]: N env slots stepped through batched `act`, emitting whole tasks.
//! - [`wire`]: the protobuf contract and its checked conversions (no IO).
//!
//! Architecture Invariant: of this workspace, `common` depends on the engine
//! crate `minigrid` alone; `actor` and `learner` depend on both, never on
//! each other.

pub mod model;
pub mod rollout;
pub mod sampler;
pub mod wire;

/// The engine crate, re-exported for the two modules that still name it
/// `common::minigrid` / `crate::minigrid` (`model::tests` and the learner's
/// `update`, both under concurrent edit when the engine moved out). New code
/// names `minigrid` directly; this line goes once those two files do too.
pub use minigrid;
