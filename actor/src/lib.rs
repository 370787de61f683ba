//! The actor: steps many MiniGrid tasks with batched no-grad inference and
//! streams whole-task trajectories to the learner.
//!
//! Only the command line exists so far; the gRPC client, sampler and weight
//! pulls arrive with the distributed-system issue. Running it says so and
//! exits non-zero rather than pretending to act.

pub mod client;

use anyhow::{bail, Result};
use clap::Parser;

/// Command line of `actor`.
#[derive(Parser, Debug)]
#[command(
    name = "actor",
    version,
    about = "BIMRL actor: steps MiniGrid tasks and streams them to a learner"
)]
pub struct Args {
    /// Learner address, e.g. http://127.0.0.1:50051.
    #[arg(long)]
    pub learner_addr: String,
    /// Environments stepped in one batch.
    #[arg(long, default_value_t = 64)]
    pub num_envs: usize,
}

/// Runs the actor.
pub fn run(args: Args) -> Result<()> {
    bail!(
        "the actor cannot connect to {} yet: the actor-learner protocol is not implemented in this build",
        args.learner_addr
    )
}
