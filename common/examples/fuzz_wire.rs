//! The trajectory-path fuzzer (`common::wire::fuzz`) for as many cases as
//! asked: `fuzz_wire [--cases N] [--seed S]` prints the outcome counts and
//! the rate, and exits 1 on any panic or accepted task that breaks an
//! invariant.

fn main() -> anyhow::Result<()> {
    let mut cases: u64 = 1_000_000;
    let mut seed: u64 = 1;
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        let mut value = || -> anyhow::Result<u64> {
            Ok(args
                .next()
                .ok_or_else(|| anyhow::anyhow!("{a} needs a value"))?
                .parse()?)
        };
        match a.as_str() {
            "--cases" => cases = value()?,
            "--seed" => seed = value()?,
            other => {
                anyhow::bail!("unknown argument {other}; usage: fuzz_wire [--cases N] [--seed S]")
            }
        }
    }
    // Panics are caught and counted; keep their messages off the terminal.
    std::panic::set_hook(Box::new(|_| {}));
    let started = std::time::Instant::now();
    let report = common::wire::fuzz::run(cases, seed);
    let secs = started.elapsed().as_secs_f64();
    println!(
        "{} cases in {secs:.1} s ({:.0}/s): {} undecodable, {} accepted, {} panics, {} broken invariants",
        report.cases,
        report.cases as f64 / secs.max(1e-9),
        report.undecodable,
        report.accepted,
        report.panics,
        report.broken
    );
    for (reason, n) in &report.refused {
        println!("  refused {reason:<12} {n}");
    }
    if let Some(f) = &report.first_failure {
        println!("first failure: {f}");
    }
    if report.panics > 0 || report.broken > 0 {
        std::process::exit(1);
    }
    Ok(())
}
