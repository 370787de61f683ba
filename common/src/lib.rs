//! What actors and the learner both execute.
//!
//! # Layout
//! - [`minigrid`]: the seed-exact MiniGrid engine and the meta-RL task
//!   wrapper (no tch, no IO).
//! - [`model`]: the BIMRL agent and its baselines in tch.
//! - [`rollout`]: plain whole-task trajectory types shared by actors and learner.
//! - [`sampler`]: N env slots stepped through batched `act`, emitting whole tasks.
//! - [`torch_smoke`]: a minimal libtorch check that proves the link works.
//! - [`wire`]: the protobuf contract and its checked conversions (no IO).
//!
//! Architecture Invariant: `common` depends on no other crate of this
//! workspace; `actor` and `learner` depend on it, never on each other.

pub mod minigrid;
pub mod model;
pub mod rollout;
pub mod sampler;
pub mod torch_smoke;
pub mod wire;
