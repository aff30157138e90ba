//! A folder of images with a timestamp index, for replay and tests: the RGB side of a
//! recording (`evsbox_dataset::frames`: `frames.csv` and 8-bit PNG images beside it;
//! event_t_us may be empty when the frame was never paired).
//!
//! Owns: index parsing and image loading. Never: loads more than one image ahead.

use std::path::{Path, PathBuf};

use evsbox_schemas::capture_to_preprocess::PixelFormat;

use super::{RgbError, RgbFrame, RgbSource};

use evsbox_dataset::frames::{self, Channels, INDEX_FILE};

#[derive(Debug, Clone)]
struct Entry {
    frame_id: u64,
    device_timestamp_ns: u64,
    event_t_us: Option<u64>,
    exposure_us: u32,
    file: PathBuf,
}

/// The folder source.
pub struct FolderSource {
    entries: Vec<Entry>,
    next: usize,
    started: std::time::Instant,
    /// Added to every event time and device timestamp (µs) of the current pass.
    offset_us: u64,
    /// Added to every frame id of the current pass.
    frame_id_offset: u64,
}

fn file_error(path: &Path, e: impl std::fmt::Display) -> RgbError {
    RgbError::File {
        path: path.display().to_string(),
        message: e.to_string(),
    }
}

impl FolderSource {
    /// Opens `dir` and reads its index.
    pub fn open(dir: &Path) -> Result<Self, RgbError> {
        let index = dir.join(INDEX_FILE);
        let rows = frames::read_index(&index).map_err(|e| match e {
            frames::IndexError::Io { source, .. } => file_error(&index, source),
            frames::IndexError::Header { expected, .. } => RgbError::Index {
                path: index.display().to_string(),
                line: 1,
                message: format!("the header must be `{expected}`"),
            },
            frames::IndexError::Row {
                line,
                column,
                source,
                ..
            } => RgbError::Index {
                path: index.display().to_string(),
                line: line as usize,
                message: format!("{column}: {source}"),
            },
        })?;
        let entries = rows
            .into_iter()
            .map(|row| Entry {
                frame_id: row.frame_id,
                device_timestamp_ns: row.device_timestamp_ns,
                event_t_us: row.event_t_us,
                exposure_us: row.exposure_us,
                file: dir.join(row.file),
            })
            .collect();
        Ok(Self {
            entries,
            next: 0,
            started: std::time::Instant::now(),
            offset_us: 0,
            frame_id_offset: 0,
        })
    }

    /// Starts the folder again for the event replay's next pass, whose times are shifted by
    /// `offset_us`: the frames keep their place against the events, frame ids and device
    /// timestamps keep increasing. Returns the frames of the previous pass left unsent.
    pub fn follow_loop(&mut self, offset_us: u64) -> usize {
        let unsent = self.entries.len().saturating_sub(self.next);
        let span = self
            .entries
            .iter()
            .map(|e| e.frame_id)
            .max()
            .map_or(0, |m| m + 1);
        self.frame_id_offset += span;
        self.offset_us = offset_us;
        self.next = 0;
        unsent
    }

    /// Frames in the index.
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    /// True when the index is empty.
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }
}

/// Reads an 8-bit gray or RGB PNG frame.
pub fn read_png(path: &Path) -> Result<(u32, u32, PixelFormat, Vec<u8>), RgbError> {
    let (width, height, channels, data) =
        frames::read_png(path).map_err(|e| file_error(path, e))?;
    let format = match channels {
        Channels::Gray => PixelFormat::Mono8,
        Channels::Rgb => PixelFormat::Rgb8,
    };
    Ok((width, height, format, data))
}

impl RgbSource for FolderSource {
    fn peek(&self) -> Option<(u64, Option<u64>, u32)> {
        self.entries.get(self.next).map(|e| {
            (
                e.device_timestamp_ns + self.offset_us * 1000,
                e.event_t_us.map(|t| t + self.offset_us),
                e.exposure_us,
            )
        })
    }

    fn next_frame(&mut self) -> Result<Option<RgbFrame>, RgbError> {
        let Some(entry) = self.entries.get(self.next).cloned() else {
            return Ok(None);
        };
        self.next += 1;
        let (width, height, format, data) = read_png(&entry.file)?;
        Ok(Some(RgbFrame {
            frame_id: entry.frame_id + self.frame_id_offset,
            device_timestamp_ns: entry.device_timestamp_ns + self.offset_us * 1000,
            host_arrival_ns: self.started.elapsed().as_nanos() as u64,
            event_t_us: entry.event_t_us.map(|t| t + self.offset_us),
            exposure_us: entry.exposure_us,
            width,
            height,
            format,
            data,
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use evsbox_dataset::frames::INDEX_HEADER;

    #[test]
    fn a_loop_shifts_times_and_continues_frame_ids() {
        let dir = tempfile::tempdir().unwrap();
        frames::write_png_rgb(&dir.path().join("f0.png"), 4, 2, &[9u8; 24]).unwrap();
        std::fs::write(
            dir.path().join(INDEX_FILE),
            format!("{INDEX_HEADER}\n0,1000,5000,10000,f0.png\n1,34333,38333,10000,f0.png\n"),
        )
        .unwrap();
        let mut source = FolderSource::open(dir.path()).unwrap();
        source.next_frame().unwrap().unwrap();
        assert_eq!(source.follow_loop(70_000), 1, "frame 1 was never sent");
        assert_eq!(source.peek(), Some((70_001_000, Some(75_000), 10000)));
        let f = source.next_frame().unwrap().unwrap();
        assert_eq!(
            (f.frame_id, f.event_t_us, f.device_timestamp_ns),
            (2, Some(75_000), 70_001_000)
        );
        let f = source.next_frame().unwrap().unwrap();
        assert_eq!((f.frame_id, f.event_t_us), (3, Some(108_333)));
        assert!(source.next_frame().unwrap().is_none());
    }

    #[test]
    fn reads_index_and_images() {
        let dir = tempfile::tempdir().unwrap();
        frames::write_png_rgb(&dir.path().join("f0.png"), 4, 2, &[9u8; 24]).unwrap();
        std::fs::write(
            dir.path().join(INDEX_FILE),
            format!("{INDEX_HEADER}\n0,1000,5000,10000,f0.png\n1,34333,,10000,f0.png\n"),
        )
        .unwrap();
        let mut source = FolderSource::open(dir.path()).unwrap();
        assert_eq!(source.len(), 2);
        assert_eq!(source.peek(), Some((1000, Some(5000), 10000)));
        let f = source.next_frame().unwrap().unwrap();
        assert_eq!(
            (f.width, f.height, f.format, f.data.len()),
            (4, 2, PixelFormat::Rgb8, 24)
        );
        assert_eq!(source.next_frame().unwrap().unwrap().event_t_us, None);
        assert!(source.next_frame().unwrap().is_none());
    }

    #[test]
    fn bad_index_lines_name_the_line() {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(
            dir.path().join(INDEX_FILE),
            format!("{INDEX_HEADER}\n0,x,1,1,a.png\n"),
        )
        .unwrap();
        let err = FolderSource::open(dir.path()).err().unwrap().to_string();
        assert!(
            err.contains("line 2") && err.contains("device_timestamp_ns"),
            "{err}"
        );
        std::fs::write(dir.path().join(INDEX_FILE), "t,file\n").unwrap();
        assert!(FolderSource::open(dir.path()).is_err());
    }
}
