//! `learner` binary: parses the command line, owns the signals, and hands
//! over to the library.

use std::time::Instant;

use clap::Parser;

fn main() {
    // First, while this is the only thread and before any tensor exists.
    common::edge::enable_huge_pages();
    common::edge::init_tracing();
    let args = learner::Args::parse();
    // SIGINT/SIGTERM stop a serving learner after the update in progress and
    // a final checkpoint; a second signal exits at once.
    let with_parent = args.exit_with_parent;
    let shutdown = async move {
        tokio::select! {
            _ = common::edge::stop_signal() => {
                tracing::info!("signal received: finishing the current update, then checkpointing");
            }
            _ = common::edge::parent_exit(), if with_parent => {
                tracing::info!(
                    "the process that started this learner has exited: finishing the current \
                     update, then checkpointing"
                );
            }
        }
        tokio::spawn(common::edge::exit_on_another_signal(
            Instant::now(),
            "second signal: exiting without a final checkpoint",
            130,
        ));
    };
    if let Err(err) = learner::run(args, shutdown) {
        eprintln!("error: {err:#}");
        std::process::exit(2);
    }
}
