//! Prophesee RAW files: an ASCII header of `% key value` lines ending with `% end`, then the
//! sensor's word stream (`event-camera.md` §1). Files written here are readable by Prophesee's
//! tools (same header keys, same encodings).
//!
//! Owns: header parsing and writing (unknown keys kept as read, in order), format and geometry
//! resolution (the `format` string with its options, legacy `evt`/`geometry` keys), streamed
//! reading, and atomic writing (temp file, fsync, rename). Never: loads a payload whole.

use std::fs::File;
use std::io::{BufRead, BufReader, Read, Write};
use std::path::{Path, PathBuf};

use crate::codec::{EventFormat, Evt21Endianness};

/// Default geometry when a header gives none (OpenEB's standalone decoder does the same).
pub const DEFAULT_GEOMETRY: (u16, u16) = (1280, 720);
/// Version of the recordings evsbox writes, recorded in the `evsbox_version` key.
pub const RECORDING_VERSION: &str = "1";

/// What is wrong with a RAW file.
#[derive(Debug, thiserror::Error)]
pub enum RawFileError {
    /// Reading or writing failed.
    #[error("{path}: {source}")]
    Io {
        /// file
        path: PathBuf,
        /// cause
        source: std::io::Error,
    },
    /// Neither `format` nor `evt` says what the payload is.
    #[error(
        "{path}: the header names no event format (no `format` or `evt` key); is this a RAW file?"
    )]
    NoFormat {
        /// file
        path: PathBuf,
    },
    /// A format evsbox does not decode.
    #[error("{path}: event format {name:?} is not supported (EVT2, EVT21 and EVT3 are)")]
    UnsupportedFormat {
        /// file
        path: PathBuf,
        /// format name
        name: String,
    },
    /// `format` and `geometry` disagree about the size.
    #[error("{path}: the format key says {format_size} but geometry says {geometry}")]
    ConflictingGeometry {
        /// file
        path: PathBuf,
        /// from format
        format_size: String,
        /// from geometry
        geometry: String,
    },
    /// A header value that cannot be understood.
    #[error("{path}: header key {key} has invalid value {value:?}")]
    BadValue {
        /// file
        path: PathBuf,
        /// key
        key: String,
        /// value
        value: String,
    },
}

/// A parsed header.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RawHeader {
    /// Every `% key value` line in file order (value whitespace collapsed), `end` excluded.
    pub entries: Vec<(String, String)>,
    /// Payload encoding.
    pub format: EventFormat,
    /// Sensor width.
    pub width: u16,
    /// Sensor height.
    pub height: u16,
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> RawFileError + '_ {
    move |source| RawFileError::Io {
        path: path.to_path_buf(),
        source,
    }
}

fn parse_size(value: &str, separator: char) -> Option<(u16, u16)> {
    let (w, h) = value.split_once(separator)?;
    Some((w.trim().parse().ok()?, h.trim().parse().ok()?))
}

impl RawHeader {
    /// A header for writing `format` at `width`×`height`, with the keys Prophesee's tools read.
    pub fn new(format: EventFormat, width: u16, height: u16) -> Self {
        let mut header = Self {
            entries: Vec::new(),
            format,
            width,
            height,
        };
        header.sync_format_keys();
        header.set("evsbox_version", RECORDING_VERSION);
        header
    }

    /// Value of `key` (the first occurrence).
    pub fn get(&self, key: &str) -> Option<&str> {
        self.entries
            .iter()
            .find(|(k, _)| k == key)
            .map(|(_, v)| v.as_str())
    }

    /// Sets `key`, replacing an existing value.
    pub fn set(&mut self, key: &str, value: &str) {
        match self.entries.iter_mut().find(|(k, _)| k == key) {
            Some(entry) => entry.1 = value.to_string(),
            None => self.entries.push((key.to_string(), value.to_string())),
        }
    }

    /// Rewrites `format`, `evt`, `geometry` (and `endianness`) from the typed fields, e.g. after
    /// a conversion.
    pub fn sync_format_keys(&mut self) {
        let mut format = format!(
            "{};height={};width={}",
            self.format.header_name(),
            self.height,
            self.width
        );
        if let EventFormat::Evt21(endianness) = self.format {
            let name = match endianness {
                Evt21Endianness::Legacy => "legacy",
                Evt21Endianness::Little => "little",
            };
            format.push_str(&format!(";endianness={name}"));
            self.set("endianness", name);
        } else {
            self.entries.retain(|(k, _)| k != "endianness");
        }
        self.set("format", &format);
        self.set("evt", self.format.legacy_evt());
        self.set("geometry", &format!("{}x{}", self.width, self.height));
    }

    /// The header bytes: keys in alphabetical order (as OpenEB writes them), then `% end`.
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut sorted: Vec<&(String, String)> = self.entries.iter().collect();
        sorted.sort_by(|a, b| a.0.cmp(&b.0));
        let mut out = Vec::new();
        for (key, value) in sorted {
            out.extend_from_slice(format!("% {key} {value}\n").as_bytes());
        }
        out.extend_from_slice(b"% end\n");
        out
    }

    /// Reads header lines from `reader`, leaving it at the first payload byte. `path` names the
    /// file in errors.
    pub fn read_from(reader: &mut impl BufRead, path: &Path) -> Result<Self, RawFileError> {
        let mut entries = Vec::new();
        loop {
            let peek = reader.fill_buf().map_err(io(path))?;
            if peek.len() < 2 || peek[0] != b'%' || peek[1] != b' ' {
                break;
            }
            let mut line = Vec::new();
            reader.read_until(b'\n', &mut line).map_err(io(path))?;
            let text = String::from_utf8_lossy(&line[2..]);
            let text = text.trim_end_matches(['\n', '\r']);
            let mut words = text.split_whitespace();
            let Some(key) = words.next() else {
                continue;
            };
            if key == "end" {
                break;
            }
            let value = words.collect::<Vec<_>>().join(" ");
            entries.push((key.to_string(), value));
        }
        Self::resolve(entries, path)
    }

    /// Works out format and geometry from header entries.
    pub fn resolve(entries: Vec<(String, String)>, path: &Path) -> Result<Self, RawFileError> {
        let get = |key: &str| {
            entries
                .iter()
                .find(|(k, _)| k == key)
                .map(|(_, v)| v.clone())
        };
        let bad = |key: &str, value: &str| RawFileError::BadValue {
            path: path.to_path_buf(),
            key: key.to_string(),
            value: value.to_string(),
        };
        let mut name: Option<String> = None;
        let mut format_size: Option<(u16, u16)> = None;
        let mut endianness = get("endianness");
        if let Some(format) = get("format") {
            let mut parts = format.split(';');
            name = parts.next().map(|s| s.trim().to_uppercase());
            let (mut w, mut h) = (None, None);
            for option in parts {
                match option.split_once('=') {
                    Some(("width", v)) => {
                        w = Some(v.trim().parse().map_err(|_| bad("format", &format))?)
                    }
                    Some(("height", v)) => {
                        h = Some(v.trim().parse().map_err(|_| bad("format", &format))?)
                    }
                    Some(("endianness", v)) => endianness = Some(v.trim().to_string()),
                    _ => {}
                }
            }
            if let (Some(w), Some(h)) = (w, h) {
                format_size = Some((w, h));
            }
        } else if let Some(evt) = get("evt") {
            name = Some(match evt.trim() {
                "2.0" => "EVT2".to_string(),
                "2.1" => "EVT21".to_string(),
                "3.0" => "EVT3".to_string(),
                other => return Err(bad("evt", other)),
            });
        }
        let geometry = match get("geometry") {
            Some(g) => Some(parse_size(&g, 'x').ok_or_else(|| bad("geometry", &g))?),
            None => None,
        };
        if let (Some(f), Some(g)) = (format_size, geometry) {
            if f != g {
                return Err(RawFileError::ConflictingGeometry {
                    path: path.to_path_buf(),
                    format_size: format!("{}x{}", f.0, f.1),
                    geometry: format!("{}x{}", g.0, g.1),
                });
            }
        }
        let (width, height) = format_size.or(geometry).unwrap_or(DEFAULT_GEOMETRY);
        let format = match name.as_deref() {
            None => {
                return Err(RawFileError::NoFormat {
                    path: path.to_path_buf(),
                })
            }
            Some("EVT2") => EventFormat::Evt2,
            Some("EVT3") => EventFormat::Evt3,
            Some("EVT21") => EventFormat::Evt21(match endianness.as_deref() {
                Some("little") => Evt21Endianness::Little,
                Some("legacy") | None => Evt21Endianness::Legacy,
                Some(other) => return Err(bad("endianness", other)),
            }),
            Some(other) => {
                return Err(RawFileError::UnsupportedFormat {
                    path: path.to_path_buf(),
                    name: other.to_string(),
                })
            }
        };
        if width == 0 || height == 0 || width > 2048 || height > 2048 {
            return Err(bad("geometry", &format!("{width}x{height}")));
        }
        Ok(Self {
            entries,
            format,
            width,
            height,
        })
    }
}

/// A RAW file opened for streaming.
pub struct RawReader {
    /// Its header.
    pub header: RawHeader,
    /// Payload bytes (file size minus header).
    pub payload_len: u64,
    path: PathBuf,
    reader: BufReader<File>,
}

impl RawReader {
    /// Opens `path` and reads its header.
    pub fn open(path: &Path) -> Result<Self, RawFileError> {
        let file = File::open(path).map_err(io(path))?;
        let total = file.metadata().map_err(io(path))?.len();
        let mut reader = BufReader::with_capacity(1 << 20, file);
        let header = RawHeader::read_from(&mut reader, path)?;
        let consumed = {
            use std::io::Seek;
            let position = reader.stream_position().map_err(io(path))?;
            position
        };
        Ok(Self {
            header,
            payload_len: total.saturating_sub(consumed),
            path: path.to_path_buf(),
            reader,
        })
    }

    /// Reads the next payload bytes into `buf`; 0 at the end.
    pub fn read_payload(&mut self, buf: &mut [u8]) -> Result<usize, RawFileError> {
        self.reader.read(buf).map_err(io(&self.path))
    }

    /// Goes back to the first payload byte (for looping replay).
    pub fn rewind(&mut self) -> Result<(), RawFileError> {
        use std::io::{Seek, SeekFrom};
        let total = self
            .reader
            .get_ref()
            .metadata()
            .map_err(io(&self.path))?
            .len();
        self.reader
            .seek(SeekFrom::Start(total - self.payload_len))
            .map_err(io(&self.path))?;
        Ok(())
    }
}

/// A RAW file being written: a temporary file that becomes `path` only on [`RawWriter::finish`].
pub struct RawWriter {
    path: PathBuf,
    temp: PathBuf,
    writer: Option<std::io::BufWriter<File>>,
}

impl RawWriter {
    /// Starts writing `path` with `header`.
    pub fn create(path: &Path, header: &RawHeader) -> Result<Self, RawFileError> {
        let temp = path.with_file_name(format!(
            ".{}.tmp-{}",
            path.file_name().and_then(|n| n.to_str()).unwrap_or("raw"),
            std::process::id()
        ));
        let file = File::create(&temp).map_err(io(&temp))?;
        let mut writer = std::io::BufWriter::with_capacity(1 << 20, file);
        writer.write_all(&header.to_bytes()).map_err(io(&temp))?;
        Ok(Self {
            path: path.to_path_buf(),
            temp,
            writer: Some(writer),
        })
    }

    /// Appends payload bytes.
    pub fn write_payload(&mut self, bytes: &[u8]) -> Result<(), RawFileError> {
        match self.writer.as_mut() {
            Some(w) => w.write_all(bytes).map_err(io(&self.temp)),
            None => Ok(()),
        }
    }

    /// Flushes, fsyncs and renames into place; the file appears whole or not at all.
    pub fn finish(mut self) -> Result<(), RawFileError> {
        let Some(writer) = self.writer.take() else {
            return Ok(());
        };
        let file = writer.into_inner().map_err(|e| RawFileError::Io {
            path: self.temp.clone(),
            source: e.into_error(),
        })?;
        file.sync_all().map_err(io(&self.temp))?;
        std::fs::rename(&self.temp, &self.path).map_err(io(&self.path))?;
        self.temp = PathBuf::new();
        if let Some(dir) = self.path.parent() {
            if let Ok(d) = File::open(if dir.as_os_str().is_empty() {
                Path::new(".")
            } else {
                dir
            }) {
                let _ = d.sync_all();
            }
        }
        Ok(())
    }
}

impl Drop for RawWriter {
    fn drop(&mut self) {
        // Not finished: leave no half-written temp file behind.
        if !self.temp.as_os_str().is_empty() {
            let _ = std::fs::remove_file(&self.temp);
        }
    }
}

/// Why a recording could not be written.
#[derive(Debug, thiserror::Error)]
pub enum WriteEventsError {
    /// The file.
    #[error(transparent)]
    File(#[from] RawFileError),
    /// The events.
    #[error(transparent)]
    Encode(#[from] crate::codec::EncodeError),
}

/// Writes `events` (time-ordered) as a RAW file of `format` for a `width`×`height` sensor,
/// atomically.
pub fn write_events(
    path: &Path,
    format: EventFormat,
    width: u16,
    height: u16,
    events: &[crate::codec::Event],
) -> Result<(), WriteEventsError> {
    let mut encoder = match format {
        EventFormat::Evt3 => {
            crate::codec::AnyEncoder::Evt3(crate::codec::evt3::Evt3Encoder::new(width))
        }
        f => crate::codec::AnyEncoder::new(f),
    };
    let mut writer = RawWriter::create(path, &RawHeader::new(format, width, height))?;
    let mut bytes = Vec::with_capacity(1 << 20);
    for piece in events.chunks(1 << 16) {
        bytes.clear();
        encoder.encode(piece, &mut bytes)?;
        writer.write_payload(&bytes)?;
    }
    writer.finish()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &[u8]) -> Result<(RawHeader, Vec<u8>), RawFileError> {
        let mut reader = std::io::Cursor::new(text.to_vec());
        let header = RawHeader::read_from(&mut reader, Path::new("t.raw"))?;
        let mut rest = Vec::new();
        reader.read_to_end(&mut rest).unwrap();
        Ok((header, rest))
    }

    #[test]
    fn format_string_with_options_and_unknown_keys_kept() {
        let (h, rest) = parse(
            b"% camera_integrator_name Prophesee\n% date 2023-01-02 10:11:12\n% format EVT3;height=720;width=1280\n% odd_key   a   b  c\n% end\n\x01\x80",
        )
        .unwrap();
        assert_eq!(
            (h.format, h.width, h.height),
            (EventFormat::Evt3, 1280, 720)
        );
        assert_eq!(h.get("odd_key"), Some("a b c"));
        assert_eq!(h.get("date"), Some("2023-01-02 10:11:12"));
        assert_eq!(rest, b"\x01\x80");
    }

    #[test]
    fn legacy_keys_endianness_and_missing_end() {
        let (h, rest) = parse(b"% evt 2.1\n% geometry 640x480\n\x00\x00").unwrap();
        assert_eq!(h.format, EventFormat::Evt21(Evt21Endianness::Legacy));
        assert_eq!((h.width, h.height), (640, 480));
        assert_eq!(rest, b"\x00\x00");
        let (h, _) =
            parse(b"% format EVT21;height=320;width=320;endianness=little\n% end\n").unwrap();
        assert_eq!(h.format, EventFormat::Evt21(Evt21Endianness::Little));
        let (h, _) = parse(b"% format EVT2\n% end\n").unwrap();
        assert_eq!(
            (h.format, h.width, h.height),
            (EventFormat::Evt2, 1280, 720)
        );
    }

    #[test]
    fn header_errors_are_specific() {
        assert!(matches!(
            parse(b"% date x\n% end\n"),
            Err(RawFileError::NoFormat { .. })
        ));
        assert!(matches!(
            parse(b"% format HISTO3D\n% end\n"),
            Err(RawFileError::UnsupportedFormat { .. })
        ));
        assert!(matches!(
            parse(b"% format EVT3;height=720;width=1280\n% geometry 640x480\n% end\n"),
            Err(RawFileError::ConflictingGeometry { .. })
        ));
        assert!(matches!(
            parse(b"% evt 9.0\n% end\n"),
            Err(RawFileError::BadValue { .. })
        ));
        assert!(matches!(
            parse(b"% geometry 12\n% evt 3.0\n% end\n"),
            Err(RawFileError::BadValue { .. })
        ));
        assert!(matches!(parse(b""), Err(RawFileError::NoFormat { .. })));
    }

    #[test]
    fn written_header_is_sorted_and_reads_back() {
        let mut header = RawHeader::new(EventFormat::Evt21(Evt21Endianness::Legacy), 1280, 720);
        header.set("serial_number", "00ca0009");
        let bytes = header.to_bytes();
        let text = String::from_utf8(bytes.clone()).unwrap();
        let keys: Vec<&str> = text.lines().map(|l| l.split(' ').nth(1).unwrap()).collect();
        let mut sorted = keys[..keys.len() - 1].to_vec();
        sorted.sort();
        assert_eq!(&keys[..keys.len() - 1], &sorted[..]);
        assert!(text.contains("% format EVT21;height=720;width=1280;endianness=legacy\n"));
        assert!(text.ends_with("% end\n"));
        let (back, _) = parse(&bytes).unwrap();
        assert_eq!(
            (back.format, back.width, back.height),
            (header.format, 1280, 720)
        );
        assert_eq!(back.get("serial_number"), Some("00ca0009"));
    }

    #[test]
    fn writer_is_atomic() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("rec.raw");
        let header = RawHeader::new(EventFormat::Evt3, 1280, 720);
        {
            let mut w = RawWriter::create(&path, &header).unwrap();
            w.write_payload(&[1, 2, 3]).unwrap();
            // dropped unfinished: nothing appears
        }
        assert!(!path.exists());
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
        let mut w = RawWriter::create(&path, &header).unwrap();
        w.write_payload(&[0x00, 0x80]).unwrap();
        w.finish().unwrap();
        let mut r = RawReader::open(&path).unwrap();
        assert_eq!(r.payload_len, 2);
        let mut buf = [0u8; 8];
        assert_eq!(r.read_payload(&mut buf).unwrap(), 2);
        assert_eq!(&buf[..2], &[0x00, 0x80]);
    }
}
