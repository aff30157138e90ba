//! The RGB side of a recording: a folder of 8-bit PNG frames with a timestamp index,
//! `frames.csv`, whose header is [`INDEX_HEADER`] (`event_t_us` may be empty when the frame
//! was never paired with the event clock).
//!
//! Owns: the index's name and header, reading and writing the PNG frames. Never: interprets
//! timestamps (the capture daemon's folder source does), or writes 16-bit or palette PNGs.

use std::path::{Path, PathBuf};

/// Index file name, inside the RGB folder.
pub const INDEX_FILE: &str = "frames.csv";
/// Its header line.
pub const INDEX_HEADER: &str = "frame_id,device_timestamp_ns,event_t_us,exposure_us,file";

/// One row of `frames.csv`.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct FrameRow {
    /// Camera frame counter.
    pub frame_id: u64,
    /// The camera's exposure-start timestamp, ns.
    pub device_timestamp_ns: u64,
    /// Exposure start on the event clock, µs; None for a frame never paired.
    pub event_t_us: Option<u64>,
    /// Exposure, µs.
    pub exposure_us: u32,
    /// Image file, relative to the RGB folder.
    pub file: String,
}

/// A `frames.csv` that cannot be read.
pub use crate::table::TableError as IndexError;

/// Reads the rows of a `frames.csv` (blank lines skipped, fields trimmed).
pub fn read_index(path: &Path) -> Result<Vec<FrameRow>, IndexError> {
    crate::table::read_rows(path, INDEX_HEADER)
}

impl FrameRow {
    /// The row as a line of `frames.csv`, newline included (no event time: an empty field).
    pub fn line(&self) -> String {
        let event = self.event_t_us.map(|t| t.to_string()).unwrap_or_default();
        format!(
            "{},{},{event},{},{}\n",
            self.frame_id, self.device_timestamp_ns, self.exposure_us, self.file
        )
    }
}

/// Writes `rows` as a `frames.csv` body (header included), for an atomic write.
pub fn index_text(rows: &[FrameRow]) -> String {
    let mut text = format!("{INDEX_HEADER}\n");
    for r in rows {
        text.push_str(&r.line());
    }
    text
}

/// The channels of an 8-bit frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Channels {
    /// One gray byte a pixel.
    Gray,
    /// Interleaved R, G, B.
    Rgb,
}

impl Channels {
    fn png(self) -> png::ColorType {
        match self {
            Channels::Gray => png::ColorType::Grayscale,
            Channels::Rgb => png::ColorType::Rgb,
        }
    }
}

/// A PNG frame that could not be read or written.
#[derive(Debug, thiserror::Error)]
pub enum FrameFileError {
    /// Opening, reading or writing failed.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
    /// The decoder or encoder refused the file.
    #[error("{}: {source}", path.display())]
    Png {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    /// A PNG of a color type frames never have.
    #[error("{}: unsupported PNG color type {color:?}", path.display())]
    ColorType {
        /// The file.
        path: PathBuf,
        /// What it is.
        color: png::ColorType,
    },
}

fn png_error(
    path: &Path,
) -> impl FnOnce(Box<dyn std::error::Error + Send + Sync>) -> FrameFileError + '_ {
    move |source| FrameFileError::Png {
        path: path.to_path_buf(),
        source,
    }
}

/// An 8-bit frame as read: columns, rows, channels and row-major pixels.
pub type Frame = (u32, u32, Channels, Vec<u8>);

/// Reads an 8-bit gray or RGB PNG (16-bit is stripped to 8, RGBA loses its alpha).
pub fn read_png(path: &Path) -> Result<Frame, FrameFileError> {
    let io = |source| FrameFileError::Io {
        path: path.to_path_buf(),
        source,
    };
    let file = std::fs::File::open(path).map_err(io)?;
    let mut decoder = png::Decoder::new(std::io::BufReader::new(file));
    decoder.set_transformations(png::Transformations::STRIP_16 | png::Transformations::EXPAND);
    let mut reader = decoder.read_info().map_err(|e| png_error(path)(e.into()))?;
    let mut data = vec![0; reader.output_buffer_size().unwrap_or(0)];
    let info = reader
        .next_frame(&mut data)
        .map_err(|e| png_error(path)(e.into()))?;
    data.truncate(info.buffer_size());
    let channels = match info.color_type {
        png::ColorType::Grayscale => Channels::Gray,
        png::ColorType::Rgb => Channels::Rgb,
        png::ColorType::Rgba => {
            let rgb: Vec<u8> = data
                .chunks_exact(4)
                .flat_map(|p| [p[0], p[1], p[2]])
                .collect();
            return Ok((info.width, info.height, Channels::Rgb, rgb));
        }
        color => {
            return Err(FrameFileError::ColorType {
                path: path.to_path_buf(),
                color,
            })
        }
    };
    Ok((info.width, info.height, channels, data))
}

/// Writes an 8-bit RGB PNG (for recordings and tests).
pub fn write_png_rgb(
    path: &Path,
    width: u32,
    height: u32,
    rgb: &[u8],
) -> Result<(), FrameFileError> {
    write_png(path, width, height, Channels::Rgb, rgb)
}

/// Writes an 8-bit PNG, fast compression: recordings must keep up with the camera.
pub fn write_png(
    path: &Path,
    width: u32,
    height: u32,
    channels: Channels,
    pixels: &[u8],
) -> Result<(), FrameFileError> {
    let file = std::fs::File::create(path).map_err(|source| FrameFileError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let mut encoder = png::Encoder::new(std::io::BufWriter::new(file), width, height);
    encoder.set_compression(png::Compression::Fast);
    encoder.set_color(channels.png());
    encoder.set_depth(png::BitDepth::Eight);
    let mut writer = encoder
        .write_header()
        .map_err(|e| png_error(path)(e.into()))?;
    writer
        .write_image_data(pixels)
        .map_err(|e| png_error(path)(e.into()))?;
    writer.finish().map_err(|e| png_error(path)(e.into()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_index_reads_back_what_was_written_and_bad_rows_name_their_line() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join(INDEX_FILE);
        let rows = vec![
            FrameRow {
                frame_id: 7,
                device_timestamp_ns: 123,
                event_t_us: Some(1005),
                exposure_us: 900,
                file: "000007.png".into(),
            },
            FrameRow {
                frame_id: 8,
                device_timestamp_ns: 33_456,
                event_t_us: None,
                exposure_us: 900,
                file: "000008.png".into(),
            },
        ];
        std::fs::write(&path, index_text(&rows)).unwrap();
        assert_eq!(read_index(&path).unwrap(), rows);
        std::fs::write(
            &path,
            format!("{INDEX_HEADER}\n1,2,3,4,a.png\n1,x,3,4,b.png\n"),
        )
        .unwrap();
        let e = read_index(&path).unwrap_err().to_string();
        assert!(e.contains("line 3: device_timestamp_ns"), "{e}");
        std::fs::write(&path, "t,file\n").unwrap();
        assert!(matches!(read_index(&path), Err(IndexError::Header { .. })));
    }

    #[test]
    fn frames_round_trip_and_rgba_loses_only_its_alpha() {
        let dir = tempfile::tempdir().unwrap();
        let gray = dir.path().join("g.png");
        write_png(&gray, 3, 2, Channels::Gray, &[1, 2, 3, 4, 5, 6]).unwrap();
        assert_eq!(
            read_png(&gray).unwrap(),
            (3, 2, Channels::Gray, vec![1, 2, 3, 4, 5, 6])
        );
        let rgb = dir.path().join("c.png");
        write_png_rgb(&rgb, 1, 2, &[9, 8, 7, 6, 5, 4]).unwrap();
        assert_eq!(read_png(&rgb).unwrap().3, vec![9, 8, 7, 6, 5, 4]);
        let rgba = dir.path().join("a.png");
        let mut encoder = png::Encoder::new(std::fs::File::create(&rgba).unwrap(), 1, 1);
        encoder.set_color(png::ColorType::Rgba);
        let mut writer = encoder.write_header().unwrap();
        writer.write_image_data(&[10, 20, 30, 40]).unwrap();
        writer.finish().unwrap();
        assert_eq!(
            read_png(&rgba).unwrap(),
            (1, 1, Channels::Rgb, vec![10, 20, 30])
        );
        assert!(matches!(
            read_png(&dir.path().join("missing.png")),
            Err(FrameFileError::Io { .. })
        ));
    }
}
