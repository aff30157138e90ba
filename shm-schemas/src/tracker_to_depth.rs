//! tracker → depth: tracked moving objects of one frame.
//!
//! Producer: tracker. Consumers: depth, monitors. A fixed-size message (no slice): at most
//! [`MAX_TRACKS`] boxes per frame, which is far above what a venue camera sees at once.

use iceoryx2::prelude::ZeroCopySend;

use crate::message_header::MessageHeader;

/// Most tracks one message carries.
pub const MAX_TRACKS: usize = 64;

/// One tracked object in the event image's pixel frame.
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[repr(C)]
pub struct Track {
    /// Stable id for the life of the track.
    pub id: u64,
    /// Box: left, top, width, height in pixels of the 1280×720 event image.
    pub bbox: [f32; 4],
    /// Confidence 0..1.
    pub score: f32,
    /// Image-plane velocity, px/s (x, y).
    pub velocity_px_s: [f32; 2],
    /// Frames since the track was born.
    pub age_frames: u32,
    /// Frames since it was last matched to a detection (0 = matched this frame).
    pub missed_frames: u32,
    /// Object class id (0 = unknown / generic moving object).
    pub class_id: u32,
}

/// All tracks of one frame.
#[derive(Clone, Copy, Debug, ZeroCopySend)]
#[repr(C)]
pub struct Tracks {
    /// Kind [`crate::message_header::MessageKind::Tracks`].
    pub header: MessageHeader,
    /// Frame the boxes belong to.
    pub frame_id: u64,
    /// Exposure time of that frame on the event clock, µs.
    pub t_us: u64,
    /// Entries of `tracks` in use.
    pub count: u32,
    /// Which backend produced them: 1 classical, 2 ONNX.
    pub backend: u32,
    /// The tracks; entries past `count` are zeroed.
    pub tracks: [Track; MAX_TRACKS],
}
