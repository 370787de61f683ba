//! `learner` binary: parses the command line and hands over to the library.

use clap::Parser;

fn main() {
    common::edge::init_tracing();
    let args = learner::Args::parse();
    if let Err(err) = learner::run(args) {
        eprintln!("error: {err:#}");
        std::process::exit(2);
    }
}
