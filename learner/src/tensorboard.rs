//! TensorBoard event files in the run dir, so that `tensorboard --logdir
//! runs/` shows a run live next to its CSVs.
//!
//! Written here rather than through a crate: the Rust crates that write
//! event files (`tensorboard-rs`, `syntaxdot-summary`, `tfrecord`) are
//! unmaintained, and the format is small. An event file is a TFRecord
//! stream: each record is `u64 length (LE) | u32 masked CRC-32C of the
//! length | payload | u32 masked CRC-32C of the payload`, and each payload an
//! `Event` protobuf (tensorflow/core/util/event.proto; the subset below keeps
//! that file's field numbers). Scalars go in as `Summary.Value.simple_value`,
//! which TensorBoard's loaders read as scalar summaries.
//!
//! The step of every event is the run's frame count (the x axis of every
//! RL curve). A resumed run opens a new file that starts with a
//! `SessionLog START` event at the checkpoint's frames + 1: TensorBoard then
//! drops the events of the old files past the checkpoint, which the resumed
//! run writes again (the CSVs drop those rows the same way).

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

use anyhow::{Context, Result};
use prost::Message;

/// `tensorflow.Event`: one record of an event file.
#[derive(Clone, PartialEq, prost::Message)]
struct Event {
    #[prost(double, tag = "1")]
    wall_time: f64,
    #[prost(int64, tag = "2")]
    step: i64,
    #[prost(oneof = "What", tags = "3, 5, 7")]
    what: Option<What>,
}

#[derive(Clone, PartialEq, prost::Oneof)]
enum What {
    /// Must be the first event of a file: `brain.Event:2`.
    #[prost(string, tag = "3")]
    FileVersion(String),
    #[prost(message, tag = "5")]
    Summary(Summary),
    // 6 is the deprecated `log_message`.
    #[prost(message, tag = "7")]
    SessionLog(SessionLog),
}

/// `tensorflow.Summary`.
#[derive(Clone, PartialEq, prost::Message)]
struct Summary {
    #[prost(message, repeated, tag = "1")]
    value: Vec<SummaryValue>,
}

/// `tensorflow.Summary.Value` with only the `simple_value` member of its
/// `value` oneof (a oneof member and a proto3 `optional` share one wire
/// format).
#[derive(Clone, PartialEq, prost::Message)]
struct SummaryValue {
    #[prost(string, tag = "1")]
    tag: String,
    #[prost(float, optional, tag = "2")]
    simple_value: Option<f32>,
}

/// `tensorflow.SessionLog`.
#[derive(Clone, PartialEq, prost::Message)]
struct SessionLog {
    /// `SessionStatus`: 1 = START.
    #[prost(int32, tag = "1")]
    status: i32,
    #[prost(string, tag = "3")]
    msg: String,
}

const SESSION_START: i32 = 1;

/// An open event file.
pub struct EventWriter {
    out: BufWriter<File>,
    path: PathBuf,
}

impl EventWriter {
    /// Creates a new event file in `dir`. `resumed_from` is the frame count
    /// of the checkpoint a resumed run continues from (`None` for a fresh
    /// run).
    pub fn create(dir: &Path, resumed_from: Option<u64>) -> Result<EventWriter> {
        let now = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .unwrap_or_default();
        let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
            .map(|h| h.trim().to_owned())
            .ok()
            .filter(|h| !h.is_empty() && !h.contains('/'))
            .unwrap_or_else(|| "localhost".to_owned());
        // TensorBoard orders a run's files by name: seconds, then the pid
        // and nanoseconds keep two files opened in one second apart.
        let name = format!(
            "events.out.tfevents.{:010}.{host}.{}.{:09}",
            now.as_secs(),
            std::process::id(),
            now.subsec_nanos()
        );
        let path = dir.join(name);
        let file = File::create(&path).with_context(|| format!("creating {}", path.display()))?;
        let mut w = EventWriter {
            out: BufWriter::new(file),
            path,
        };
        w.write(0, Some(What::FileVersion("brain.Event:2".to_owned())))?;
        if let Some(frames) = resumed_from {
            let step = frames.saturating_add(1);
            w.write(
                step,
                Some(What::SessionLog(SessionLog {
                    status: SESSION_START,
                    msg: format!("resumed from the checkpoint at {frames} frames"),
                })),
            )?;
        }
        w.flush()?;
        Ok(w)
    }

    /// The file's path.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// One event holding `values` as scalars at `step` (non-finite values,
    /// e.g. a loss the variant does not have, are left out).
    pub fn scalars<'a>(
        &mut self,
        step: u64,
        values: impl IntoIterator<Item = (&'a str, f64)>,
    ) -> Result<()> {
        let value: Vec<SummaryValue> = values
            .into_iter()
            .filter(|(_, v)| v.is_finite())
            .map(|(tag, v)| SummaryValue {
                tag: tag.to_owned(),
                simple_value: Some(v as f32),
            })
            .collect();
        if value.is_empty() {
            return Ok(());
        }
        self.write(step, Some(What::Summary(Summary { value })))
    }

    /// Pushes what was written to the file, so a live TensorBoard sees it.
    pub fn flush(&mut self) -> Result<()> {
        self.out
            .flush()
            .with_context(|| format!("writing {}", self.path.display()))
    }

    fn write(&mut self, step: u64, what: Option<What>) -> Result<()> {
        let wall_time = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map(|d| d.as_secs_f64())
            .unwrap_or(0.0);
        let event = Event {
            wall_time,
            step: i64::try_from(step).unwrap_or(i64::MAX),
            what,
        };
        let record = tfrecord(&event.encode_to_vec());
        self.out
            .write_all(&record)
            .with_context(|| format!("writing {}", self.path.display()))
    }
}

/// One TFRecord around `payload`.
fn tfrecord(payload: &[u8]) -> Vec<u8> {
    let len = (payload.len() as u64).to_le_bytes();
    let mut rec = Vec::with_capacity(payload.len() + 16);
    rec.extend_from_slice(&len);
    rec.extend_from_slice(&masked_crc32c(&len).to_le_bytes());
    rec.extend_from_slice(payload);
    rec.extend_from_slice(&masked_crc32c(payload).to_le_bytes());
    rec
}

/// TFRecord's checksum: CRC-32C, rotated and offset so that a CRC over data
/// holding CRCs stays well distributed.
fn masked_crc32c(data: &[u8]) -> u32 {
    let crc = crc32c(data);
    crc.rotate_right(15).wrapping_add(0xa282_ead8)
}

/// CRC-32C (Castagnoli, reflected polynomial 0x82F63B78), table-driven.
fn crc32c(data: &[u8]) -> u32 {
    static TABLE: std::sync::OnceLock<[u32; 256]> = std::sync::OnceLock::new();
    let table = TABLE.get_or_init(|| {
        let mut t = [0u32; 256];
        for (i, slot) in t.iter_mut().enumerate() {
            let mut c = i as u32;
            for _ in 0..8 {
                c = if c & 1 == 1 {
                    (c >> 1) ^ 0x82F6_3B78
                } else {
                    c >> 1
                };
            }
            *slot = c;
        }
        t
    });
    let mut crc = !0u32;
    for &b in data {
        crc = table[((crc ^ b as u32) & 0xff) as usize] ^ (crc >> 8);
    }
    !crc
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc32c_matches_the_standard_check_values() {
        // The CRC catalogue's check value, and RFC 3720's 32 zero bytes.
        assert_eq!(crc32c(b"123456789"), 0xE306_9283);
        assert_eq!(crc32c(&[0u8; 32]), 0x8A91_36AA);
        assert_eq!(crc32c(&[0xffu8; 32]), 0x62A8_AB43);
    }

    #[test]
    fn records_frame_their_payload_with_checked_lengths() {
        let payload = b"hello event";
        let rec = tfrecord(payload);
        assert_eq!(rec.len(), payload.len() + 16);
        let len = u64::from_le_bytes(rec[..8].try_into().expect("8 bytes"));
        assert_eq!(len, payload.len() as u64);
        let len_crc = u32::from_le_bytes(rec[8..12].try_into().expect("4 bytes"));
        assert_eq!(len_crc, masked_crc32c(&rec[..8]));
        assert_eq!(&rec[12..12 + payload.len()], payload);
        let data_crc = u32::from_le_bytes(rec[12 + payload.len()..].try_into().expect("4 bytes"));
        assert_eq!(data_crc, masked_crc32c(payload));
    }

    #[test]
    fn a_file_decodes_back_into_its_events() {
        let dir = std::env::temp_dir().join(format!("bimrl-tb-unit-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("dir");
        let mut w = EventWriter::create(&dir, Some(41)).expect("create");
        w.scalars(50, [("a/x", 1.5), ("a/nan", f64::NAN), ("b/y", -2.0)])
            .expect("write");
        w.flush().expect("flush");
        let bytes = std::fs::read(w.path()).expect("read");
        let mut events = Vec::new();
        let mut at = 0;
        while at < bytes.len() {
            let len = u64::from_le_bytes(bytes[at..at + 8].try_into().expect("len")) as usize;
            let payload = &bytes[at + 12..at + 12 + len];
            events.push(Event::decode(payload).expect("event"));
            at += len + 16;
        }
        assert_eq!(events.len(), 3);
        assert_eq!(
            events[0].what,
            Some(What::FileVersion("brain.Event:2".into()))
        );
        assert!(matches!(&events[1].what, Some(What::SessionLog(s)) if s.status == 1));
        assert_eq!(events[1].step, 42);
        let Some(What::Summary(s)) = &events[2].what else {
            panic!("a summary: {:?}", events[2]);
        };
        assert_eq!(events[2].step, 50);
        let tags: Vec<(&str, Option<f32>)> = s
            .value
            .iter()
            .map(|v| (v.tag.as_str(), v.simple_value))
            .collect();
        assert_eq!(tags, vec![("a/x", Some(1.5)), ("b/y", Some(-2.0))]);
        std::fs::remove_dir_all(&dir).ok();
    }
}
