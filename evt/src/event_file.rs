//! Any event file evsbox reads: a RAW file (EVT 2.0/2.1/3.0) or a DAT file (by the `.dat`
//! extension), streamed in 1 MiB pieces through the right decoder into an [`EventSink`].
//!
//! Owns: choosing the reader and reporting progress. Never: loads a file whole.

use std::path::Path;

use crate::codec::{AnyDecoder, DecodeStats, EventFormat, EventSink};
use crate::dat_file::{DatFileError, DatReader};
use crate::raw_file::{RawFileError, RawHeader, RawReader};

/// Bytes read per step.
pub const READ_CHUNK: usize = 1 << 20;

/// Why an event file could not be read.
#[derive(Debug, thiserror::Error)]
pub enum EventFileError {
    /// RAW file problem.
    #[error(transparent)]
    Raw(#[from] RawFileError),
    /// DAT file problem.
    #[error(transparent)]
    Dat(#[from] DatFileError),
}

/// What kind of file it is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FileKind {
    /// RAW with this payload format.
    Raw(EventFormat),
    /// DAT (CD events only).
    Dat,
}

impl FileKind {
    /// Name for reports: `evt2`, `evt21`, `evt3` or `dat`.
    pub fn name(self) -> &'static str {
        match self {
            Self::Raw(f) => f.cli_name(),
            Self::Dat => "dat",
        }
    }
}

enum Source {
    Raw(Box<(RawReader, AnyDecoder)>),
    Dat(Box<DatReader>),
}

/// An open event file.
pub struct EventFile {
    /// Its kind.
    pub kind: FileKind,
    /// Sensor width.
    pub width: u16,
    /// Sensor height.
    pub height: u16,
    /// Payload bytes.
    pub payload_len: u64,
    /// The RAW header, for RAW files.
    pub raw_header: Option<RawHeader>,
    source: Source,
    buffer: Vec<u8>,
    done_bytes: u64,
}

impl EventFile {
    /// Opens `path` (`.dat` → DAT, anything else → RAW).
    pub fn open(path: &Path) -> Result<Self, EventFileError> {
        let is_dat = path
            .extension()
            .and_then(|e| e.to_str())
            .is_some_and(|e| e.eq_ignore_ascii_case("dat"));
        if is_dat {
            let reader = DatReader::open(path)?;
            Ok(Self {
                kind: FileKind::Dat,
                width: reader.width,
                height: reader.height,
                payload_len: reader.payload_len,
                raw_header: None,
                source: Source::Dat(Box::new(reader)),
                buffer: vec![0; READ_CHUNK],
                done_bytes: 0,
            })
        } else {
            let reader = RawReader::open(path)?;
            let header = reader.header.clone();
            let decoder = AnyDecoder::new(header.format, header.width, header.height);
            Ok(Self {
                kind: FileKind::Raw(header.format),
                width: header.width,
                height: header.height,
                payload_len: reader.payload_len,
                raw_header: Some(header),
                source: Source::Raw(Box::new((reader, decoder))),
                buffer: vec![0; READ_CHUNK],
                done_bytes: 0,
            })
        }
    }

    /// Decodes the next piece into `sink`; returns false at the end of the file.
    pub fn step<S: EventSink>(&mut self, sink: &mut S) -> Result<bool, EventFileError> {
        match &mut self.source {
            Source::Raw(raw) => {
                let (reader, decoder) = &mut **raw;
                let n = reader.read_payload(&mut self.buffer)?;
                if n == 0 {
                    decoder.finish();
                    return Ok(false);
                }
                decoder.decode(&self.buffer[..n], sink);
                self.done_bytes += n as u64;
            }
            Source::Dat(reader) => {
                let n = reader.read_events(&mut self.buffer, sink)?;
                if n == 0 {
                    return Ok(false);
                }
                self.done_bytes += n as u64;
            }
        }
        Ok(true)
    }

    /// Decodes everything into `sink`, calling `progress(done, total)` after each piece.
    pub fn read_all<S: EventSink>(
        &mut self,
        sink: &mut S,
        mut progress: impl FnMut(u64, u64),
    ) -> Result<(), EventFileError> {
        while self.step(sink)? {
            progress(self.done_bytes, self.payload_len);
        }
        Ok(())
    }

    /// Payload bytes read so far.
    pub fn done_bytes(&self) -> u64 {
        self.done_bytes
    }

    /// Decoder counters (DAT files: only truncation).
    pub fn stats(&self) -> DecodeStats {
        match &self.source {
            Source::Raw(raw) => *raw.1.stats(),
            Source::Dat(r) => DecodeStats {
                bytes: self.done_bytes,
                truncated_bytes: r.truncated_bytes,
                ..DecodeStats::default()
            },
        }
    }

    /// Protocol errors so far.
    pub fn decode_errors(&self) -> u64 {
        self.stats().errors()
    }
}
