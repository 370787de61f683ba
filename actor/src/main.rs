//! `actor` binary: parses the command line and hands over to the library.

use clap::Parser;

fn main() {
    common::edge::init_tracing();
    let args = actor::Args::parse();
    if let Err(err) = actor::run(args) {
        eprintln!("error: {err:#}");
        std::process::exit(2);
    }
}
