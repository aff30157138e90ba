//! The stage's work on one paired frame, as the daemon runs it and as `evsbox eval` runs it:
//! the events of the frame's window become the event image (undistorted when a calibration
//! is configured, then blurred), the RGB frame is resized as configured, and both go out as
//! one FramePair payload.
//!
//! Owns: the order of those steps and the settings of `[preprocess]` that shape a pair
//! (window, blur, resize, undistortion). Never: decides when a pair is due (the daemon's loop
//! does, with its wait bound), or touches IPC — so that the evaluation measures exactly the
//! pairs that ship.

use evsbox_schemas::capture_to_preprocess::PixelFormat;
use evsbox_schemas::preprocess_to_tracker::FramePairHeader;

use crate::event_image::EventImage;
use crate::event_window::EventWindow;
use crate::frame_pair::{build_payload, resize_u8};
use crate::{load_event_camera, CalibrationError, PreprocessConfig, WindowMode};

/// An RGB frame as it arrived.
#[derive(Debug, Clone, Copy)]
pub struct RgbIn<'a> {
    /// Frame id, carried into the pair.
    pub frame_id: u64,
    /// Columns.
    pub width: usize,
    /// Rows.
    pub height: usize,
    /// Pixel layout.
    pub format: PixelFormat,
    /// At least `width * height * format.bytes_per_pixel()` bytes.
    pub pixels: &'a [u8],
}

/// A frame that cannot become a pair.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum PairError {
    /// Fewer bytes than its header declares.
    #[error("frame {frame_id} has {got} bytes, {width}x{height} {format:?} needs {needed}")]
    ShortFrame {
        /// Frame id.
        frame_id: u64,
        /// Bytes received.
        got: usize,
        /// Bytes its size and format need.
        needed: usize,
        /// Declared columns.
        width: usize,
        /// Declared rows.
        height: usize,
        /// Declared format.
        format: PixelFormat,
    },
}

/// What happened to a pair besides being built.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PairNotes {
    /// The event image was undistorted.
    pub undistorted: bool,
    /// A calibration is configured but for another sensor size (calibration, sensor): the
    /// image went out distorted.
    pub calibration_mismatch: Option<((usize, usize), (usize, usize))>,
}

/// The preprocess step.
pub struct Preprocessor {
    window: WindowMode,
    window_us: u64,
    blur_kernel: u32,
    resize: Option<(usize, usize)>,
    undistort: Option<((usize, usize), Vec<u32>)>,
    image: Option<EventImage>,
}

impl Preprocessor {
    /// The step of a `[preprocess]` section; loads its calibration file when one is named.
    pub fn new(config: &PreprocessConfig) -> Result<Self, CalibrationError> {
        let undistort = if let Some(file) = &config.calibration_file {
            let camera = load_event_camera(file)?;
            Some((
                (camera.width as usize, camera.height as usize),
                evsbox_vision::undistort::undistort_map(&camera),
            ))
        } else {
            None
        };
        Ok(Self {
            window: config.window,
            window_us: config.window_us,
            blur_kernel: config.blur_kernel,
            resize: (config.resize_width > 0)
                .then_some((config.resize_width as usize, config.resize_height as usize)),
            undistort,
            image: None,
        })
    }

    /// Whether event images are undistorted (a calibration is configured).
    pub fn undistorts(&self) -> bool {
        self.undistort.is_some()
    }

    /// The event window [begin, end) µs of a frame exposed from `exposure_start_us` for
    /// `exposure_us`.
    pub fn window_of(&self, exposure_start_us: u64, exposure_us: u64) -> (u64, u64) {
        self.window
            .window(exposure_start_us, exposure_us, self.window_us)
    }

    /// Builds the pair of `frame` from the events of `events` in `window`, for a sensor of
    /// `sensor` (columns, rows): the header's planes, window, blur and flags, and the payload.
    /// `complete` says whether every event of the window had arrived.
    #[allow(clippy::too_many_arguments)]
    pub fn pair(
        &mut self,
        frame: RgbIn<'_>,
        window: (u64, u64),
        complete: bool,
        sensor: (usize, usize),
        events: &EventWindow,
        header: &mut FramePairHeader,
        payload: &mut Vec<u8>,
    ) -> Result<PairNotes, PairError> {
        let channels = frame.format.bytes_per_pixel();
        let needed = frame.width * frame.height * channels;
        if frame.pixels.len() < needed {
            return Err(PairError::ShortFrame {
                frame_id: frame.frame_id,
                got: frame.pixels.len(),
                needed,
                width: frame.width,
                height: frame.height,
                format: frame.format,
            });
        }
        if self
            .image
            .as_ref()
            .is_some_and(|i| (i.width, i.height) != sensor)
        {
            self.image = None;
        }
        let image = self
            .image
            .get_or_insert_with(|| EventImage::new(sensor.0, sensor.1));
        image.clear();
        let (begin, end) = window;
        events.for_each_in(begin, end, |base, evs| {
            image.accumulate(base, evs, begin, end)
        });
        let mut notes = PairNotes {
            undistorted: false,
            calibration_mismatch: None,
        };
        if let Some((size, map)) = &self.undistort {
            if *size == sensor {
                image.undistort(map);
                notes.undistorted = true;
            } else {
                notes.calibration_mismatch = Some((*size, sensor));
            }
        }
        image.finish_blurred(self.blur_kernel as usize);
        let (rw, rh) = self.resize.unwrap_or((frame.width, frame.height));
        let resized = resize_u8(
            &frame.pixels[..needed],
            frame.width,
            frame.height,
            channels,
            rw,
            rh,
        );
        *header = FramePairHeader::zeroed();
        header.frame_id = frame.frame_id;
        header.window_begin_us = begin;
        header.window_end_us = end;
        header.blur_kernel = self.blur_kernel;
        header.complete = complete as u32;
        header.undistorted = notes.undistorted as u32;
        build_payload(&resized, rw, rh, frame.format, image, header, payload);
        Ok(notes)
    }
}
