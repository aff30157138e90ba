//! preprocess → tracker and depth: an RGB frame with the event image of its exposure.
//!
//! Producer: preprocess. Consumers: tracker, depth. The payload holds up to
//! [`MAX_PLANES`] images back to back, each described by a [`PlaneDesc`].
//! Never: pointers into other processes' memory; everything is inside the sample.

use iceoryx2::prelude::ZeroCopySend;

use crate::message_header::MessageHeader;

/// Most image planes one frame pair carries.
pub const MAX_PLANES: usize = 4;

/// What a plane holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u32)]
pub enum PlaneKind {
    /// Unused slot.
    None = 0,
    /// The RGB frame (possibly resized), 8-bit, format given by `PlaneDesc::pixel_format`.
    Rgb = 1,
    /// Polarity-signed event counts (i16), blurred as configured.
    EventSignedCount = 2,
    /// Unsigned event counts of both polarities (u16).
    EventCount = 3,
    /// Time surface: µs since the window start of the last event at each pixel (f32).
    EventTimeSurface = 4,
}

/// Element type of a plane.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u32)]
pub enum ElementType {
    /// u8
    U8 = 1,
    /// i16
    I16 = 2,
    /// u16
    U16 = 3,
    /// f32
    F32 = 4,
}

/// Where one image lives in the payload.
#[derive(Clone, Copy, Debug, Default, ZeroCopySend)]
#[repr(C)]
pub struct PlaneDesc {
    /// [`PlaneKind`] as u32 (0 = unused).
    pub kind: u32,
    /// [`ElementType`] as u32.
    pub element: u32,
    /// Channels per pixel.
    pub channels: u32,
    /// For RGB planes, [`crate::capture_to_preprocess::PixelFormat`] as u32.
    pub pixel_format: u32,
    /// Image size.
    pub width: u32,
    /// Image size.
    pub height: u32,
    /// Bytes per row.
    pub stride: u32,
    /// Byte offset of the first row in the payload.
    pub offset: u64,
    /// Bytes of the plane.
    pub len: u64,
}

/// User header of a frame pair; payload is `[u8]` holding the planes.
#[derive(Clone, Copy, Debug, ZeroCopySend)]
#[repr(C)]
pub struct FramePairHeader {
    /// Kind [`crate::message_header::MessageKind::FramePair`].
    pub header: MessageHeader,
    /// Frame id of the RGB frame.
    pub frame_id: u64,
    /// Event-clock window that the event planes cover, µs.
    pub window_begin_us: u64,
    /// End of the window, µs (exclusive).
    pub window_end_us: u64,
    /// Events accumulated into the event planes.
    pub event_count: u64,
    /// Gaussian kernel size applied to the event planes (0 = none, else 3/5/7/9).
    pub blur_kernel: u32,
    /// 1 when all events of the window arrived, 0 when the pair went out after the wait bound.
    pub complete: u32,
    /// Whether the planes were undistorted with the calibration (1) or not (0).
    pub undistorted: u32,
    /// Planes in use.
    pub plane_count: u32,
    /// Plane descriptions; slots past `plane_count` are zeroed.
    pub planes: [PlaneDesc; MAX_PLANES],
}
