//! V4L2 cameras (UVC webcams, MIPI sensors with a V4L2 driver) through the `v4l` crate:
//! open a device node, set size and pixel format, stream from memory-mapped driver buffers
//! (the driver reuses them), and keep the driver's capture timestamp and sequence number.
//!
//! Owns: the device and its stream. Never: converts compressed formats (MJPEG is refused
//! with a clear error; YUYV, RGB24, BGR24 and GREY are passed through).

use std::time::Instant;

use evsbox_schemas::capture_to_preprocess::PixelFormat;
use v4l::buffer::Type;
use v4l::io::mmap::Stream;
use v4l::io::traits::CaptureStream;
use v4l::video::Capture;
use v4l::{Device, Format, FourCC};

use super::{RgbError, RgbFrame, RgbSource};

/// Maps a V4L2 FourCC onto our pixel formats.
pub fn pixel_format_of(fourcc: &[u8; 4]) -> Option<PixelFormat> {
    Some(match fourcc {
        b"YUYV" => PixelFormat::Yuyv,
        b"RGB3" => PixelFormat::Rgb8,
        b"BGR3" => PixelFormat::Bgr8,
        b"GREY" => PixelFormat::Mono8,
        b"RGGB" => PixelFormat::BayerRg8,
        b"GRBG" => PixelFormat::BayerGr8,
        b"BA81" => PixelFormat::BayerBg8,
        b"GBRG" => PixelFormat::BayerGb8,
        _ => return None,
    })
}

fn error(path: &str, what: &str, e: impl std::fmt::Display) -> RgbError {
    RgbError::File {
        path: path.to_string(),
        message: format!("{what}: {e}"),
    }
}

/// A streaming V4L2 camera.
pub struct V4l2Source {
    _device: Box<Device>,
    stream: Stream<'static>,
    format: PixelFormat,
    width: u32,
    height: u32,
    opened: Instant,
    exposure_us: u32,
}

impl V4l2Source {
    /// Opens `path` (e.g. /dev/video0) at `width`×`height` in `fourcc`.
    pub fn open(
        path: &str,
        width: u32,
        height: u32,
        fourcc: &[u8; 4],
        exposure_us: u32,
    ) -> Result<Self, RgbError> {
        let format = pixel_format_of(fourcc).ok_or_else(|| {
            error(
                path,
                "pixel format",
                format!(
                    "{} is not supported (use YUYV, RGB3, BGR3, GREY or a Bayer format)",
                    String::from_utf8_lossy(fourcc)
                ),
            )
        })?;
        let device = Box::new(Device::with_path(path).map_err(|e| error(path, "open", e))?);
        let wanted = Format::new(width, height, FourCC::new(fourcc));
        let got = device
            .set_format(&wanted)
            .map_err(|e| error(path, "set format", e))?;
        if got.fourcc != wanted.fourcc {
            return Err(error(
                path,
                "set format",
                format!("the driver chose {} instead", got.fourcc),
            ));
        }
        let stream = Stream::with_buffers(&device, Type::VideoCapture, 4)
            .map_err(|e| error(path, "start stream", e))?;
        Ok(Self {
            _device: device,
            stream,
            format,
            width: got.width,
            height: got.height,
            opened: Instant::now(),
            exposure_us,
        })
    }
}

impl RgbSource for V4l2Source {
    fn peek(&self) -> Option<(u64, Option<u64>, u32)> {
        None
    }

    /// Blocks until the driver hands over the next buffer.
    fn next_frame(&mut self) -> Result<Option<RgbFrame>, RgbError> {
        let (data, meta) = self
            .stream
            .next()
            .map_err(|e| error("v4l2", "dequeue", e))?;
        let used = (meta.bytesused as usize).min(data.len());
        Ok(Some(RgbFrame {
            frame_id: meta.sequence as u64,
            device_timestamp_ns: meta.timestamp.sec as u64 * 1_000_000_000
                + meta.timestamp.usec as u64 * 1000,
            host_arrival_ns: self.opened.elapsed().as_nanos() as u64,
            event_t_us: None,
            exposure_us: self.exposure_us,
            width: self.width,
            height: self.height,
            format: self.format,
            data: data[..used].to_vec(),
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn formats_and_a_missing_device_are_clear() {
        assert_eq!(pixel_format_of(b"YUYV"), Some(PixelFormat::Yuyv));
        assert_eq!(pixel_format_of(b"MJPG"), None);
        let err = V4l2Source::open("/dev/video-does-not-exist", 640, 480, b"YUYV", 10_000)
            .err()
            .unwrap();
        assert!(
            err.to_string().contains("/dev/video-does-not-exist"),
            "{err}"
        );
        let err = V4l2Source::open("/dev/null", 640, 480, b"MJPG", 10_000)
            .err()
            .unwrap();
        assert!(err.to_string().contains("not supported"), "{err}");
    }
}
