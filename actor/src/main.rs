//! `actor` binary: parses the command line, owns the signals, and hands over
//! to the library.

use clap::Parser;

fn main() {
    // First, while this is the only thread and before any tensor exists.
    common::edge::enable_huge_pages();
    common::edge::init_tracing();
    let args = actor::Args::parse();
    let with_parent = args.exit_with_parent;
    let shutdown = async move {
        tokio::select! {
            _ = common::edge::stop_signal() => tracing::info!("signal received"),
            _ = common::edge::parent_exit(), if with_parent => {
                tracing::info!("the process that started this actor has exited");
            }
        }
    };
    if let Err(err) = actor::run(args, shutdown) {
        eprintln!("error: {err:#}");
        std::process::exit(2);
    }
}
