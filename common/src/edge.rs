//! What both binaries do at their edges, written once: turning a `--device`
//! name into a libtorch device, turning on huge pages for libtorch's large
//! tensors, installing the `tracing` subscriber, writing
//! to stdout ([`outln!`](crate::outln): a closed pipe ends the process
//! quietly, as SIGPIPE would, instead of `println!`'s panic), and waiting for
//! the signals that ask a process to stop. The libraries take a
//! shutdown future instead of listening for signals themselves, so tests can
//! stop them with a channel.

use std::time::{Duration, Instant};

use tch::Device;

/// A `--device` name that names no usable device.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum DeviceError {
    /// Not `cpu`, `cuda` or `cuda:N`.
    #[error("unknown device {0:?}: use cpu, cuda or cuda:N")]
    Unknown(String),
    /// A CUDA device on a machine where libtorch sees none.
    #[error("--device {0}: no CUDA device is available to libtorch")]
    NoCuda(String),
}

/// Parses `cpu` / `cuda` / `cuda:N` (a CUDA name only where libtorch sees a
/// CUDA device).
pub fn parse_device(name: &str) -> Result<Device, DeviceError> {
    let index = match name {
        "cpu" => return Ok(Device::Cpu),
        "cuda" => 0,
        other => other
            .strip_prefix("cuda:")
            .and_then(|i| i.parse().ok())
            .ok_or_else(|| DeviceError::Unknown(other.to_owned()))?,
    };
    if tch::Cuda::is_available() {
        Ok(Device::Cuda(index))
    } else {
        Err(DeviceError::NoCuda(name.to_owned()))
    }
}

/// libtorch's switch (c10's CPU allocator) for transparent huge pages: with
/// it, an allocation of 2 MiB or more is 2 MiB-aligned and
/// `madvise(MADV_HUGEPAGE)`d, so a large tensor faults in 2 MiB pages, not
/// 4 KiB ones.
pub const HUGE_PAGES_VAR: &str = "THP_MEM_ALLOC_ENABLE";

/// The value [`enable_huge_pages`] gives [`HUGE_PAGES_VAR`] when it is
/// `current`: on (`1`) unless the environment already says (`0` keeps it
/// off, for a comparison or a kernel where huge pages misbehave).
pub fn huge_pages_setting(current: Option<&std::ffi::OsStr>) -> Option<&'static str> {
    current.is_none().then_some("1")
}

/// Turns libtorch's huge pages on unless the environment decided. The
/// update's large, short-lived tensors (a recompute's attention scores are
/// ~28 MB a chunk on KeyCorridorS3R1) are mapped afresh each time — always
/// under the study's pinned mmap threshold — and page faults were 15 % of a
/// learner's CPU time there (docs/performance.md, "Huge pages"). Child
/// processes inherit the setting. Call it first in `main`, before any thread
/// or tensor exists: c10 reads the variable once, at its first allocation,
/// and changing the environment beside other threads is not safe.
pub fn enable_huge_pages() {
    if let Some(value) = huge_pages_setting(std::env::var_os(HUGE_PAGES_VAR).as_deref()) {
        std::env::set_var(HUGE_PAGES_VAR, value);
    }
}

/// Installs the binaries' `tracing` subscriber: human-readable lines on
/// stderr, filtered by `RUST_LOG` (default `info`). A second call does
/// nothing.
pub fn init_tracing() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        // Colour codes only for a person at a terminal, not in log files.
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .try_init();
}

/// Exit status of a process whose stdout was closed: 128 + SIGPIPE, what a
/// shell reports for a tool that SIGPIPE killed.
pub const CLOSED_STDOUT_STATUS: i32 = 141;

/// Writes `args` to stdout (line-buffered, as `print!`). A closed pipe
/// (`learner --describe | head -1`) exits the process with
/// [`CLOSED_STDOUT_STATUS`] and no message; other errors (a full disk under
/// a redirect) warn on stderr once and are otherwise ignored, so a training
/// run never stops for its progress lines.
pub fn write_stdout(args: std::fmt::Arguments<'_>) {
    use std::io::Write as _;
    use std::sync::atomic::{AtomicBool, Ordering};
    static WARNED: AtomicBool = AtomicBool::new(false);
    let mut out = std::io::stdout().lock();
    if let Err(err) = out.write_fmt(args) {
        if err.kind() == std::io::ErrorKind::BrokenPipe {
            std::process::exit(CLOSED_STDOUT_STATUS);
        }
        if !WARNED.swap(true, Ordering::Relaxed) {
            eprintln!("warning: cannot write to stdout ({err}); output is lost");
        }
    }
}

/// `print!` through [`write_stdout`].
#[macro_export]
macro_rules! out {
    ($($arg:tt)*) => {
        $crate::edge::write_stdout(format_args!($($arg)*))
    };
}

/// `println!` through [`write_stdout`].
#[macro_export]
macro_rules! outln {
    () => {
        $crate::edge::write_stdout(format_args!("\n"))
    };
    ($($arg:tt)*) => {
        $crate::edge::write_stdout(format_args!("{}\n", format_args!($($arg)*)))
    };
}

/// Resolves at the next SIGINT or SIGTERM (Ctrl-C where there is no
/// SIGTERM); poll it inside a tokio runtime. Where the handlers cannot be
/// installed it warns and never resolves: a stop nobody can ask for is no
/// reason to stop.
pub async fn stop_signal() {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{signal, SignalKind};
        let mut term = match signal(SignalKind::terminate()) {
            Ok(term) => term,
            Err(err) => {
                tracing::warn!(error = %err, "cannot listen for SIGTERM");
                return std::future::pending().await;
            }
        };
        let signalled = tokio::select! {
            res = tokio::signal::ctrl_c() => res.is_ok(),
            got = term.recv() => got.is_some(),
        };
        if !signalled {
            tracing::warn!("the signal handlers are gone");
            std::future::pending::<()>().await;
        }
    }
    #[cfg(not(unix))]
    if tokio::signal::ctrl_c().await.is_err() {
        tracing::warn!("cannot listen for Ctrl-C");
        std::future::pending::<()>().await;
    }
}

/// Resolves once the process that started this one has exited (the
/// process is then re-parented, so its parent id changes; polled every
/// second). A supervisor that dies without a word — `learner study` killed
/// with SIGKILL — thereby stops the children that only it tied together.
/// Never resolves where there are no parent ids (non-unix).
pub async fn parent_exit() {
    #[cfg(unix)]
    {
        let first = std::os::unix::process::parent_id();
        loop {
            tokio::time::sleep(Duration::from_secs(1)).await;
            if std::os::unix::process::parent_id() != first {
                return;
            }
        }
    }
    #[cfg(not(unix))]
    std::future::pending::<()>().await
}

/// A terminal's Ctrl-C reaches the whole process group, and a wrapper script
/// forwarding it sends a second signal right after: signals this close to the
/// first are the same stop request.
pub const SAME_STOP_REQUEST: Duration = Duration::from_secs(2);

/// For after a first stop signal (at `first`), on a task of its own: the
/// next signal at least [`SAME_STOP_REQUEST`] later prints `message` and
/// exits the process with `code` at once — the impatient second Ctrl-C.
pub async fn exit_on_another_signal(first: Instant, message: &'static str, code: i32) {
    loop {
        stop_signal().await;
        if first.elapsed() >= SAME_STOP_REQUEST {
            eprintln!("{message}");
            std::process::exit(code);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn huge_pages_go_on_unless_the_environment_decided() {
        use std::ffi::OsStr;
        assert_eq!(huge_pages_setting(None), Some("1"));
        assert_eq!(huge_pages_setting(Some(OsStr::new("0"))), None);
        assert_eq!(huge_pages_setting(Some(OsStr::new("1"))), None);
    }

    #[test]
    fn device_names_parse_or_say_what_is_wrong() {
        assert_eq!(parse_device("cpu"), Ok(Device::Cpu));
        assert_eq!(parse_device("gpu"), Err(DeviceError::Unknown("gpu".into())));
        assert_eq!(
            parse_device("cuda:x"),
            Err(DeviceError::Unknown("cuda:x".into()))
        );
        if !tch::Cuda::is_available() {
            let err = parse_device("cuda:1").expect_err("no CUDA here");
            assert_eq!(
                err.to_string(),
                "--device cuda:1: no CUDA device is available to libtorch"
            );
        }
    }
}
