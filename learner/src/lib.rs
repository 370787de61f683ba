//! The learner: receives whole-task trajectories, trains BIMRL (PPO + ELBO +
//! value prediction + memory losses) and broadcasts versioned weights.
//!
//! Only the command line exists so far; the trainer and the gRPC service
//! arrive with the learning and distributed-system issues. Running it says
//! so and exits non-zero rather than pretending to train.

use anyhow::{bail, Result};
use clap::Parser;

/// Command line of `learner`.
#[derive(Parser, Debug)]
#[command(
    name = "learner",
    version,
    about = "BIMRL learner: trains on trajectories streamed by actors"
)]
pub struct Args {
    /// Port of the gRPC service.
    #[arg(long, default_value_t = 50051)]
    pub port: u16,
    /// MiniGrid env id of the tasks.
    #[arg(long, default_value = "MiniGrid-MultiRoom-N4-S5-v1")]
    pub env: String,
}

/// Runs the learner.
pub fn run(args: Args) -> Result<()> {
    common::minigrid::lookup(&args.env)?;
    bail!(
        "the learner cannot serve on port {} yet: training is not implemented in this build",
        args.port
    )
}
