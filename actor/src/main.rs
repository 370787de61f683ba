//! `actor` binary: parses the command line, owns the signals, and hands over
//! to the library.

use clap::Parser;

fn main() {
    common::edge::init_tracing();
    let args = actor::Args::parse();
    let shutdown = async {
        common::edge::stop_signal().await;
        tracing::info!("signal received");
    };
    if let Err(err) = actor::run(args, shutdown) {
        eprintln!("error: {err:#}");
        std::process::exit(2);
    }
}
