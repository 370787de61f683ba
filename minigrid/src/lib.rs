//! A native MiniGrid engine that is seed-exact with Farama MiniGrid 3.3.0:
//! the same layout and start pose from the same seed, the same observation,
//! reward and flags on every step (minigrid-spec.md).
//!
//! Architecture Invariant: this module is deterministic and self-contained:
//! no tch, no tonic, no IO, no clock (except the OS seed of a first reset
//! without a seed, which Python takes from the OS too).

pub mod action;
pub mod env;
pub mod grid;
pub mod meta;
pub mod planner;
pub mod registry;
pub mod render;
pub mod rng;
pub mod splitmix;
pub mod tasks;
pub mod view;

pub use action::{Action, InvalidAction};
pub use env::{InjectedState, MiniGridEnv, Mission, Step};
pub use grid::{Color, Contents, DoorState, Grid, ObjectKind, WorldObj};
pub use meta::{MetaTask, TaskStep};
pub use registry::{lookup, EnvSpec, UnknownEnv, PAPER_ENVS, REGISTRY};
pub use view::{Observation, IMAGE_LEN, VIEW_SIZE};

/// Builds the env registered under `id`.
pub fn make(id: &str) -> Result<MiniGridEnv, UnknownEnv> {
    lookup(id).map(MiniGridEnv::new)
}
