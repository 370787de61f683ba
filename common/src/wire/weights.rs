//! Weight blobs on the wire: cutting one blob into [`pb::WeightsChunk`]
//! frames of at most [`MAX_CHUNK_BYTES`](super::MAX_CHUNK_BYTES) and putting
//! it back together with every frame checked.
//!
//! Chunking keeps every message small whatever the model size (nothing
//! relies on raising gRPC's message limit), and the CRC-32 of the whole blob,
//! repeated in every frame, catches a frame lost, reordered or corrupted on
//! the way. The blob's content is opaque here.

use bytes::Bytes;

use super::pb;

/// CRC-32 (IEEE) of a whole blob, as carried in every frame.
pub fn checksum(blob: &[u8]) -> u32 {
    crc32fast::hash(blob)
}

/// The frames of one blob, in order, produced lazily: each frame's `data` is
/// a slice of the shared blob, not a copy.
#[derive(Clone, Debug)]
pub struct WeightsChunks {
    version: u64,
    blob: Bytes,
    checksum: u32,
    max_chunk: usize,
    offset: usize,
    /// Whether the (single, empty) frame of an empty blob has been produced.
    done_empty: bool,
}

impl WeightsChunks {
    /// Frames of `blob` at `version`, `checksum` being [`checksum`]`(blob)`
    /// (passed in so a blob served many times is hashed once).
    ///
    /// # Panics
    ///
    /// If `max_chunk` is 0 (a programming error).
    pub fn new(version: u64, blob: Bytes, checksum: u32, max_chunk: usize) -> WeightsChunks {
        assert!(max_chunk > 0, "weight chunks need a positive size");
        WeightsChunks {
            version,
            blob,
            checksum,
            max_chunk,
            offset: 0,
            done_empty: false,
        }
    }
}

impl Iterator for WeightsChunks {
    type Item = pb::WeightsChunk;

    fn next(&mut self) -> Option<pb::WeightsChunk> {
        let total = self.blob.len();
        if self.offset >= total {
            // An empty blob still travels as one frame, so the receiver
            // learns its version and checksum.
            if total == 0 && !self.done_empty {
                self.done_empty = true;
            } else {
                return None;
            }
        }
        let end = total.min(self.offset + self.max_chunk);
        let frame = pb::WeightsChunk {
            version: self.version,
            offset: self.offset as u64,
            total_bytes: total as u64,
            checksum: self.checksum,
            data: self.blob.slice(self.offset..end),
        };
        self.offset = end;
        Some(frame)
    }
}

/// Why received frames do not make up the announced blob.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum WeightsError {
    /// The stream ended before the first frame.
    #[error("no weight frames received")]
    NoFrames,
    /// A frame disagrees with the first one on version, size or checksum.
    #[error("frame at offset {offset} has {field} {got}, the first frame said {want}")]
    Inconsistent {
        /// Field name.
        field: &'static str,
        /// Offset of the frame.
        offset: u64,
        /// Its value.
        got: u64,
        /// The first frame's value.
        want: u64,
    },
    /// A frame does not start where the previous one ended.
    #[error("frame at offset {got}, expected offset {want}")]
    OutOfOrder {
        /// Its offset.
        got: u64,
        /// Bytes received so far.
        want: u64,
    },
    /// A frame is larger than the protocol allows.
    #[error("frame of {len} bytes exceeds the {max}-byte chunk limit")]
    ChunkTooLarge {
        /// Its size.
        len: usize,
        /// The limit.
        max: usize,
    },
    /// The frames run past the announced size.
    #[error("frames run past the announced {total} bytes")]
    Overflow {
        /// Announced size.
        total: u64,
    },
    /// The announced size is more than the receiver accepts.
    #[error("blob of {total} bytes exceeds the receiver's limit of {limit}")]
    TooLarge {
        /// Announced size.
        total: u64,
        /// The receiver's limit.
        limit: usize,
    },
    /// The stream ended before the announced size was reached.
    #[error("received {got} of {total} bytes")]
    Truncated {
        /// Bytes received.
        got: u64,
        /// Announced size.
        total: u64,
    },
    /// The bytes do not hash to the announced checksum.
    #[error("checksum {got:#010x} does not match the announced {want:#010x}")]
    Checksum {
        /// CRC-32 of the bytes received.
        got: u32,
        /// CRC-32 announced.
        want: u32,
    },
}

/// Puts one blob back together from its frames, checking each as it comes.
#[derive(Debug)]
pub struct WeightsAssembler {
    /// `(version, total_bytes, checksum)` of the first frame.
    header: Option<(u64, u64, u32)>,
    buf: Vec<u8>,
    max_total: usize,
    max_chunk: usize,
}

impl WeightsAssembler {
    /// An assembler accepting blobs of at most `max_total` bytes in frames of
    /// at most `max_chunk` bytes (a hostile size never makes it allocate more).
    pub fn new(max_total: usize, max_chunk: usize) -> WeightsAssembler {
        WeightsAssembler {
            header: None,
            buf: Vec::new(),
            max_total,
            max_chunk,
        }
    }

    /// Appends the next frame.
    pub fn push(&mut self, frame: pb::WeightsChunk) -> Result<(), WeightsError> {
        if frame.data.len() > self.max_chunk {
            return Err(WeightsError::ChunkTooLarge {
                len: frame.data.len(),
                max: self.max_chunk,
            });
        }
        let (version, total, checksum) = match self.header {
            Some(header) => header,
            None => {
                if frame.total_bytes > self.max_total as u64 {
                    return Err(WeightsError::TooLarge {
                        total: frame.total_bytes,
                        limit: self.max_total,
                    });
                }
                let header = (frame.version, frame.total_bytes, frame.checksum);
                self.header = Some(header);
                // Bounded by max_total above, so the announced size is safe
                // to reserve.
                self.buf.reserve_exact(frame.total_bytes as usize);
                header
            }
        };
        for (field, got, want) in [
            ("version", frame.version, version),
            ("total_bytes", frame.total_bytes, total),
            ("checksum", u64::from(frame.checksum), u64::from(checksum)),
        ] {
            if got != want {
                return Err(WeightsError::Inconsistent {
                    field,
                    offset: frame.offset,
                    got,
                    want,
                });
            }
        }
        let received = self.buf.len() as u64;
        if frame.offset != received {
            return Err(WeightsError::OutOfOrder {
                got: frame.offset,
                want: received,
            });
        }
        if received + frame.data.len() as u64 > total {
            return Err(WeightsError::Overflow { total });
        }
        self.buf.extend_from_slice(&frame.data);
        Ok(())
    }

    /// The whole blob and its version, once every byte arrived and the
    /// checksum matches.
    pub fn finish(self) -> Result<(u64, Vec<u8>), WeightsError> {
        let (version, total, want) = self.header.ok_or(WeightsError::NoFrames)?;
        let got_len = self.buf.len() as u64;
        if got_len != total {
            return Err(WeightsError::Truncated {
                got: got_len,
                total,
            });
        }
        let got = checksum(&self.buf);
        if got != want {
            return Err(WeightsError::Checksum { got, want });
        }
        Ok((version, self.buf))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::wire::MAX_CHUNK_BYTES;

    fn blob(len: usize) -> Vec<u8> {
        // A pattern that is not periodic in 1 MiB, so a swapped frame shows.
        (0..len).map(|i| (i * 31 + i / 4093) as u8).collect()
    }

    fn frames(version: u64, data: &[u8]) -> Vec<pb::WeightsChunk> {
        let bytes = Bytes::copy_from_slice(data);
        WeightsChunks::new(version, bytes, checksum(data), MAX_CHUNK_BYTES).collect()
    }

    fn assemble(frames: Vec<pb::WeightsChunk>) -> Result<(u64, Vec<u8>), WeightsError> {
        let mut asm = WeightsAssembler::new(64 << 20, MAX_CHUNK_BYTES);
        for f in frames {
            asm.push(f)?;
        }
        asm.finish()
    }

    #[test]
    fn a_3_5_mib_blob_round_trips_in_1_mib_frames() {
        let data = blob(7 << 19);
        let fs = frames(9, &data);
        assert_eq!(fs.len(), 4);
        assert!(fs.iter().all(|f| f.data.len() <= MAX_CHUNK_BYTES));
        assert_eq!(fs[3].data.len(), 1 << 19);
        assert_eq!(assemble(fs), Ok((9, data)));
    }

    #[test]
    fn an_empty_blob_is_one_empty_frame() {
        let fs = frames(2, &[]);
        assert_eq!(fs.len(), 1);
        assert_eq!(assemble(fs), Ok((2, Vec::new())));
    }

    #[test]
    fn corrupt_lost_reordered_or_mixed_frames_are_detected() {
        let data = blob(7 << 19);

        let mut fs = frames(9, &data);
        let mut bytes = fs[2].data.to_vec();
        bytes[100] ^= 0x40;
        fs[2].data = bytes.into();
        assert!(matches!(assemble(fs), Err(WeightsError::Checksum { .. })));

        let mut fs = frames(9, &data);
        fs.pop();
        assert_eq!(
            assemble(fs),
            Err(WeightsError::Truncated {
                got: 3 << 20,
                total: 7 << 19
            })
        );

        let mut fs = frames(9, &data);
        fs.swap(1, 2);
        assert!(matches!(assemble(fs), Err(WeightsError::OutOfOrder { .. })));

        let mut fs = frames(9, &data);
        fs[1].version = 10;
        assert!(matches!(
            assemble(fs),
            Err(WeightsError::Inconsistent {
                field: "version",
                ..
            })
        ));

        let mut fs = frames(9, &data);
        let extra = fs[3].clone();
        fs.push(pb::WeightsChunk {
            offset: 7 << 19,
            ..extra
        });
        assert_eq!(assemble(fs), Err(WeightsError::Overflow { total: 7 << 19 }));

        assert_eq!(assemble(Vec::new()), Err(WeightsError::NoFrames));
    }

    #[test]
    fn hostile_sizes_are_refused_before_allocating() {
        let mut asm = WeightsAssembler::new(1 << 20, MAX_CHUNK_BYTES);
        let frame = pb::WeightsChunk {
            version: 1,
            offset: 0,
            total_bytes: u64::MAX,
            checksum: 0,
            data: Bytes::new(),
        };
        assert!(matches!(
            asm.push(frame),
            Err(WeightsError::TooLarge { .. })
        ));
        let mut asm = WeightsAssembler::new(8 << 20, 16);
        let frame = pb::WeightsChunk {
            version: 1,
            offset: 0,
            total_bytes: 32,
            checksum: 0,
            data: vec![0; 32].into(),
        };
        assert!(matches!(
            asm.push(frame),
            Err(WeightsError::ChunkTooLarge { len: 32, max: 16 })
        ));
    }
}
