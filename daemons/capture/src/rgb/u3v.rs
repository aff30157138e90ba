//! USB3 Vision RGB cameras through `cameleon`: enumerate, open, load the GenApi context, set
//! pixel format, exposure, gain, frame rate and the output line that drives VSync (the event
//! camera's Trigger In), then stream with buffer reuse (payloads are sent back to the stream).
//!
//! Owns: the camera handle. Never: fails on a feature the camera lacks — a missing or
//! read-only node is logged and skipped, so that any SFNC-compliant camera streams.

use std::time::{Duration, Instant};

use cameleon::payload::PayloadReceiver;
use cameleon::u3v::{self, ControlHandle, StreamHandle};
use cameleon::Camera;
use evsbox_schemas::capture_to_preprocess::PixelFormat;

use super::{RgbError, RgbFrame, RgbSource};

/// Camera settings (SFNC node names).
#[derive(Debug, Clone)]
pub struct U3vSettings {
    /// `PixelFormat` entry, e.g. "RGB8", "BayerRG8", "Mono8".
    pub pixel_format: String,
    /// `ExposureTime`, µs.
    pub exposure_us: f64,
    /// `Gain`, dB (None = leave as is).
    pub gain_db: Option<f64>,
    /// `AcquisitionFrameRate`, Hz.
    pub frame_rate_hz: f64,
    /// Output line for VSync (`LineSelector`, e.g. "Line1"); None = leave the lines alone.
    pub vsync_line: Option<String>,
    /// `LineSource` of that line, e.g. "ExposureActive".
    pub vsync_source: String,
}

impl Default for U3vSettings {
    fn default() -> Self {
        Self {
            pixel_format: "RGB8".into(),
            exposure_us: 10_000.0,
            gain_db: None,
            frame_rate_hz: 30.0,
            vsync_line: Some("Line1".into()),
            vsync_source: "ExposureActive".into(),
        }
    }
}

fn device_error(what: &str, e: impl std::fmt::Display) -> RgbError {
    RgbError::File {
        path: "USB3 Vision camera".into(),
        message: format!("{what}: {e}"),
    }
}

/// Maps a GenICam pixel format onto ours.
pub fn pixel_format_of(format: cameleon::payload::PixelFormat) -> Option<PixelFormat> {
    use cameleon::payload::PixelFormat as P;
    Some(match format {
        P::Mono8 => PixelFormat::Mono8,
        P::RGB8 => PixelFormat::Rgb8,
        P::BGR8 => PixelFormat::Bgr8,
        P::BayerRG8 => PixelFormat::BayerRg8,
        P::BayerGR8 => PixelFormat::BayerGr8,
        P::BayerBG8 => PixelFormat::BayerBg8,
        P::BayerGB8 => PixelFormat::BayerGb8,
        P::YCbCr422_8 => PixelFormat::Yuyv,
        _ => return None,
    })
}

/// A streaming USB3 Vision camera.
pub struct U3vSource {
    camera: Camera<ControlHandle, StreamHandle>,
    payloads: PayloadReceiver,
    opened: Instant,
    exposure_us: u32,
    /// What was configured and what was skipped, for the heartbeat note.
    pub setup_report: Vec<String>,
}

impl U3vSource {
    /// Opens the first USB3 Vision camera and starts streaming with `settings`.
    pub fn open_first(settings: &U3vSettings) -> Result<Self, RgbError> {
        let mut cameras = u3v::enumerate_cameras().map_err(|e| device_error("enumerate", e))?;
        let Some(mut camera) = cameras.pop() else {
            return Err(device_error(
                "enumerate",
                "no USB3 Vision camera found; check the cable, `lsusb`, and the udev rules in deploy/",
            ));
        };
        camera.open().map_err(|e| device_error("open", e))?;
        camera
            .load_context()
            .map_err(|e| device_error("load GenApi context", e))?;
        let mut report = Vec::new();
        {
            let mut ctxt = camera
                .params_ctxt()
                .map_err(|e| device_error("GenApi context", e))?;
            macro_rules! set {
                ($name:expr, $kind:ident, $setter:ident, $value:expr) => {{
                    let outcome = match ctxt.node($name).and_then(|n| n.$kind(&ctxt)) {
                        None => format!("{} missing", $name),
                        Some(node) => match node.$setter(&mut ctxt, $value) {
                            Ok(()) => format!("{} set", $name),
                            Err(e) => format!("{} not set ({e})", $name),
                        },
                    };
                    tracing::info!(setting = %outcome, "USB3 Vision camera");
                    report.push(outcome);
                }};
            }
            set!(
                "PixelFormat",
                as_enumeration,
                set_entry_by_symbolic,
                &settings.pixel_format
            );
            set!("ExposureTime", as_float, set_value, settings.exposure_us);
            if let Some(gain) = settings.gain_db {
                set!("Gain", as_float, set_value, gain);
            }
            set!("AcquisitionFrameRateEnable", as_boolean, set_value, true);
            set!(
                "AcquisitionFrameRate",
                as_float,
                set_value,
                settings.frame_rate_hz
            );
            if let Some(line) = &settings.vsync_line {
                set!("LineSelector", as_enumeration, set_entry_by_symbolic, line);
                set!("LineMode", as_enumeration, set_entry_by_symbolic, "Output");
                set!(
                    "LineSource",
                    as_enumeration,
                    set_entry_by_symbolic,
                    &settings.vsync_source
                );
            }
        }
        let payloads = camera
            .start_streaming(4)
            .map_err(|e| device_error("start streaming", e))?;
        Ok(Self {
            camera,
            payloads,
            opened: Instant::now(),
            exposure_us: settings.exposure_us as u32,
            setup_report: report,
        })
    }

    /// Waits up to `timeout` for the next frame.
    pub fn next_frame_timeout(&mut self, timeout: Duration) -> Result<Option<RgbFrame>, RgbError> {
        let deadline = Instant::now() + timeout;
        loop {
            match self.payloads.try_recv() {
                Ok(payload) => {
                    let host_arrival_ns = self.opened.elapsed().as_nanos() as u64;
                    let frame = match (payload.image_info(), payload.image()) {
                        (Some(info), Some(image)) => {
                            let format = pixel_format_of(info.pixel_format).ok_or_else(|| {
                                device_error(
                                    "frame",
                                    format!("unsupported pixel format {:?}", info.pixel_format),
                                )
                            });
                            format.map(|format| RgbFrame {
                                frame_id: payload.id(),
                                device_timestamp_ns: payload.timestamp().as_nanos() as u64,
                                host_arrival_ns,
                                event_t_us: None,
                                exposure_us: self.exposure_us,
                                width: info.width as u32,
                                height: info.height as u32,
                                format,
                                data: image.to_vec(),
                            })
                        }
                        _ => Err(device_error("frame", "payload without an image")),
                    };
                    // hand the buffer back so the stream reuses it
                    self.payloads.send_back(payload);
                    return frame.map(Some);
                }
                Err(_) if Instant::now() < deadline => std::thread::sleep(Duration::from_millis(1)),
                Err(_) => return Ok(None),
            }
        }
    }
}

impl Drop for U3vSource {
    fn drop(&mut self) {
        let _ = self.camera.stop_streaming();
        let _ = self.camera.close();
    }
}

impl RgbSource for U3vSource {
    fn peek(&self) -> Option<(u64, Option<u64>, u32)> {
        None
    }

    fn next_frame(&mut self) -> Result<Option<RgbFrame>, RgbError> {
        self.next_frame_timeout(Duration::ZERO)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pixel_formats_map_and_no_camera_is_a_clear_error() {
        assert_eq!(
            pixel_format_of(cameleon::payload::PixelFormat::BayerRG8),
            Some(PixelFormat::BayerRg8)
        );
        assert_eq!(
            pixel_format_of(cameleon::payload::PixelFormat::RGB8),
            Some(PixelFormat::Rgb8)
        );
        // This machine has no camera: opening must fail with words, not panic.
        match U3vSource::open_first(&U3vSettings::default()) {
            Ok(_) => {}
            Err(e) => assert!(e.to_string().contains("USB3 Vision"), "{e}"),
        }
    }
}
