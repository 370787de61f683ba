//! What both binaries do at their edges, written once: turning a `--device`
//! name into a libtorch device, and installing the `tracing` subscriber.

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

#[cfg(test)]
mod tests {
    use super::*;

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
