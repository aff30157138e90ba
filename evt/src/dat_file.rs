//! Prophesee DAT files (CD events), which older datasets use: `%` header lines (`% Width`,
//! `% Height`, `% Version`), then a byte of event type and a byte of event size, then records
//! of a little-endian u32 timestamp (µs) and a u32 of packed x, y, polarity.
//!
//! Owns: streamed reading with 32-bit timestamp wraps unrolled. Never: loads a file whole.

use std::fs::File;
use std::io::{BufRead, BufReader, Read};
use std::path::{Path, PathBuf};

use crate::codec::{EventSink, Polarity};

/// What is wrong with a DAT file.
#[derive(Debug, thiserror::Error)]
pub enum DatFileError {
    /// Reading failed.
    #[error("{path}: {source}")]
    Io {
        /// file
        path: PathBuf,
        /// cause
        source: std::io::Error,
    },
    /// The type/size bytes do not describe 8-byte CD records.
    #[error("{path}: event type {event_type:#x} with size {size} is not a CD event file (type 0x0c, size 8)")]
    NotCd {
        /// file
        path: PathBuf,
        /// type byte
        event_type: u8,
        /// size byte
        size: u8,
    },
}

/// A DAT file opened for streaming.
pub struct DatReader {
    /// Sensor width from the header (default 1280).
    pub width: u16,
    /// Sensor height from the header (default 720).
    pub height: u16,
    /// Header version (2 unless the file says otherwise).
    pub version: u32,
    /// Bytes of event records.
    pub payload_len: u64,
    path: PathBuf,
    reader: BufReader<File>,
    last_raw_t: Option<u32>,
    loops: u64,
    partial: Vec<u8>,
    /// Bytes of a trailing incomplete record.
    pub truncated_bytes: u64,
}

impl DatReader {
    /// Opens `path` and reads its header.
    pub fn open(path: &Path) -> Result<Self, DatFileError> {
        let io = |source| DatFileError::Io {
            path: path.to_path_buf(),
            source,
        };
        let file = File::open(path).map_err(io)?;
        let total = file.metadata().map_err(io)?.len();
        let mut reader = BufReader::with_capacity(1 << 20, file);
        let (mut width, mut height, mut version) = (1280u16, 720u16, 2u32);
        let mut consumed = 0u64;
        loop {
            let peek = reader.fill_buf().map_err(io)?;
            if peek.first() != Some(&b'%') {
                break;
            }
            let mut line = Vec::new();
            reader.read_until(b'\n', &mut line).map_err(io)?;
            consumed += line.len() as u64;
            let text = String::from_utf8_lossy(&line);
            let mut words = text.trim_start_matches('%').split_whitespace();
            match (words.next(), words.next()) {
                (Some("Width"), Some(v)) => width = v.parse().unwrap_or(width),
                (Some("Height"), Some(v)) => height = v.parse().unwrap_or(height),
                (Some("Version"), Some(v)) => version = v.parse().unwrap_or(version),
                _ => {}
            }
        }
        let mut kind = [0u8; 2];
        reader.read_exact(&mut kind).map_err(io)?;
        consumed += 2;
        if kind[1] != 8 {
            return Err(DatFileError::NotCd {
                path: path.to_path_buf(),
                event_type: kind[0],
                size: kind[1],
            });
        }
        Ok(Self {
            width,
            height,
            version,
            payload_len: total.saturating_sub(consumed),
            path: path.to_path_buf(),
            reader,
            last_raw_t: None,
            loops: 0,
            partial: Vec::new(),
            truncated_bytes: 0,
        })
    }

    /// Reads up to `buf.len()` payload bytes and hands their events to `sink`; returns the
    /// bytes read (0 at the end).
    pub fn read_events<S: EventSink>(
        &mut self,
        buf: &mut [u8],
        sink: &mut S,
    ) -> Result<usize, DatFileError> {
        let n = self.reader.read(buf).map_err(|source| DatFileError::Io {
            path: self.path.clone(),
            source,
        })?;
        if n == 0 {
            self.truncated_bytes = self.partial.len() as u64;
            return Ok(0);
        }
        let mut data = &buf[..n];
        if !self.partial.is_empty() {
            let take = (8 - self.partial.len()).min(data.len());
            self.partial.extend_from_slice(&data[..take]);
            data = &data[take..];
            if self.partial.len() == 8 {
                let record: [u8; 8] = self.partial[..].try_into().unwrap_or([0; 8]);
                self.partial.clear();
                self.record(&record, sink);
            }
        }
        let mut chunks = data.chunks_exact(8);
        for c in chunks.by_ref() {
            let record: [u8; 8] = [c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]];
            self.record(&record, sink);
        }
        self.partial.extend_from_slice(chunks.remainder());
        Ok(n)
    }

    fn record<S: EventSink>(&mut self, r: &[u8; 8], sink: &mut S) {
        let raw_t = u32::from_le_bytes([r[0], r[1], r[2], r[3]]);
        let data = u32::from_le_bytes([r[4], r[5], r[6], r[7]]);
        if let Some(last) = self.last_raw_t {
            // 32-bit µs wraps every 71.6 min; a large backward step is a wrap.
            if raw_t < last && last - raw_t > 1 << 31 {
                self.loops += 1;
            }
        }
        self.last_raw_t = Some(raw_t);
        let t = (self.loops << 32) | raw_t as u64;
        let (x, y, p) = if self.version >= 2 {
            (data & 0x3FFF, (data >> 14) & 0x3FFF, (data >> 28) & 0xF)
        } else {
            (data & 0x1FF, (data >> 9) & 0xFF, (data >> 17) & 1)
        };
        if x < self.width as u32 && y < self.height as u32 {
            let polarity = if p != 0 { Polarity::On } else { Polarity::Off };
            sink.cd(t, x as u16, y as u16, polarity);
        }
    }
}

/// Writes a version-2 DAT file of CD events (for tests and exports).
pub fn write_dat(
    path: &Path,
    width: u16,
    height: u16,
    events: &[(u32, u16, u16, bool)],
) -> std::io::Result<()> {
    let mut out = format!(
        "% Data file containing CD events.\n% Version 2\n% Width {width}\n% Height {height}\n"
    )
    .into_bytes();
    out.extend_from_slice(&[0x0C, 8]);
    for &(t, x, y, on) in events {
        out.extend_from_slice(&t.to_le_bytes());
        let data = (x as u32 & 0x3FFF) | ((y as u32 & 0x3FFF) << 14) | ((on as u32) << 28);
        out.extend_from_slice(&data.to_le_bytes());
    }
    std::fs::write(path, out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::codec::{CdEvent, Event};

    #[test]
    fn reads_records_across_buffer_edges_and_unrolls_wraps() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("a.dat");
        let events = [
            (10u32, 5u16, 6u16, true),
            (u32::MAX - 1, 1279, 719, false),
            (3, 0, 0, true),
        ];
        write_dat(&path, 1280, 720, &events).unwrap();
        let mut reader = DatReader::open(&path).unwrap();
        assert_eq!(
            (reader.width, reader.height, reader.version),
            (1280, 720, 2)
        );
        assert_eq!(reader.payload_len, 24);
        let mut out: Vec<Event> = Vec::new();
        let mut buf = [0u8; 5];
        while reader.read_events(&mut buf, &mut out).unwrap() > 0 {}
        let expected = vec![
            Event::Cd(CdEvent {
                t_us: 10,
                x: 5,
                y: 6,
                polarity: Polarity::On,
            }),
            Event::Cd(CdEvent {
                t_us: u32::MAX as u64 - 1,
                x: 1279,
                y: 719,
                polarity: Polarity::Off,
            }),
            Event::Cd(CdEvent {
                t_us: (1 << 32) + 3,
                x: 0,
                y: 0,
                polarity: Polarity::On,
            }),
        ];
        assert_eq!(out, expected);
        assert_eq!(reader.truncated_bytes, 0);
    }

    #[test]
    fn non_cd_file_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("b.dat");
        std::fs::write(&path, b"% Version 2\n\x0c\x10").unwrap();
        assert!(matches!(
            DatReader::open(&path),
            Err(DatFileError::NotCd { .. })
        ));
    }
}
