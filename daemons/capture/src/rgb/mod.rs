//! RGB sources behind one trait: USB3 Vision cameras (cameleon), V4L2 cameras, and a folder of
//! images with a timestamp index (replay and tests).
//!
//! Owns: the frame type every source produces. Never: pairing (that is `pairing.rs`).

pub mod folder;
pub mod live;
pub mod u3v;
pub mod v4l2;

use evsbox_schemas::capture_to_preprocess::PixelFormat;

/// One frame as a source delivers it.
#[derive(Debug, Clone, PartialEq)]
pub struct RgbFrame {
    /// Camera frame counter.
    pub frame_id: u64,
    /// Camera's exposure-start timestamp, ns.
    pub device_timestamp_ns: u64,
    /// Host monotonic clock at arrival, ns.
    pub host_arrival_ns: u64,
    /// Exposure start on the event clock when the source already knows it (a recording's
    /// index), µs.
    pub event_t_us: Option<u64>,
    /// Exposure, µs.
    pub exposure_us: u32,
    /// Size.
    pub width: u32,
    /// Size.
    pub height: u32,
    /// Layout of `data`.
    pub format: PixelFormat,
    /// Pixels, rows of `width * bytes_per_pixel`.
    pub data: Vec<u8>,
}

/// Why a source failed.
#[derive(Debug, thiserror::Error)]
pub enum RgbError {
    /// Reading the index or an image failed.
    #[error("{path}: {message}")]
    File {
        /// file
        path: String,
        /// what failed
        message: String,
    },
    /// The index has a bad line.
    #[error("{path} line {line}: {message}")]
    Index {
        /// file
        path: String,
        /// 1-based line
        line: usize,
        /// what is wrong
        message: String,
    },
}

/// A source of RGB frames.
pub trait RgbSource {
    /// Device timestamp, event time and exposure (µs) of the next frame without loading it.
    fn peek(&self) -> Option<(u64, Option<u64>, u32)>;
    /// Loads and returns the next frame; None at the end.
    fn next_frame(&mut self) -> Result<Option<RgbFrame>, RgbError>;
}
